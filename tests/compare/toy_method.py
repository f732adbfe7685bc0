"""A toy method for testing the comparison runner: ballistic free fall of the rest points."""
import numpy as np

from gdgen.methods import Fitted, NotApplicable


class FreeFall:
    name = "freefall"

    def fit(self, scene, config=None, seed=0):
        return Fitted(self.name, payload=None, info={"skipped": ["nothing fitted (toy)"]})

    def rollout(self, fitted, scene, segment):
        seg = scene.segment(segment)
        if segment == "novel":
            raise NotApplicable("toy: no forces")
        t = seg.time - seg.time[0] if segment != "future" else seg.time
        x = scene.rest_points[None] + 0.5 * np.asarray(seg.gravity)[None, None] * t[:, None, None] ** 2
        x[:, scene.fixed] = scene.rest_points[scene.fixed]
        return x


class ScaledFall(FreeFall):
    """FreeFall under gravity scaled by config["g_scale"] (a config-driven variant for the runner)."""

    name = "scaledfall"

    def fit(self, scene, config=None, seed=0):
        return Fitted(self.name, payload=float((config or {}).get("g_scale", 1.0)), info={})

    def rollout(self, fitted, scene, segment):
        x = super().rollout(fitted, scene, segment)
        return scene.rest_points[None] + fitted.payload * (x - scene.rest_points[None])


class Crashes:
    name = "crashes"

    def fit(self, scene, config=None, seed=0):
        raise RuntimeError("boom")

    def rollout(self, fitted, scene, segment):  # pragma: no cover
        raise AssertionError
