"""The future rollout: a continuation of the observed window from its last frames.

Pipeline (each step a :class:`FutureConfig` switch; ``FutureConfig.paper()`` turns them all off):

1. start state. Z_T = argmin_Z |phi(Z) - x_T|^2_M, the mass-weighted least-squares projection of
   the last observed frame onto the reduced DOFs (:meth:`ReducedSystem.project_points`). Its
   velocity (``velocity_frames`` = k): the paper's backward difference (Z_T - Z_{T-1}) / dt
   (k = 2), or, k >= 3, the same difference of a least-squares quadratic p(t) = a + b t + c t^2
   fitted per DOF to the projections of the last k frames (t = 0 at the last one):
   V_T = (p(0) - p(-dt)) / dt = b - c dt. That is the velocity backward Euler carries in its state
   (V_n+1 = (Z_n+1 - Z_n) / h), exact for motion of constant acceleration, with the noise of
   one frame averaged over k (:func:`fitted_velocity`).
2. settled scene (``settle_speed`` > 0): when the net motion over the last ``settle_frames``
   frames, the mass-weighted RMS point displacement between the first and the last of them per
   unit time (:func:`net_speed`, blind to jitter about a pose), is below ``settle_speed`` x L
   (L the rest bbox diagonal), the scene has settled: V_T = 0 and, with ``equilibrium``, the
   model's static equilibrium is moved to the settled pose by a constant generalised load
   F_bal = grad Pi(Z_T) (Pi the static potential the step minimises with Z_n = Z_T, V_n = 0:
   elastic energy, fixed and floor penalties, minus the load's work; kinetic, damping and
   friction terms vanish there). The rollout's load is F_ext + F_bal, so grad Pi = 0 at Z_T and
   a state at rest at Z_T is a fixed point of every backward-Euler step: the model holds the
   settled pose unless the future's loading differs from the observed one (F_bal is computed
   under the observed window's loading, the one the pose settled under, so a changed load acts
   by its difference). |F_bal| / |F_ext| is reported: how far the fitted model's own
   equilibrium is from the observed pose.
3. residual (``residual``): the projection leaves r_i = x_T,i - phi_i(Z_T), the part of the last
   frame the reduced space does not represent; the future's points are
   x_T + phi(Z_t) - phi(Z_T) = phi(Z_t) + r, so a held state reproduces x_T rather than its
   projection.
4. guard (``retry_substeps``, ``max_motion``, ``on_blowup``; :mod:`gdgen.sim.guard`, the one
   shared with the rollouts from rest): a rollout that diverges (the solver's energy guard,
   non-finite or unbounded states) is run again with ``retry_substeps`` x the substeps per
   frame (the start estimated again for the shorter step); a rollout that still diverges, or
   whose largest point displacement from the start exceeds ``max_motion`` x L, is a blow-up:
   ``on_blowup = "raise"`` raises Diverged; "hold" returns the start pose held. The report
   (which the method copies into ``Fitted.info``) says which happened.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gdgen.sim.guard import GuardConfig, guarded_simulate
from gdgen.sim.integrator import Control, State
from gdgen.sim.rollout import RolloutResult


@dataclass
class FutureConfig:
    """Settings of the future rollout (module docstring; SI units, L = rest bbox diagonal)."""

    # Measured on the 33-scene zoo, GDGen quick preset, seed 0, from the same fits: the future
    # ratio (Chamfer / best trivial predictor) over the 25 scenes with a ratio, median / worst,
    # all switches on: 1 / 4.5e7; all off (paper()): 31 / 4.2e22 (docs/decisions.md).
    #
    # frames of the start-velocity fit: 2 = the paper's backward difference, >= 3 the difference
    # of a least-squares quadratic over that many frames (for noisy tracks; the zoo's are
    # noise-free, and there 5 frames gave a moving-scene median 0.565 against 0.555 with 2)
    velocity_frames: int = 2
    # settled when the net RMS point speed over the last settle_frames frames is below this x L
    # (1/s), i.e. it moves less than 1 % of its size per second; 0: never settled. On the zoo the
    # scenes at rest move < 1e-4 L/s, the slowly oscillating / jittering ones (a soft body on a
    # block, a slider on a spring, a chain swinging out) 4e-3 - 6e-3 L/s, the next ones 1.6e-2
    # L/s and up. Settled-scene median / worst ratio 1 / 4.5e7 on, 3.5e6 / 4.1e22 off
    settle_speed: float = 1e-2
    settle_frames: int = 10
    # settled: a constant generalised load balancing the model at the settled pose (off: the
    # settled start at rest with the model's own equilibrium, as bad as no settled detection)
    equilibrium: bool = True
    # the last frame's projection residual added to the predicted points (off: median ratio
    # 2.6, a held pose off by the projection error, 1e-5 - 1e-2 L)
    residual: bool = True
    # a diverged rollout is run again with this many x the substeps per frame (1: no retry)
    retry_substeps: int = 4
    # blow-up: a point displaced by more than this x L from the start (0: only divergence); the
    # zoo's future rollouts move up to 0.87 L
    max_motion: float = 3.0
    # what a blow-up gives: "hold" (the start pose held, reported) or "raise" (Diverged)
    on_blowup: str = "hold"

    @classmethod
    def paper(cls) -> "FutureConfig":
        """The paper's continuation: finite-difference velocity, no settled detection, no
        residual, a diverged rollout raises."""
        return cls(velocity_frames=2, settle_speed=0.0, equilibrium=False, residual=False, retry_substeps=1,
                   max_motion=0.0, on_blowup="raise")

    def validate(self) -> "FutureConfig":
        for name in ("velocity_frames", "settle_frames"):
            if int(getattr(self, name)) < 2:
                raise ValueError(f"FutureConfig.{name} must be >= 2, got {getattr(self, name)!r}")
        if not (np.isfinite(self.settle_speed) and self.settle_speed >= 0):
            raise ValueError(f"FutureConfig.settle_speed must be a finite number >= 0 (1/s), got {self.settle_speed!r}")
        self.guard().validate("FutureConfig")
        return self

    def guard(self) -> GuardConfig:
        """The future rollout's guard settings (:mod:`gdgen.sim.guard`)."""
        return GuardConfig(self.retry_substeps, self.max_motion, self.on_blowup)


