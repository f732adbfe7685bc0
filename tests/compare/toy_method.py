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


class Crashes:
    name = "crashes"

    def fit(self, scene, config=None, seed=0):
        raise RuntimeError("boom")

    def rollout(self, fitted, scene, segment):  # pragma: no cover
        raise AssertionError
