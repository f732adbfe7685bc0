"""Calibration of the scalars the energy training does not determine, and the three rollouts.

Method (robust search, no differentiable simulation):

1. global stiffness scale s (all moduli multiplied by s; the energy training fixes E only up
   to a scale relative to the mass): log-spaced grid of ``n_grid`` values over
   ``s0 * 10^[-decades, +decades]`` with s0 chosen so the scaled median E_iso equals
   ``E_ref = 100 rho |g| L`` (a body whose static gravity sag is ~1 % of its size L), then
   ``n_golden`` golden-section iterations on log s inside the bracket of the best grid point;
2. strain-rate damping gamma (s) on a grid of ``damping_grid`` x dt at the calibrated s;

each candidate scored by simulating the observed window from rest under the scene's
gravity with a cheaper solver (``calib_cubature`` points) and measuring the mean point
distance to the observation (tracked) or the Chamfer distance (untracked), normalised by the
rest bbox diagonal. A diverged candidate scores +inf. Future rollouts start from the
least-squares projection of the last two observed frames onto the reduced DOFs,
Z_t = argmin |phi(Z) - x_t|^2_M, with the backward-Euler velocity (Z_T - Z_{T-1}) / dt
(untracked observations: the end state of the simulated observed window instead), and use
their own (s, gamma) from :func:`calibrate_continuation`: the same search scoring rollouts
started from the projected middle frame of the observed window against its second half.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from gdcore.methods import Diverged
from gdcore.metrics import score_segment
from gdgen.sim.config import SolverConfig
from gdgen.sim.integrator import State
from gdgen.sim.reduced_solver import ReducedSolver
from gdgen.sim.rollout import RolloutResult


@dataclass
class CalibConfig:
    n_grid: int = 9
    decades: float = 3.0
    n_golden: int = 5
    damping_grid: tuple = (0.0, 0.03, 0.1, 0.3, 1.0)  # x dt
    calib_cubature: int = 300
    calib_max_iter: int = 12
    calib_frames: int | None = None  # frames of the observed window used (None: all)


def make_solver(model, scene, cfg: SolverConfig) -> ReducedSolver:
    return ReducedSolver(model, scene.dt, fixed=scene.fixed, floor=scene.floor, config=cfg)


def reference_scale(model, scene) -> float:
    """s0 such that s0 * median(E_iso) = 100 rho |g| L (Pa)."""
    rho = float(np.sum(scene.mass) / max(np.sum(scene.volume), 1e-30))
    g = float(np.linalg.norm(scene.gravity)) or 9.81
    E_ref = 100.0 * rho * g * scene.bbox_diag
    E = np.asarray(model.E, float)
    E_med = float(np.median(E[:, 0] if E.ndim == 2 else E))
    if E_med <= 0:
        E_med = float(np.median(E.max(1))) if E.ndim == 2 else 1.0
    return E_ref / max(E_med, 1e-30)


def observed_loss(solver: ReducedSolver, scene, n_frames: int | None = None, start: int = 0) -> float:
    """Normalised error of a rollout against the observed window: from rest (``start`` = 0)
    or, for ``start`` > 0 (tracked only), from the projected state of frame ``start`` with the
    finite-difference velocity of frames start-1, start (the continuation the future uses).
    A diverged rollout scores +inf."""
    seg = scene.observed
    T = seg.n_frames if n_frames is None else min(n_frames, seg.n_frames)
    g = seg.gravity if seg.gravity is not None else scene.gravity
    state0 = None
    if start > 0:
        Z1 = solver.project_points(seg.points[start])
        state0 = State(Z1, (Z1 - solver.project_points(seg.points[start - 1])) / scene.dt)
    res = solver.simulate(T - start, solver.control(g, seg.external_force(scene.n_points)), state0,
                          raise_diverged=False)
    if res.diverged is not None:
        return float("inf")
    sub = _truncate(seg, T, start)
    s = score_segment(res.points, sub, scene.bbox_diag)
    return float(s.get("l2", s["chamfer"]))


def _truncate(seg, T, start=0):
    if T == seg.n_frames and start == 0:
        return seg
    return replace(seg, time=seg.time[start:T], points=None if seg.points is None else seg.points[start:T],
                   frames=None if seg.frames is None else seg.frames[start:T])


def calibrate(model, scene, solver_cfg: SolverConfig, calib: CalibConfig | None = None, start: int = 0,
              damping_grid=None, center_scale: float | None = None) -> dict:
    """Fit stiffness scale and damping on ``scene.observed``; returns a dict with
    ``stiffness_scale``, ``damping``, ``loss`` (normalised L2 or Chamfer), ``evaluations``, ``time_s``.
    ``start`` > 0: score continuations from projected frame ``start`` (see :func:`observed_loss`)."""
    calib = calib or CalibConfig()
    t0 = time.perf_counter()
    if scene.observed is None:
        raise ValueError("calibration needs scene.observed")
    cfg = replace(solver_cfg, n_cubature=min(solver_cfg.n_cubature, calib.calib_cubature),
                  max_iter=min(solver_cfg.max_iter, calib.calib_max_iter), damping=0.0)
    solver = make_solver(model, scene, cfg)
    s0 = reference_scale(model, scene) if center_scale is None else float(center_scale)
    cache: dict[float, float] = {}

    def loss_at(log_s: float, gamma: float = 0.0) -> float:
        key = (round(log_s, 9), gamma)
        if key not in cache:
            solver.set_stiffness_scale(10.0**log_s)
            solver.set_damping(gamma)
            n = None if start > 0 else calib.calib_frames
            cache[key] = observed_loss(solver, scene, n, start)
        return cache[key]

    grid = np.log10(s0) + np.linspace(-calib.decades, calib.decades, calib.n_grid)
    vals = [loss_at(float(x)) for x in grid]
    i = int(np.argmin(vals))
    lo = grid[max(i - 1, 0)]
    hi = grid[min(i + 1, len(grid) - 1)]
    best_x, best_v = float(grid[i]), float(vals[i])
    # golden section on log s inside [lo, hi]
    r = (np.sqrt(5) - 1) / 2
    a, b = float(lo), float(hi)
    c, d = b - r * (b - a), a + r * (b - a)
    fc, fd = loss_at(c), loss_at(d)
    for _ in range(max(0, calib.n_golden - 1)):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - r * (b - a)
            fc = loss_at(c)
        else:
            a, c, fc = c, d, fd
            d = a + r * (b - a)
            fd = loss_at(d)
    for x, v in ((c, fc), (d, fd)):
        if v < best_v:
            best_x, best_v = float(x), float(v)
    # damping at the calibrated stiffness
    best_g = 0.0
    for gm in (calib.damping_grid if damping_grid is None else damping_grid):
        gamma = float(gm) * scene.dt
        if gamma == 0.0:
            continue
        v = loss_at(best_x, gamma)
        if v < best_v:
            best_v, best_g = v, gamma
    if not np.isfinite(best_v):
        raise Diverged("calibration: every stiffness candidate diverged on the observed window")
    return {"stiffness_scale": float(10.0**best_x), "damping": best_g, "loss": best_v, "start_frame": start,
            "evaluations": len(cache), "reference_scale": s0, "time_s": time.perf_counter() - t0,
            "grid_log10_s": [float(x) for x in grid], "grid_loss": [float(v) for v in vals]}


def calibrate_continuation(model, scene, solver_cfg: SolverConfig, calib: CalibConfig | None = None,
                           main: dict | None = None) -> dict | None:
    """Calibration for the future rollout: the same search, scoring rollouts that start from
    the projected state of the middle observed frame (with its finite-difference velocity)
    against the rest of the observed window, with a wider damping grid (up to 30 dt: heavy
    damping is how a physics rollout can hold a pose). None when the observation is
    untracked or too short (the future then uses the main calibration). With ``main`` (the
    result of :func:`calibrate`), the stiffness search spans +-1 decade around its scale."""
    obs = scene.observed
    if obs is None or not obs.tracked or obs.n_frames < 6:
        return None
    calib = calib or CalibConfig()
    if main is not None:  # search +-1 decade around the main calibration, cheaper
        calib = replace(calib, decades=1.0, n_grid=max(3, calib.n_grid // 2 + 1), n_golden=max(1, calib.n_golden // 2))
    return calibrate(model, scene, solver_cfg, calib, start=obs.n_frames // 2,
                     damping_grid=tuple(calib.damping_grid) + (3.0, 10.0, 30.0),
                     center_scale=None if main is None else main["stiffness_scale"])


def segment_rollout(model, scene, segment: str, solver_cfg: SolverConfig, progress: bool = False) -> RolloutResult:
    """Physics rollout of ``segment`` ('observed' | 'future' | 'novel') on the sample points with
    a fresh solver: a :class:`RolloutResult` (points (T,N,3) m, DOFs (T,3,K), Newton statistics).
    observed / novel start from rest (frame 0 = rest); future continues from :func:`end_state`."""
    seg = scene.segment(segment)
    if seg is None:
        raise ValueError(f"scene '{scene.name}' has no '{segment}' segment")
    solver = make_solver(model, scene, solver_cfg)
    N = scene.n_points
    if segment in ("observed", "novel"):
        return solver.simulate(seg.n_frames, solver.control(seg.gravity, seg.external_force(N)), progress=progress)
    g = seg.gravity if seg.gravity is not None else scene.observed.gravity
    return solver.simulate(seg.n_frames, solver.control(g, seg.external_force(N)), end_state(solver, scene),
                           include_start=False, progress=progress)


def end_state(solver: ReducedSolver, scene) -> State:
    """State (Z_T, V_T) at the end of the observed window (see module docstring)."""
    obs = scene.observed
    if obs.tracked and obs.n_frames >= 2:
        Z1 = solver.project_points(obs.points[-1])
        Z0 = solver.project_points(obs.points[-2])
        return State(Z1, (Z1 - Z0) / scene.dt)
    res = solver.simulate(obs.n_frames, solver.control(obs.gravity, obs.external_force(scene.n_points)))
    return State(res.Z[-1], res.V[-1])
