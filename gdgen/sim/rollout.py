"""Rollouts of the reduced solver: frames of backward-Euler steps with an energy blow-up guard,
returned as a :class:`RolloutResult` (trajectory, positions, the rollout's statistics, and why
it stopped early if it diverged)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from gdcore.methods import Diverged
from gdgen.sim.config import SolverStats
from gdgen.sim.integrator import Control, State


@dataclass
class RolloutResult:
    """What a rollout computed. T frames (fewer when it diverged and was asked not to raise).

    Z (T,3,K), V (T,3,K): DOFs and their velocities per frame; points (T,N,3) m: the sample
    points; stats: this rollout's Newton statistics; diverged: None, or the reason the rollout
    stopped (the frames before it are kept)."""

    Z: np.ndarray
    V: np.ndarray
    points: np.ndarray
    stats: SolverStats
    diverged: str | None = None


def simulate(solver, n_frames: int, control: Control, state0: State | None = None, include_start: bool = True,
             progress: bool = False, raise_diverged: bool = True) -> RolloutResult:
    """Simulate ``n_frames`` frames of ``solver`` (:class:`gdgen.sim.ReducedSolver`): each frame
    is ``cfg.substeps`` steps of dt / substeps. include_start: frame 0 is the initial state
    (observed/novel semantics); otherwise frame 0 is one frame after it (future semantics).
    ``state0`` (default rest) is projected onto the free directions first. Raises Diverged unless
    ``raise_diverged`` is False (then the reason is in the result).

    Energy guard: backward Euler dissipates the mechanical energy E_mech = 1/2 |V|^2_M + Psi(Z) -
    <F_ext, Z> of a conservative system; a rise by more than 10 x max(|E_mech(0)|, m |a| L)
    (a = the load per unit mass, L the bbox diagonal) is a divergence."""
    sys_ = solver.system
    Fext = control.load
    Z = np.zeros((3, sys_.K)) if state0 is None else np.asarray(state0.Z, np.float64).copy()
    V = np.zeros((3, sys_.K)) if state0 is None else np.asarray(state0.V, np.float64).copy()
    Z = sys_.project(Z)
    V = sys_.project(V)
    before = solver.stats.snapshot()
    Zs, Vs = [], []
    if include_start:
        Zs.append(Z.copy())
        Vs.append(V.copy())
    n_steps = n_frames - (1 if include_start else 0)
    it = range(n_steps)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="simulate", unit="frame")
    mtot = float(sys_.mass.sum())
    forces = control.forces
    f_abs = 0.0 if forces is None else float(np.linalg.norm(np.asarray(forces, float), axis=1).sum())
    a_load = float(np.linalg.norm(np.asarray(control.gravity, float))) + f_abs / max(mtot, 1e-300)
    e_mech0 = solver.mechanical_energy(Z, V, Fext)
    e_scale = max(abs(e_mech0), mtot * a_load * sys_.scale_len, 1e-12)
    state = State(Z, V)
    reason = None
    # the dense systems are small: threaded BLAS only adds spin contention with Taichi
    with threadpool_limits(1, user_api="blas"):
        try:
            for _ in it:
                for _ in range(max(1, int(solver.cfg.substeps))):
                    solver.integrator.step(state, state, control, solver.h)
                e_mech = solver.mechanical_energy(state.Z, state.V, Fext)
                if not np.isfinite(e_mech) or e_mech - e_mech0 > 10.0 * e_scale:
                    raise Diverged(f"mechanical energy grew from {e_mech0:.3g} J to {e_mech:.3g} J "
                                   f"(scale {e_scale:.3g} J): energy blow-up")
                Zs.append(state.Z.copy())
                Vs.append(state.V.copy())
        except Diverged as exc:
            if raise_diverged:
                raise
            reason = str(exc)
    Za = np.array(Zs) if Zs else np.zeros((0, 3, sys_.K))
    Va = np.array(Vs) if Vs else np.zeros((0, 3, sys_.K))
    return RolloutResult(Za, Va, sys_.frames_to_points(Za), solver.stats.since(before), reason)