@dataclass
class FutureStart:
    """The estimated start of a continuation: state (Z, V (3,K)), the projection residual (N,3) m
    of the last frame, whether the scene was found settled, its net RMS point speed (m/s) and the balancing load (3,K) N (None unless settled with
    ``equilibrium``)."""

    state: State
    residual: np.ndarray
    settled: bool
    speed: float
    balance: np.ndarray | None = None
    report: dict = field(default_factory=dict)


def fitted_velocity(Zs: np.ndarray, dt: float) -> np.ndarray:
    """Backward-Euler state velocity at the last of k frames Zs (k,3,K) spaced dt (s): k = 2, the
    difference (Z_1 - Z_0) / dt; k >= 3, b - c dt of the least-squares quadratic a + b t + c t^2
    through them (t_j = (j - k + 1) dt), which equals (p(0) - p(-dt)) / dt."""
    Zs = np.asarray(Zs, np.float64)
    k = len(Zs)
    if k < 2:
        raise ValueError(f"fitted_velocity needs at least 2 frames, got {k}")
    if k == 2:
        return (Zs[1] - Zs[0]) / dt
    t = (np.arange(k) - (k - 1)) * dt
    A = np.stack([np.ones(k), t, t * t], 1)                      # (k,3)
    coef, *_ = np.linalg.lstsq(A, Zs.reshape(k, -1), rcond=None)  # (3, 3K)
    return (coef[1] - coef[2] * dt).reshape(Zs.shape[1:])


def net_speed(points: np.ndarray, mass: np.ndarray, dt: float) -> float:
    """Net mass-weighted RMS point speed (m/s) over k frames of points (k,N,3) m spaced dt (s):
    sqrt(sum_i m_i |x_k-1,i - x_0,i|^2 / sum_i m_i) / ((k - 1) dt)."""
    x = np.asarray(points, np.float64)
    if len(x) < 2:
        raise ValueError(f"net_speed needs at least 2 frames, got {len(x)}")
    m = np.asarray(mass, np.float64)
    d2 = np.sum((x[-1] - x[0]) ** 2, axis=1)
    return float(np.sqrt(d2 @ m / max(m.sum(), 1e-300))) / ((len(x) - 1) * dt)


