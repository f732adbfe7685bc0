"""Toy methods for the "nothing lost" tests of the comparison runner (run in its workers)."""
import os
import signal

import numpy as np

from gdcore.methods import Fitted


class FreeFall:
    """Exact ballistic fall of the rest points (fixed points stay)."""

    name = "freefall"

    def fit(self, scene, config=None, seed=0):
        return Fitted(self.name, payload=None, info={"skipped": ["nothing fitted (toy)"]})

    def rollout(self, fitted, scene, segment):
        seg = scene.segment(segment)
        t = seg.time - seg.time[0] if segment != "future" else seg.time
        x = scene.rest_points[None] + 0.5 * np.asarray(seg.gravity)[None, None] * t[:, None, None] ** 2
        x[:, scene.fixed] = scene.rest_points[scene.fixed]
        return x


class WorkerDies:
    """The worker process dies hard (no result written), as on a segfault or OOM kill."""

    name = "worker_dies"

    def fit(self, scene, config=None, seed=0):
        os._exit(3)

    def rollout(self, fitted, scene, segment):  # pragma: no cover
        raise AssertionError


class KillsRunner:
    """Kills the runner process itself (an interrupted comparison, e.g. the machine rebooted)."""

    name = "kills_runner"

    def fit(self, scene, config=None, seed=0):
        os.kill(os.getppid(), signal.SIGKILL)
        os._exit(9)

    def rollout(self, fitted, scene, segment):  # pragma: no cover
        raise AssertionError


class ReturnsNaN(FreeFall):
    """A silent blow-up: the observed rollout is finite, the future one contains NaN."""

    name = "returns_nan"

    def rollout(self, fitted, scene, segment):
        x = super().rollout(fitted, scene, segment)
        if segment == "future":
            x[-1, 0, 0] = np.nan
        return x


class DiesOnce(FreeFall):
    """FreeFall whose worker fails once at its ``config["die_at"]``-th event: 0 = fit, 1-3 = the
    rollouts, then before and after every file commit (``os.replace``) the worker makes.
    ``config["fault"]``: "kill" (SIGKILL, as the OOM killer) or "enospc" (a full disk).
    ``config["marker"]``: a file created at the first attempt; later attempts run clean."""

    name = "dies_once"

    def fit(self, scene, config=None, seed=0):
        config = config or {}
        marker = config["marker"]
        if not os.path.exists(marker):
            open(marker, "w").close()
            self._install(int(config["die_at"]), config.get("fault", "kill"))
        self._tick()
        return super().fit(scene, config, seed)

    def rollout(self, fitted, scene, segment):
        self._tick()
        return super().rollout(fitted, scene, segment)

    def _install(self, die_at, fault):
        import errno

        real = os.replace
        state = {"n": -1}

        def tick():
            state["n"] += 1
            if state["n"] == die_at:
                if fault == "kill":
                    os.kill(os.getpid(), signal.SIGKILL)
                raise OSError(errno.ENOSPC, "No space left on device (simulated)")

        def replace(src, dst):
            tick()
            real(src, dst)
            tick()

        os.replace = replace
        DiesOnce._tick = staticmethod(tick)

    @staticmethod
    def _tick():
        pass


class Sleeper(FreeFall):
    """FreeFall whose fit sleeps ``config["sleep_s"]`` s, appending "start <pid>" and "end <pid>"
    lines to ``config["log"]`` (to see how often and when a fit ran)."""

    name = "sleeper"

    def fit(self, scene, config=None, seed=0):
        import time

        config = config or {}
        with open(config["log"], "a") as f:
            f.write(f"start {os.getpid()} {time.time()}\n")
        time.sleep(float(config.get("sleep_s", 1.0)))
        with open(config["log"], "a") as f:
            f.write(f"end {os.getpid()} {time.time()}\n")
        return super().fit(scene, config, seed)
