"""The one method interface every method (GDGen and each baseline) implements.

``fit(scene, config, seed) -> fitted`` learns from ``scene.observed`` only (never from
``future`` or ``novel``); ``rollout(fitted, scene, segment) -> (T,N,3)`` is a *physics*
rollout of the fitted system on the scene's sample points:

- ``"observed"``: from the rest state at rest (zero velocity), T = len(observed) frames,
  under ``observed.gravity`` (reconstruction error, the paper's Table 1);
- ``"future"``: continue from the end of the observed window (state and velocity estimated
  from the last observed frames), T2 frames, frame k at time observed.time[-1] + (k+1) dt;
- ``"novel"``: from the rest state under ``novel.gravity`` and ``novel.force`` (N, split over
  ``novel.force_mask``), T3 frames.

Frame 0 of an ``observed``/``novel`` rollout is the rest state. A method that cannot handle
a scene raises :class:`NotApplicable` with a reason (the table prints "-" and the reason).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


class NotApplicable(Exception):
    """This method does not apply to this scene (message = the reason for the table)."""


class Diverged(RuntimeError):
    """A solver produced NaN/inf or unbounded energy; never returned silently."""


@dataclass
class Fitted:
    """What ``fit`` returns: a method-specific payload plus what the table reports."""

    method: str
    payload: Any
    info: dict = field(default_factory=dict)  # e.g. fitted E, losses, kinematic fit error, skipped


class Method(Protocol):
    name: str

    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted: ...

    def rollout(self, fitted: Fitted, scene, segment: str) -> np.ndarray: ...

    # optional: budget_sweep() -> list[(label, config_overrides)] from cheapest to most
    # expensive, used by scripts/benchmark.py for the run-time-against-error chart.


def check_rollout(pred: np.ndarray, scene, segment: str) -> np.ndarray:
    """Validate a rollout: shape (T,N,3) and finite, else raise Diverged/ValueError."""
    seg = scene.segment(segment)
    want = (seg.n_frames, scene.n_points, 3)
    pred = np.asarray(pred, dtype=np.float64)
    if pred.shape != want:
        raise ValueError(f"rollout '{segment}' returned shape {pred.shape}, expected {want}")
    if not np.isfinite(pred).all():
        raise Diverged(f"rollout '{segment}' produced non-finite positions")
    return pred


_REGISTRY: dict[str, str] = {
    # name -> "module:factory"; factories take no arguments and return a Method
    "gdgen": "gdgen.method:GDGenMethod",
    "simplicits": "baselines.simplicits:SimplicitsMethod",
    "physgaussian": "baselines.mpm.physgaussian:PhysGaussianMethod",
    "diffmpm": "baselines.mpm.diffmpm:DiffMPMMethod",
    "spring_gaus": "baselines.spring_mass:SpringGausMethod",
}


def method_names() -> list[str]:
    return list(_REGISTRY)


def method_spec(name: str) -> tuple[str, str]:
    """(module, factory) of a registry name or an out-of-tree ``package.module:Factory``,
    without importing anything."""
    if ":" in name:  # an out-of-tree method given as "package.module:Factory"
        mod, fn = name.split(":")
    elif name not in _REGISTRY:
        raise KeyError(f"unknown method '{name}'; choose from {', '.join(_REGISTRY)} (or give module:Factory)")
    else:
        mod, fn = _REGISTRY[name].split(":")
    return mod, fn


def get_method(name: str) -> Method:
    import importlib

    mod, fn = method_spec(name)
    return getattr(importlib.import_module(mod), fn)()
