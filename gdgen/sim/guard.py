"""The rollout guard: what a rollout whose solver diverges gives instead of nothing.

Backward Euler is unconditionally stable, but the solver runs a capped number of Newton
iterations per step (``SolverConfig.max_iter``). Where a step's incremental potential is far
from quadratic over the step (a fast swing: large rotations per step), Newton ends at the cap
short of the minimiser, the iterate is not a backward-Euler step, and the energy guard
(:mod:`gdgen.sim.rollout`, :mod:`gdgen.sim.integrator`) raises Diverged on the energy that
iterate gained. Shorter steps make every step's potential closer to quadratic, so:

1. retry (``retry_substeps`` = k > 1): a rollout that diverges is run again from the start
   with k x the substeps per frame (h = dt / (k substeps)), the calibration's robust fallback
   (:mod:`gdgen.sim.calibrate`); same model, stiffness scale and damping;
2. blow-up: a rollout that still diverges, or (``max_motion`` > 0) whose largest point
   displacement from its start exceeds ``max_motion`` x L (L the rest bbox diagonal), is a
   blow-up: ``on_blowup = "raise"`` raises Diverged; ``"hold"`` returns the start pose held
   for every frame.

:func:`guarded_simulate` is the one implementation; the future rollout
(:func:`gdgen.sim.future.rollout_future`, its settings in :class:`FutureConfig`) and the
rollouts from rest (:func:`gdgen.sim.calibrate.segment_rollout`, :class:`GuardConfig`) use it.
Its report says what happened (``"retry"`` and the first run's ``"retry_reason"``, ``"blowup"``,
``"max_motion_rel"``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from gdcore.methods import Diverged
from gdgen.sim.integrator import Control, State
from gdgen.sim.reduced_solver import ReducedSolver
from gdgen.sim.rollout import RolloutResult


@dataclass
class GuardConfig:
    """Settings of the guard of the rollouts from rest (observed, novel); module docstring.

    Measured on zoo/chain-hinge-s3 (GDGen quick preset, seed 0): at 1 substep the Newton cap
    (15) ends nearly every step from the 8th (observed) or 4th (novel) on unconverged and both
    rollouts raise Diverged on an energy gain; the retry at 4 substeps converges every step,
    observed ratio (Chamfer / best trivial) 0.122, novel 0.121 (docs/decisions.md)."""

    # a diverged rollout is run again with this many x the substeps per frame (1: no retry)
    retry_substeps: int = 4
    # blow-up: a point displaced by more than this x L from the start (0: only divergence). Off
    # for rollouts from rest: the one zoo prediction beyond 3 L (soft-solid-s2 novel, 3.4 L
    # against 0.37 L observed) is a converged rollout of a poor model, not a numerical blow-up
    max_motion: float = 0.0
    # what a blow-up gives: "hold" (the start pose held, reported) or "raise" (Diverged)
    on_blowup: str = "hold"

    @classmethod
    def paper(cls) -> "GuardConfig":
        """No guard: a diverged rollout raises Diverged."""
        return cls(retry_substeps=1, max_motion=0.0, on_blowup="raise")

    def validate(self, owner: str = "GuardConfig") -> "GuardConfig":
        """Raise ValueError naming the field (as ``owner.field``); returns self."""
        if not isinstance(self.retry_substeps, (int, np.integer)) or int(self.retry_substeps) < 1:
            raise ValueError(f"{owner}.retry_substeps must be an integer >= 1, got {self.retry_substeps!r}")
        if not (isinstance(self.max_motion, (int, float)) and np.isfinite(self.max_motion) and self.max_motion >= 0):
            raise ValueError(f"{owner}.max_motion must be a finite number >= 0 (x bbox diag), got "
                             f"{self.max_motion!r}")
        if self.on_blowup not in ("hold", "raise"):
            raise ValueError(f"{owner}.on_blowup must be 'hold' or 'raise', got {self.on_blowup!r}")
        return self


@dataclass
class Guarded:
    """What :func:`guarded_simulate` ran: ``result`` (the rollout, or the held start pose after a
    blow-up; ``result.report`` = ``report``), the ``solver`` that ran it (the retry's, with its
    substeps, after a retry), the ``start`` that ``begin`` returned for that solver, and the
    ``report`` (``"retry"``, ``"retry_reason"``, ``"blowup"``, ``"max_motion_rel"`` where they
    apply)."""

    result: RolloutResult
    solver: ReducedSolver
    start: Any
    report: dict = field(default_factory=dict)


def with_substeps(solver: ReducedSolver, substeps: int) -> ReducedSolver:
    """A fresh solver of the same model, scene data, settings, stiffness scale and damping with
    ``substeps`` backward-Euler steps per frame."""
    out = ReducedSolver(solver.model, solver.dt, solver.fixed, solver.floor, replace(solver.cfg, substeps=int(substeps)))
    out.set_stiffness_scale(solver.stiffness_scale)
    return out


def guarded_simulate(solver: ReducedSolver, n_frames: int, begin: Callable[[ReducedSolver], tuple[State, Control, Any]],
                     guard: GuardConfig, label: str, include_start: bool = True,
                     progress: bool = False) -> Guarded:
    """``n_frames`` frames of ``solver`` under the guard (module docstring).

    begin(solver) -> (state0, control, start): the start state and loading for a solver (called
    again for the retry's solver, as a start can depend on the step length); ``start`` is passed
    through to :class:`Guarded`. ``label`` names the rollout in the report and in Diverged.
    ``include_start``: as in :func:`gdgen.sim.rollout.simulate`."""
    guard.validate()
    state0, control, start = begin(solver)
    res = solver.simulate(n_frames, control, state0, include_start=include_start, progress=progress,
                          raise_diverged=False)
    report: dict = {}
    if res.diverged is not None and int(guard.retry_substeps) > 1:
        before = max(1, int(solver.cfg.substeps))
        substeps = before * int(guard.retry_substeps)
        report["retry"] = (f"diverged after {len(res.Z)} of {n_frames} frames with substeps = {before}; "
                           f"rerun with substeps = {substeps}")
        report["retry_reason"] = res.diverged
        solver = with_substeps(solver, substeps)
        state0, control, start = begin(solver)
        res = solver.simulate(n_frames, control, state0, include_start=include_start, progress=progress,
                              raise_diverged=False)
    blowup = None
    if res.diverged is not None:
        blowup = f"diverged after {len(res.Z)} of {n_frames} frames: {res.diverged}"
    elif guard.max_motion > 0 and len(res.points):
        x0 = solver.frames_to_points(np.asarray(state0.Z, np.float64)[None])[0]
        motion = float(np.linalg.norm(res.points - x0[None], axis=2).max()) / solver.scale_len
        report["max_motion_rel"] = motion
        if motion > guard.max_motion:
            blowup = f"a point moved {motion:.3g} x the body size (max_motion {guard.max_motion:g})"
    if blowup is not None:
        if guard.on_blowup == "raise":
            raise Diverged(f"{label} rollout: {blowup}")
        report["blowup"] = blowup
        Z = np.repeat(np.asarray(state0.Z, np.float64)[None], n_frames, 0)
        res = RolloutResult(Z, np.zeros_like(Z), solver.frames_to_points(Z), res.stats)
    res = replace(res, report=dict(report))
    return Guarded(res, solver, start, report)
