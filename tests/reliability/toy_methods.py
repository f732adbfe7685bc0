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
