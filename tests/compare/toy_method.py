"""A toy method for testing the comparison runner: ballistic free fall of the rest points."""
from gdcore.methods import Fitted, NotApplicable
from tests.reliability.toy_methods import FreeFall as _Ballistic


class FreeFall(_Ballistic):
    """The reliability suite's exact ballistic fall, without a novel rollout (a "-" cell)."""

    def rollout(self, fitted, scene, segment):
        if segment == "novel":
            raise NotApplicable("toy: no forces")
        return super().rollout(fitted, scene, segment)


class ScaledFall(FreeFall):
    """FreeFall under gravity scaled by config["g_scale"] (a config-driven variant for the runner)."""

    name = "scaledfall"

    def fit(self, scene, config=None, seed=0):
        return Fitted(self.name, payload=float((config or {}).get("g_scale", 1.0)), info={})

    def rollout(self, fitted, scene, segment):
        x = super().rollout(fitted, scene, segment)
        return scene.rest_points[None] + fitted.payload * (x - scene.rest_points[None])


class SweptFall(ScaledFall):
    """ScaledFall with a budget sweep (scripts/benchmark.py); the smaller budget reports a cut."""

    name = "sweptfall"

    @staticmethod
    def budget_sweep():
        return [("g0.5", {"g_scale": 0.5}), ("g1", {"g_scale": 1.0})]

    def fit(self, scene, config=None, seed=0):
        fitted = super().fit(scene, config, seed)
        if fitted.payload < 1.0:
            fitted.info["budget_cut"] = "toy: stopped at half gravity"
        return fitted


class EnvProbe(ScaledFall):
    """ScaledFall that records the worker's MALLOC_ARENA_MAX in its info (the runner sets it)."""

    name = "envprobe"

    def fit(self, scene, config=None, seed=0):
        import os

        fitted = super().fit(scene, config, seed)
        fitted.info["malloc_arena_max"] = os.environ.get("MALLOC_ARENA_MAX")
        return fitted


class Crashes:
    name = "crashes"

    def fit(self, scene, config=None, seed=0):
        raise RuntimeError("boom")

    def rollout(self, fitted, scene, segment):  # pragma: no cover
        raise AssertionError


THREAD_VARS = ("OMP_NUM_THREADS", "GDGEN_TI_THREADS")


class KillsWorkerOnce(FreeFall):
    """Kills the process that started its worker (under Ray: the Ray worker running the task)
    the first time, as the OOM killer would; config["marker"] is the file that remembers it.
    On the next attempt it is FreeFall, and records the thread counts it was given."""

    name = "kills_worker_once"

    def fit(self, scene, config=None, seed=0):
        import os
        import signal
        from pathlib import Path

        marker = Path(config["marker"])
        if not marker.exists():
            marker.write_text(str(os.getpid()))
            os.kill(os.getppid(), signal.SIGKILL)
            os._exit(9)
        return Fitted(self.name, payload=None, info={"threads": {k: os.environ.get(k) for k in THREAD_VARS}})


class Sleeps(FreeFall):
    """Writes its pid to config["pidfile"], then sleeps (a long fit, to be interrupted)."""

    name = "sleeps"

    def fit(self, scene, config=None, seed=0):
        import os
        import time
        from pathlib import Path

        Path(config["pidfile"]).write_text(str(os.getpid()))
        time.sleep(600)
        return super().fit(scene, config, seed)
