"""Rollouts of the reduced solver: frames of backward-Euler steps with an energy blow-up guard,
returned as a :class:`RolloutResult` (trajectory, positions, the rollout's statistics, and why
it stopped early if it diverged)."""
from __future__ import annotations

from dataclasses import dataclass, field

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
    stopped (the frames before it are kept); report: what a continuation's start estimate and
    blow-up guard did (:func:`gdgen.sim.future.rollout_future`), else empty."""

    Z: np.ndarray
    V: np.ndarray
    points: np.ndarray
    stats: SolverStats
    diverged: str | None = None
    report: dict = field(default_factory=dict)


def simulate(solver, n_frames: int, control: Control, state0: State | None = None, include_start: bool = True,
             progress: bool = False, raise_diverged: bool = True) -> RolloutResult:
    """Simulate ``n_frames`` frames of ``solver`` (:class:`gdgen.sim.ReducedSolver`): each frame
    is ``cfg.substeps`` steps of dt / substeps. include_start: frame 0 is the initial state
    (observed/novel semantics); otherwise frame 0 is one frame after it (future semantics).
    ``state0`` (default rest) is projected onto the free directions first. Raises Diverged unless
    ``raise_diverged`` is False (then the reason is in the result).

    Energy guard (``cfg.energy_guard``). Backward Euler's step from (Z_n, V_n) satisfies, by its
    optimality condition M (V_n+1 - V_n) / h = -grad Pi(Z_n+1) (Pi = Psi - <F_ext, Z> + the
    fixed / floor penalties E_pen, damping and friction adding their dissipation),

        E_n+1 - E_n = -1/2 |V_n+1 - V_n|^2_M - D_Pi(Z_n, Z_n+1) - (dissipation),

    E = 1/2 |V|^2_M + Pi, D_Pi the Bregman divergence of Pi, >= 0 where Pi is convex along the
    step: the total energy does not rise. E_mech = 1/2 |V|^2_M + Psi - <F_ext, Z> excludes the
    penalties, which store E_pen >= 0, so E_mech(n) <= E_mech(0) + E_pen(0). "step": a rise
    beyond that plus the Newton tolerance of the steps taken, n tol2 / h^2 (tol2 the
    converged squared distance, h^2 |Z - Z*|^2_A, of :mod:`gdgen.sim.integrator`, each step's
    potential off its minimum by <= tol2 / (2 h^2)), raises Diverged; each step's own guarantee
    (the incremental potential below its value at Z_n) is checked by the integrator. A
    non-convex elastic energy (buckling, near inversion) can gain up to 1/2 h^2 |V|^2_(K-) per
    step (K- the negative part of its Hessian), which this guard also reports. "scale": a rise
    by more than 10 x max(|E_mech(0)|, m |a| L) (a = the load per unit mass, L the bbox
    diagonal) only."""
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
    step_guard = solver.cfg.energy_guard == "step"
    h = float(solver.h)
    tol2 = (solver.cfg.tol * sys_.scale_len) ** 2 * mtot
    e_pen0 = solver.potential.penalty_energy(Z, h) if step_guard else 0.0
    n_done = 0
    state = State(Z, V)
    reason = None
    # the dense systems are small: threaded BLAS only adds spin contention with Taichi
    with threadpool_limits(1, user_api="blas"):
        try:
            for _ in it:
                for _ in range(max(1, int(solver.cfg.substeps))):
                    solver.integrator.step(state, state, control, solver.h)
                    n_done += 1
                e_mech = solver.mechanical_energy(state.Z, state.V, Fext)
                if not np.isfinite(e_mech):
                    raise Diverged(f"mechanical energy is {e_mech} J after {n_done} steps")
                if step_guard:
                    allowed = (e_pen0 + n_done * tol2 / h**2 + 1e-10 * (abs(e_mech0) + e_scale)
                               + n_done * solver.potential.roundoff_energy())
                    if e_mech - e_mech0 > allowed:
                        raise Diverged(f"mechanical energy grew from {e_mech0:.6g} J to {e_mech:.6g} J (by "
                                       f"{e_mech - e_mech0:.3g} J) in {n_done} steps (backward Euler allows "
                                       f"{allowed:.3g} J: the penalties' start energy "
                                       "and the Newton tolerance): energy gain")
                elif e_mech - e_mech0 > 10.0 * e_scale:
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