def balance_load(solver, Z: np.ndarray, control: Control) -> np.ndarray:
    """F_bal (3,K) N = grad Pi(Z): the gradient of the step's incremental potential at Z with
    Z_n = Z, V_n = 0 (its kinetic, damping and friction parts vanish there), so under the load
    control.load + F_bal, Z at rest is a fixed point of backward Euler."""
    ctx = solver.make_context(Z, np.zeros_like(Z), control.load)
    _, g, _ = solver.step_energy(Z, ctx, order=1)
    return np.asarray(g, np.float64)


def estimate_start(solver, scene, cfg: FutureConfig, end: int | None = None) -> FutureStart:
    """The continuation's start from the tracked observed frames up to ``end`` (exclusive,
    default all): module docstring, steps 1-3 (the balance under the observed loading)."""
    cfg.validate()
    obs = scene.observed
    T = obs.n_frames if end is None else int(end)
    if not obs.tracked or T < 2:
        raise ValueError(f"scene '{scene.name}': a continuation start needs >= 2 tracked observed frames")
    sys_ = solver.system
    k = min(int(cfg.velocity_frames), T)
    frames = np.asarray(obs.points[T - k:T], np.float64)
    Zs = np.stack([solver.project_points(x) for x in frames])
    Z = sys_.project(Zs[-1])
    for _ in range(4):  # a round-off fixed point of the projection every step applies to its start
        Zp = sys_.project(Z)
        if np.array_equal(Zp, Z):
            break
        Z = Zp
    V = sys_.project(fitted_velocity(Zs, scene.dt))
    ks = min(int(cfg.settle_frames), T)
    speed = net_speed(obs.points[T - ks:T], sys_.mass, scene.dt)
    settled = cfg.settle_speed > 0 and speed < cfg.settle_speed * sys_.scale_len
    balance = None
    report = {"velocity_frames": k, "net_speed_rel": speed / sys_.scale_len, "settled": bool(settled)}
    if settled:
        V = np.zeros_like(V)
        if cfg.equilibrium:
            g_obs = obs.gravity if obs.gravity is not None else scene.gravity
            control = solver.control(g_obs, obs.external_force(scene.n_points))
            balance = balance_load(solver, Z, control)
            w = np.linalg.norm(control.load)
            report["balance_rel"] = float(np.linalg.norm(balance) / w) if w > 0 else float(np.linalg.norm(balance))
    residual = frames[-1] - sys_.positions(Z)
    report["residual_rms_rel"] = float(np.sqrt(np.mean(np.sum(residual**2, 1)))) / sys_.scale_len
    return FutureStart(State(Z, V), residual, bool(settled), speed, balance, report)


def rollout_future(solver, scene, n_frames: int, control: Control, cfg: FutureConfig | None = None,
                   progress: bool = False) -> RolloutResult:
    """``n_frames`` frames continuing the observed window (frame 0 = one frame after its last):
    module docstring. ``RolloutResult.report`` says what the start estimate and the guard did."""
    cfg = (cfg or FutureConfig()).validate()

    first = solver

    def begin(s):  # the penalties' balance depends on h: estimated again for a retry's solver
        start = estimate_start(s, scene, cfg)
        ctl = control if s is first else s.control(control.gravity, control.forces)
        if start.balance is not None:
            ctl = Control(ctl.gravity, ctl.forces, ctl.load + start.balance)
        return start.state, ctl, start

    run = guarded_simulate(solver, n_frames, begin, cfg.guard(), "future", include_start=False, progress=progress)
    res, solver, start = run.result, run.solver, run.start
    report = dict(start.report, **run.report)
    points = res.points
    if cfg.residual:  # x_T + (phi(Z_t) - phi(Z_T)): exactly x_T while the state stays at Z_T
        x0 = solver.frames_to_points(start.state.Z[None])[0]
        points = np.asarray(scene.observed.points[-1], np.float64)[None] + (res.points - x0[None])
    return RolloutResult(res.Z, res.V, points, res.stats, res.diverged, report)
