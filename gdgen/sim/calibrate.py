"""Calibration of the scalars the energy training does not determine, and the three rollouts.

Method (robust search, no differentiable simulation). Each candidate (s, gamma) is scored by
simulating the observed window from rest under the scene's gravity with a cheaper solver
(``calib_cubature`` points, ``calib_max_iter`` Newton iterations) and measuring the mean point
distance to the observation (tracked) or the Chamfer distance (untracked), normalised by the
rest bbox diagonal; a diverged candidate scores +inf.

1. global stiffness scale s (all moduli multiplied by s; the energy training fixes E only up
   to a scale relative to the mass): log-spaced grid of ``n_grid`` values over
   ``s0 * 10^[-decades, +decades]`` with s0 chosen so the scaled median E_iso equals
   ``E_ref = 100 rho |g| L`` (a body whose static gravity sag is ~1 % of its size L), then
   ``n_golden`` golden-section iterations on log s inside the bracket of the best grid point,
   all undamped (if every grid point diverges undamped: at the weakest damping candidate
   under which one does not);
2. strain-rate damping gamma (s): the candidates ``damping_grid`` x dt scored at that s;
3. joint refinement (``joint``, with two or more damping candidates): s and gamma trade off
   (damping slows the motion as a softer body does), so the search minimises the profile
   P(gamma) = min_s loss(s, gamma) over the damping candidates. P at one gamma is a bounded
   Brent search on log s within +-``joint_decades`` of the best s so far (moved along when its
   minimum lies at an edge) to ``joint_xtol`` decades; starting at the gamma of step 2, the
   profiles of its neighbours in the sorted candidate list are evaluated and the search moves
   to a better one until neither neighbour improves (a descent over the candidate index).

Fallback (``fallback``): when every candidate of the search diverges, the search runs again
with a more robust solver (``fallback_substeps`` backward-Euler steps per frame, the full
solver's Newton iteration cap, and the damping candidates extended to 3, 10, 30 dt), then,
if that also diverges everywhere, over a grid extended by ``fallback_decades`` on both sides.
If no candidate completes the observed window even then, the candidate whose rollout stayed
finite over the most frames is kept (ties: the lower error over those frames, then the scale
closer to s0) with loss +inf, and ``"frames_finite"`` says how far it got. The result says
what was done under ``"fallback"`` (None when the plain search succeeded) and which solver
settings the rollouts need under ``"solver_overrides"``. ``fallback=False`` raises
:class:`gdcore.methods.Diverged` instead.

Future rollouts start from the least-squares projection of the last observed frame onto the
reduced DOFs, Z_T = argmin |phi(Z) - x_T|^2_M, with a velocity fitted to the last frames, held
when the scene has settled (:mod:`gdgen.sim.future`; untracked observations: the end state of
the simulated observed window instead), and use their own (s, gamma) from
:func:`calibrate_continuation`: the same search scoring rollouts started from the projected
middle frame of the observed window against its second half.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import minimize_scalar

from gdcore.methods import Diverged
from gdcore.metrics import score_segment, tracked_l2
from gdgen.sim.config import SolverConfig
from gdgen.sim.future import FutureConfig, estimate_start, rollout_future
from gdgen.sim.guard import GuardConfig, guarded_simulate
from gdgen.sim.integrator import State
from gdgen.sim.reduced_solver import ReducedSolver
from gdgen.sim.rollout import RolloutResult

#: damping candidates (x dt) added to the grid by the robust fallback
FALLBACK_DAMPING = (3.0, 10.0, 30.0)


@dataclass
class CalibConfig:
    """Settings of :func:`calibrate` (see the module docstring for the search)."""

    n_grid: int = 9
    decades: float = 3.0
    n_golden: int = 5
    damping_grid: tuple = (0.0, 0.03, 0.1, 0.3, 1.0)  # x dt
    calib_cubature: int = 300
    calib_max_iter: int = 12
    calib_frames: int | None = None  # frames of the observed window used (None: all)
    # joint (s, gamma) refinement: profile descent over the damping candidates, ~10 rollouts per
    # profile. On by default: it recovers a known (s, gamma) in all five cases of
    # tests/gdgen/test_calibrate_known.py (the sequential search: 3 of 5, and 2 of 5 with the
    # method's default grid), for 2.5-4x the rollouts (34-57 against 19 there); GDGen fit of the
    # zoo pile-bullet-s0 scene, default preset: calibration 52 -> 136 s, continuation loss
    # 0.074 -> 0.065; cabinet, quick preset: fit 36 -> 40 s, future L2 0.049 -> 0.038
    joint: bool = True
    # the same refinement in the continuation calibration (calibrate_continuation, 8 damping
    # candidates): off by default for its cost. Cabinet, quick preset: future L2 0.0492 (off) vs
    # 0.0379 (on) for a continuation calibration of 1.2 s vs 7.8 s; zoo door-hinge-z-limit-s1,
    # quick preset on the loaded 2-core machine: 4.8 s (sequential) vs 54 s, future Chamfer
    # 2.5e-4 vs 1.5e-4
    joint_future: bool = False
    # where the continuations of calibrate_continuation start, as fractions of the observed
    # window (several: their losses averaged)
    future_starts: tuple = (0.5,)
    joint_decades: float = 0.1      # half-width (decades of s) of a profile's Brent bracket
    # Brent tolerance on log10 s (0.01 decades: s to 2.3 %). Against 1e-3, measured on five
    # default-preset fits (cabinet_2000 and zoo door-hinge-z-limit-s0, soft-solid-s0, rope-s1,
    # pendulum-ball-s1): rollouts 48/63/48/34/35 -> 40/39/38/27/26, the final solver's observed
    # loss within -0.6 % .. +0.35 % (docs/decisions.md "Joint (s, gamma) calibration search")
    joint_xtol: float = 1e-2
    joint_max_eval: int = 20        # cap on rollouts per Brent search (it stops at joint_xtol first, ~6)
    joint_max_moves: int = 4        # bracket moves per profile when its minimum is at an edge
    # when every candidate diverges: robust solver, then an extended grid (False: raise Diverged)
    fallback: bool = True
    fallback_substeps: int = 4      # x the solver's substeps
    fallback_decades: float = 3.0   # grid extension on both sides


def make_solver(model, scene, cfg: SolverConfig) -> ReducedSolver:
    return ReducedSolver(model, scene.dt, fixed=scene.fixed, floor=scene.floor, config=cfg)


def reference_scale(model, scene) -> float:
    """s0 such that s0 * median(E_iso) = 100 rho |g| L (Pa); the median over the finite moduli
    (of max_k E_k where no E_iso is positive; 1 Pa where none is)."""
    rho = float(np.sum(scene.mass) / max(np.sum(scene.volume), 1e-30))
    g = float(np.linalg.norm(scene.gravity)) or 9.81
    E_ref = 100.0 * rho * g * scene.bbox_diag
    E = np.asarray(model.E, float)
    E_iso, E_max = (E[:, 0], E.max(1)) if E.ndim == 2 else (E, E)
    E_med = _finite_median(E_iso)
    if not E_med > 0:
        E_med = _finite_median(E_max)
    return E_ref / (E_med if E_med > 0 else 1.0)


def _finite_median(v: np.ndarray) -> float:
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else 0.0


def observed_loss(solver: ReducedSolver, scene, n_frames: int | None = None, start: int = 0) -> float:
    """Normalised error of a rollout against the observed window: from rest (``start`` = 0)
    or, for ``start`` > 0 (tracked only), from the projected state of frame ``start`` with the
    finite-difference velocity of frames start-1, start (the continuation the future uses).
    A diverged rollout scores +inf."""
    return _window_score(solver, scene, n_frames, start)[0]


def _window_score(solver: ReducedSolver, scene, n_frames: int | None, start: int) -> tuple[float, int, float]:
    """(loss, frames simulated before any divergence, loss over those frames): loss is +inf
    when the rollout diverged; the partial loss is +inf when fewer than two frames survived."""
    seg = scene.observed
    T = seg.n_frames if n_frames is None else min(n_frames, seg.n_frames)
    g = seg.gravity if seg.gravity is not None else scene.gravity
    state0 = None
    if start > 0:
        Z1 = solver.project_points(seg.points[start])
        state0 = State(Z1, (Z1 - solver.project_points(seg.points[start - 1])) / scene.dt)
    res = solver.simulate(T - start, solver.control(g, seg.external_force(scene.n_points)), state0,
                          raise_diverged=False)
    n_ok = int(len(res.points))
    if n_ok < 2:
        return float("inf"), n_ok, float("inf")
    ref = _truncate(seg, start + n_ok, start)
    # tracked: the L2 alone (the Chamfer, a kd-tree query per frame, would go unused)
    partial = float(tracked_l2(res.points, ref.points, scene.bbox_diag) if seg.tracked
                    else score_segment(res.points, ref, scene.bbox_diag)["chamfer"])
    return (float("inf") if res.diverged is not None else partial), n_ok, partial


def _truncate(seg, T, start=0):
    if T == seg.n_frames and start == 0:
        return seg
    return replace(seg, time=seg.time[start:T], points=None if seg.points is None else seg.points[start:T],
                   frames=None if seg.frames is None else seg.frames[start:T])


class _Search:
    """The (s, gamma) search of :func:`calibrate` with one solver setting: a cache of scored
    candidates keyed by (log10 s, gamma)."""

    def __init__(self, solver: ReducedSolver, scene, calib: CalibConfig, start: int):
        self.solver, self.scene, self.calib, self.start = solver, scene, calib, start
        self.cache: dict[tuple[float, float], tuple[float, int, float]] = {}

    def score(self, log_s: float, gamma: float = 0.0) -> tuple[float, int, float]:
        """(loss, frames finite, partial loss) of a candidate; with several start frames the
        mean loss over their continuations (+inf if one diverged), the fewest frames finite and
        the mean partial loss."""
        key = (round(float(log_s), 9), float(gamma))
        if key not in self.cache:
            self.solver.set_stiffness_scale(10.0**log_s)
            self.solver.set_damping(gamma)
            starts = self.start if isinstance(self.start, tuple) else (self.start,)
            parts = [_window_score(self.solver, self.scene, None if st > 0 else self.calib.calib_frames, st)
                     for st in starts]
            self.cache[key] = parts[0] if len(parts) == 1 else (
                float(np.mean([p[0] for p in parts])), min(p[1] for p in parts), float(np.mean([p[2] for p in parts])))
        return self.cache[key]

    def loss(self, log_s: float, gamma: float = 0.0) -> float:
        return self.score(log_s, gamma)[0]

    def stiffness(self, grid: np.ndarray, gamma: float = 0.0) -> tuple[float, float, list[float]]:
        """Grid + golden section on log s at damping gamma: (best log s, its loss, the grid losses)."""
        c = self.calib
        vals = [self.loss(float(x), gamma) for x in grid]
        i = int(np.argmin(vals))
        best_x, best_v = float(grid[i]), float(vals[i])
        if not np.isfinite(best_v):
            return best_x, best_v, vals
        r = (math.sqrt(5.0) - 1.0) / 2.0
        a, b = float(grid[max(i - 1, 0)]), float(grid[min(i + 1, len(grid) - 1)])
        x1, x2 = b - r * (b - a), a + r * (b - a)
        f1, f2 = self.loss(x1, gamma), self.loss(x2, gamma)
        for _ in range(max(0, c.n_golden - 1)):
            if f1 < f2:
                b, x2, f2 = x2, x1, f1
                x1 = b - r * (b - a)
                f1 = self.loss(x1, gamma)
            else:
                a, x1, f1 = x1, x2, f2
                x2 = a + r * (b - a)
                f2 = self.loss(x2, gamma)
        for x, v in ((x1, f1), (x2, f2)):
            if v < best_v:
                best_x, best_v = float(x), float(v)
        return best_x, best_v, vals

    def profile(self, gamma: float, centre: float) -> tuple[float, float]:
        """min over log s of loss(s, gamma) near ``centre``: bounded Brent on
        [centre - w, centre + w], moved by w while the minimum lies at an edge."""
        c = self.calib
        w, tol = float(c.joint_decades), float(c.joint_xtol)
        lo, hi = centre - w, centre + w
        best = (centre, self.cache.get((round(float(centre), 9), float(gamma)), (math.inf,))[0])
        for _ in range(max(0, c.joint_max_moves) + 1):
            seen: list[tuple[float, float]] = []

            def f(x, _seen=seen):
                v = self.loss(float(x), gamma)
                _seen.append((float(x), v))
                return v if np.isfinite(v) else 1e6  # finite stand-in so the parabola steps stay defined

            minimize_scalar(f, bounds=(lo, hi), method="bounded",
                            options={"xatol": tol, "maxiter": max(3, int(c.joint_max_eval))})
            x, v = min(seen, key=lambda t: t[1])
            if v < best[1]:
                best = (x, v)
            if not np.isfinite(v):
                break
            if x - lo <= 2.0 * tol:
                lo, hi = lo - w, hi - w
            elif hi - x <= 2.0 * tol:
                lo, hi = lo + w, hi + w
            else:
                break
        return best

    def joint(self, gammas: list[float], best_x: float, k: int) -> tuple[float, float, float, int]:
        """Profile descent over the sorted damping candidates from index k:
        (log s, gamma, loss, number of profiles evaluated)."""
        prof: dict[int, tuple[float, float]] = {k: self.profile(gammas[k], best_x)}
        while True:
            for j in (k - 1, k + 1):
                if 0 <= j < len(gammas) and j not in prof:
                    prof[j] = self.profile(gammas[j], prof[k][0])
            j = min((j for j in (k - 1, k, k + 1) if j in prof), key=lambda j: prof[j][1])
            if j == k or not prof[j][1] < prof[k][1]:
                break
            k = j
        x, v = prof[k]
        return x, gammas[k], v, len(prof)


def _search(search: _Search, grid: np.ndarray, gammas: list[float]) -> dict:
    """Steps 1-3 of the module docstring on one solver setting; when the whole grid diverges
    undamped, step 1 runs at the next stronger damping candidate until some grid point does not."""
    calib = search.calib
    for g0 in gammas:
        best_x, best_v, vals = search.stiffness(grid, g0)
        if np.isfinite(best_v):
            break
    out = {"grid_log10_s": [float(x) for x in grid], "grid_loss": [float(v) for v in vals], "grid_damping": g0,
           "profiles": 0}
    best_g = g0
    if np.isfinite(best_v):
        scored = [(search.loss(best_x, g) if g != g0 else best_v) for g in gammas]
        k = int(np.argmin(scored))  # ties: the smaller gamma (gamma = 0 first)
        best_v, best_g = float(scored[k]), gammas[k]
        if calib.joint and len(gammas) >= 2:
            x, g, v, n_prof = search.joint(gammas, best_x, k)
            out["profiles"] = n_prof
            if v < best_v:
                best_x, best_g, best_v = x, g, v
    out.update(log_s=best_x, damping=best_g, loss=best_v)
    return out


def calibrate(model, scene, solver_cfg: SolverConfig, calib: CalibConfig | None = None, start: int | tuple = 0,
              damping_grid=None, center_scale: float | None = None) -> dict:
    """Fit the stiffness scale s and the damping gamma (s) on ``scene.observed`` (module docstring).

    Returns a dict: ``stiffness_scale``, ``damping`` (s), ``loss`` (normalised L2 or Chamfer;
    over the frames that stayed finite when the last-resort fallback was taken),
    ``evaluations`` (scored rollouts), ``profiles`` (joint-refinement profiles), ``time_s``,
    ``fallback`` (None, or what the fallback did), ``solver_overrides`` (SolverConfig fields the
    rollouts need, {} without fallback), ``reference_scale``, ``start_frame``, the grid and its
    losses. ``start`` > 0: score continuations from projected frame ``start`` (see
    :func:`observed_loss`); a tuple of frames: the mean of their continuations' losses. ``center_scale``: the grid centre (default :func:`reference_scale`).
    Raises Diverged when every candidate diverges and ``calib.fallback`` is False."""
    calib = calib or CalibConfig()
    t0 = time.perf_counter()
    if scene.observed is None:
        raise ValueError("calibration needs scene.observed")
    s0 = reference_scale(model, scene) if center_scale is None else float(center_scale)
    grid = np.log10(s0) + np.linspace(-calib.decades, calib.decades, calib.n_grid)
    gammas = sorted({float(g) * scene.dt for g in (calib.damping_grid if damping_grid is None else damping_grid)}
                    | {0.0})
    cfg = replace(solver_cfg, n_cubature=min(solver_cfg.n_cubature, calib.calib_cubature),
                  max_iter=min(solver_cfg.max_iter, calib.calib_max_iter), damping=0.0)
    searches = [_Search(make_solver(model, scene, cfg), scene, calib, start)]
    res = _search(searches[0], grid, gammas)
    fallback, overrides = None, {}
    if not np.isfinite(res["loss"]) and calib.fallback:
        substeps = max(1, int(solver_cfg.substeps)) * max(1, int(calib.fallback_substeps))
        overrides = {"substeps": substeps}
        robust = replace(cfg, substeps=substeps, max_iter=max(cfg.max_iter, solver_cfg.max_iter))
        gammas_r = sorted(set(gammas) | {g * scene.dt for g in FALLBACK_DAMPING})
        searches.append(_Search(make_solver(model, scene, robust), scene, calib, start))
        res = _search(searches[-1], grid, gammas_r)
        what = (f"every candidate diverged; robust solver ({substeps} substeps per frame, "
                f"{robust.max_iter} Newton iterations, damping up to {FALLBACK_DAMPING[-1]:g} dt)")
        fallback = what
        if not np.isfinite(res["loss"]):
            ext, D = float(calib.fallback_decades), float(grid[1] - grid[0]) if len(grid) > 1 else 1.0
            steps = D * np.arange(1, max(1, int(math.ceil(ext / D - 1e-9))) + 1)
            wide = np.concatenate([grid[0] - steps[::-1], grid, grid[-1] + steps])
            res = _search(searches[-1], wide, gammas_r)
            fallback = what + f" and the grid extended by {ext:g} decades on both sides"
        if not np.isfinite(res["loss"]):  # last resort: the candidate that stayed finite longest
            # most frames finite, then the lower error over them, then the closer to s0
            (ls, g), (_, n_ok, part) = max(searches[-1].cache.items(), key=lambda kv: (
                kv[1][1], -kv[1][2], -abs(kv[0][0] - math.log10(s0)), -kv[0][1]))
            T = scene.observed.n_frames - (max(start) if isinstance(start, tuple) else start)
            res.update(log_s=ls, damping=g, partial_loss=part, frames_finite=n_ok)
            how = (f"{n_ok} of {T} frames, loss {part:.3g} over them" if np.isfinite(part)
                   else "every one diverged in its first step")
            fallback += f"; no candidate completed the observed window: kept the one that stayed finite longest ({how})"
    if not np.isfinite(res["loss"]) and not calib.fallback:
        raise Diverged("calibration: every stiffness candidate diverged on the observed window")
    out = {"stiffness_scale": float(10.0**res["log_s"]), "damping": float(res["damping"]), "loss": float(res["loss"]),
           "start_frame": start, "evaluations": sum(len(s.cache) for s in searches), "profiles": res["profiles"],
           "fallback": fallback, "solver_overrides": overrides, "reference_scale": s0,
           "time_s": time.perf_counter() - t0, "grid_log10_s": res["grid_log10_s"], "grid_loss": res["grid_loss"]}
    for k in ("partial_loss", "frames_finite"):
        if k in res:
            out[k] = res[k]
    return out


def calibrate_continuation(model, scene, solver_cfg: SolverConfig, calib: CalibConfig | None = None,
                           main: dict | None = None) -> dict | None:
    """Calibration for the future rollout: the same search, scoring rollouts that start from
    the projected state of observed frames (with their finite-difference velocity) against the
    rest of the observed window (the frames at the fractions ``calib.future_starts`` of the
    window, their losses averaged), with a wider damping grid (up to 30 dt: heavy
    damping is how a physics rollout can hold a pose). None when the observation is
    untracked or too short (the future then uses the main calibration). With ``main`` (the
    result of :func:`calibrate`), the stiffness search spans +-1 decade around its scale."""
    obs = scene.observed
    if obs is None or not obs.tracked or obs.n_frames < 6:
        return None
    calib = calib or CalibConfig()
    if main is not None:  # search +-1 decade around the main calibration, cheaper
        calib = replace(calib, decades=1.0, n_grid=max(3, calib.n_grid // 2 + 1), n_golden=max(1, calib.n_golden // 2))
    calib = replace(calib, joint=calib.joint and calib.joint_future)
    T = obs.n_frames
    starts = tuple(sorted({min(max(1, int(f * T)), T - 3) for f in calib.future_starts}))
    return calibrate(model, scene, solver_cfg, calib, start=starts[0] if len(starts) == 1 else starts,
                     damping_grid=tuple(calib.damping_grid) + (3.0, 10.0, 30.0),
                     center_scale=None if main is None else main["stiffness_scale"])


def segment_rollout(model, scene, segment: str, solver_cfg: SolverConfig, progress: bool = False,
                    future: FutureConfig | None = None, guard: GuardConfig | None = None) -> RolloutResult:
    """Physics rollout of ``segment`` ('observed' | 'future' | 'novel') on the sample points with
    a fresh solver: a :class:`RolloutResult` (points (T,N,3) m, DOFs (T,3,K), Newton statistics,
    ``report``: what the guard did). observed / novel start from rest (frame 0 = rest) under
    the rollout guard ``guard`` (default :class:`GuardConfig`, :mod:`gdgen.sim.guard`); future
    continues from the last observed frames (:func:`gdgen.sim.future.rollout_future` with
    ``future``, default :class:`FutureConfig`; untracked observations: from the end of the
    simulated observed window)."""
    seg = scene.segment(segment)
    if seg is None:
        raise ValueError(f"scene '{scene.name}' has no '{segment}' segment")
    solver = make_solver(model, scene, solver_cfg)
    N = scene.n_points
    if segment in ("observed", "novel"):
        def begin(s):
            return s.rest_state(), s.control(seg.gravity, seg.external_force(N)), None

        return guarded_simulate(solver, seg.n_frames, begin, guard or GuardConfig(), segment,
                                progress=progress).result
    g = seg.gravity if seg.gravity is not None else scene.observed.gravity
    control = solver.control(g, seg.external_force(N))
    obs = scene.observed
    if obs.tracked and obs.n_frames >= 2:
        return rollout_future(solver, scene, seg.n_frames, control, future, progress=progress)
    return solver.simulate(seg.n_frames, control, end_state(solver, scene), include_start=False, progress=progress)


def end_state(solver: ReducedSolver, scene, future: FutureConfig | None = None) -> State:
    """State (Z_T, V_T) at the end of the observed window: tracked, the start estimate of
    :func:`gdgen.sim.future.estimate_start`; untracked,
    the end of the observed window simulated from rest."""
    obs = scene.observed
    if obs.tracked and obs.n_frames >= 2:
        return estimate_start(solver, scene, future or FutureConfig()).state
    res = solver.simulate(obs.n_frames, solver.control(obs.gravity, obs.external_force(scene.n_points)))
    return State(res.Z[-1], res.V[-1])
