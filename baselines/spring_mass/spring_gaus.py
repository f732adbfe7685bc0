"""Spring-Gaus baseline on 3D point supervision.

What the original does (Zhong et al., "Reconstruction and Simulation of Elastic Objects
with Spring-Mass 3D Gaussians", ECCV 2024): it reconstructs the object as 3D Gaussians from
multi-view video, samples the nodes of a spring network (its "anchor" points: voxel
down-sampling plus random points) inside it, connects each node to its k nearest nodes by
springs whose rest lengths come from the first frame, skins every Gaussian kernel to nearby
nodes by inverse-distance weights, and simulates the nodes with a differentiable
spring-mass integrator (semi-implicit Euler with substeps, gravity, damping, ground
collision with friction). The per-node spring stiffness (and damping, plus a few global
physical parameters) is learned by back-propagating a *rendering* loss through the
simulation and the Gaussian rasteriser; when the simulation blows up it retries with a
halved substep.

What we changed, and why: every method in this comparison is supervised by the same 3D
sample points rather than by images (the paper adapted all baselines to 3D point
supervision), so (1) the Gaussians are replaced by the scene's sample points (for GS
scenes these are the splat centres; splat covariances are not deformed), (2) the
rendering loss is replaced by the mean squared point displacement to the tracked observed
frames (normalised by the rest bbox diagonal squared; Chamfer distance when the
observation is untracked), (3) there is no appearance optimisation, (4) the scene's given
per-point masses are distributed to nodes through the skinning weights instead of a uniform
density, (5) nodes skinned mostly to the scene's ``fixed`` points are pinned, and the floor
(friction from the scene, restitution from the config) exists only if the scene has one,
(6) the stiffness is initialised by a coarse 1-D search over a global log-stiffness
before Adam refines per-node log-stiffness and log-damping (the original starts from a
hand-set value per dataset). The simulator is our Taichi implementation
(:mod:`baselines.spring_mass.solver`), differentiated with Taichi reverse-mode autodiff.

Rollouts: ``observed`` from rest under the observed gravity; ``novel`` from rest under the
novel gravity and force (per-point forces pushed to nodes by the skinning transpose);
``future``: node positions at the last three observed frames from the skinning's
Tikhonov-regularised least-squares inverse, velocity from the second-order backward
difference (3 x_T - 4 x_{T-1} + x_{T-2}) / (2 dt); then simulated forward. For untracked
observations (no correspondence to invert) the future starts from the fitted model's own
state at the end of its observed rollout. Fixed points are reported at their rest position.

Limits (inherent to an explicit spring-mass model, stated so the table can be read): the
stiffness is bounded by the substep budget (``max_substeps`` per frame with
h = cfl * 2 / (omega + gamma)), so rigid and articulated objects are approximated by the
stiffest stable springs and sag/wobble; kNN springs may join separate bodies closer than
``spring_radius`` voxels; points follow interpolated node *displacements* (no local
rotation), which is exact for translations and approximate for large rotations.
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from gdcore.methods import Diverged, Fitted, NotApplicable, check_rollout
from gdcore.metrics import chamfer_and_grad

from .network import NodeSkinning, make_nodes, make_skinning, make_springs


@dataclass
class SpringGausConfig:
    n_nodes: int = 300  # target number of voxel nodes
    random_node_frac: float = 0.1  # extra random nodes, fraction of the voxel nodes
    k_springs: int = 10  # springs per node (k nearest nodes)
    spring_radius: float = 2.5  # max spring rest length, in voxel sizes
    k_skin: int = 6  # nodes per sample point
    pin_fraction: float = 0.5  # nodes with more skinning weight on fixed points are pinned
    min_node_mass_frac: float = 0.2  # node mass floor, fraction of the median node mass
    restitution: float = 0.2  # floor restitution (friction comes from the scene)
    drag: float = 0.0  # velocity drag 1/s
    damping_ratio: float = 0.05  # initial dashpot damping ratio c = 2 zeta sqrt(k m)
    grid_points: int = 10  # global log-stiffness search before Adam (+4 refinement points)
    grid_span: float = 14.0  # searched range below the stability limit, in log(N/m)
    iters: int = 60  # Adam iterations
    lr: float = 0.05  # Adam step on log parameters
    fit_damping: bool = True
    patience: int = 4  # iterations without a new best before restarting from it with lr/2
    max_fit_seconds: float = 45.0  # wall-clock cap on the Adam loop (info["budget_cut"] says when it cut it)
    cfl: float = 0.7  # substep h = cfl * 2 / (omega_max + gamma_max) (the bound is conservative)
    min_substeps: int = 2
    max_substeps: int = 160  # per frame; bounds the stiffness that can be fitted
    max_halvings: int = 4  # divergence recovery: substep halvings before Diverged
    loss: str = "auto"  # "auto" (l2 if tracked else chamfer), "l2", "chamfer"
    gradient: str = "adjoint"  # "adjoint" (hand-written, one launch) or "autodiff" (Taichi, per substep)
    lsq_damp: float = 1e-3  # Tikhonov weight of the future-state least-squares inverse
    progress: bool = False  # force the tqdm bar even when stderr is not a TTY


QUICK = dict(n_nodes=60, random_node_frac=0.1, k_springs=8, grid_points=4, iters=6, max_substeps=24,
             max_fit_seconds=5.0)


def make_config(config: dict | None) -> SpringGausConfig:
    cfg = dict(config or {})
    preset = cfg.pop("preset", "default")
    base = SpringGausConfig()
    if preset == "quick":
        base = replace(base, **QUICK)
    elif preset != "default":
        raise ValueError(f"spring_gaus: unknown preset '{preset}' (default, quick)")
    names = {f.name for f in fields(SpringGausConfig)}
    bad = set(cfg) - names
    if bad:
        raise ValueError(f"spring_gaus: unknown config keys {sorted(bad)}; known: {sorted(names)}")
    out = replace(base, **cfg)
    _check_config(out)
    return out


def _check_config(c: SpringGausConfig) -> None:
    """One ValueError naming the key for values no fit can use (k_springs = 0, zero substeps, ...)."""
    import math

    def chk(name, ok, expected):
        if hasattr(c, name) and not ok:
            raise ValueError(f"spring_gaus: {name}: expected {expected} (got {getattr(c, name)!r})")

    def is_int(v, lo):
        return isinstance(v, int) and not isinstance(v, bool) and v >= lo

    def is_num(v, lo, strict=True):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and (
            v > lo if strict else v >= lo)

    for name, lo in (("n_nodes", 2), ("k_springs", 1), ("k_skin", 1), ("grid_points", 1), ("min_substeps", 1),
                     ("iters", 0), ("max_halvings", 0)):
        chk(name, is_int(getattr(c, name, lo), lo), f"an integer >= {lo}")
    chk("max_substeps", is_int(c.max_substeps, max(1, c.min_substeps)), f"an integer >= min_substeps ({c.min_substeps})")
    chk("loss", getattr(c, "loss", "auto") in ("auto", "l2", "chamfer"), "'auto', 'l2' or 'chamfer'")
    for name in ("lr", "cfl", "spring_radius", "max_fit_seconds", "grid_span"):
        chk(name, is_num(getattr(c, name, 1.0), 0), "a finite number > 0")
    for name in ("random_node_frac", "drag", "damping_ratio", "grad_clip", "lsq_damp", "min_node_mass_frac"):
        chk(name, is_num(getattr(c, name, 0.0), 0, strict=False), "a finite number >= 0")
    for name in ("pin_fraction", "restitution"):
        chk(name, is_num(getattr(c, name, 0.0), 0, strict=False) and getattr(c, name, 0.0) <= 1, "a number in [0, 1]")


@dataclass
class SpringGausModel:
    """Fitted payload: the spring network, its skinning and the learned log parameters."""

    system: object  # solver.SpringSystem
    skinning: NodeSkinning
    theta_k: np.ndarray  # (A,) log N/m
    theta_c: np.ndarray  # (A,) log N s/m
    config: SpringGausConfig
    fingerprint: str
    end_state: tuple | None = None  # (x, v) nodes at the end of the fitted observed rollout


def build_system(scene, cfg: SpringGausConfig, seed: int):
    """(SpringSystem, NodeSkinning) for a scene: nodes, springs, skinning, masses, pins."""
    from .solver import SpringSystem

    P0 = scene.rest_points
    idx, voxel = make_nodes(P0, cfg.n_nodes, cfg.random_node_frac, seed)
    skinning = make_skinning(P0, idx, cfg.k_skin, voxel)
    X0 = P0[idx]
    springs, L0 = make_springs(X0, cfg.k_springs, cfg.spring_radius * voxel)
    W = skinning.weights
    # node mass = sum_i w_ij m_i (total mass preserved), floored so no node is weightless
    mass = W.T @ scene.mass
    mass = np.maximum(mass, cfg.min_node_mass_frac * float(np.median(mass)))
    wsum = np.asarray(W.sum(0)).ravel()
    fixed_frac = (W.T @ scene.fixed.astype(float)) / np.maximum(wsum, 1e-300)
    pinned = (fixed_frac > cfg.pin_fraction) | scene.fixed[idx]
    return SpringSystem(X0, mass, pinned, springs, L0), skinning


class _Adam:
    def __init__(self, lr, b1=0.9, b2=0.999, eps=1e-8):
        self.lr, self.b1, self.b2, self.eps = lr, b1, b2, eps
        self.m = self.v = None
        self.t = 0

    def step(self, p, g):
        if self.m is None:
            self.m = np.zeros_like(p)
            self.v = np.zeros_like(p)
        self.t += 1
        self.m = self.b1 * self.m + (1 - self.b1) * g
        self.v = self.b2 * self.v + (1 - self.b2) * g * g
        mh = self.m / (1 - self.b1**self.t)
        vh = self.v / (1 - self.b2**self.t)
        return p - self.lr * mh / (np.sqrt(vh) + self.eps)


class SpringGausMethod:
    """The Spring-Gaus baseline (see the module docstring for the adaptation)."""

    name = "spring_gaus"

    @staticmethod
    def budget_sweep():
        """(label, overrides) from cheap to expensive for scripts/benchmark.py: spring count
        (nodes) x Adam iterations x substep cap (which bounds the fittable stiffness)."""
        return [("n100-it15-s40", {"n_nodes": 100, "iters": 15, "max_substeps": 40}),
                ("n200-it30-s80", {"n_nodes": 200, "iters": 30, "max_substeps": 80}),
                ("n300-it60-s160", {}),
                ("n600-it60-s160", {"n_nodes": 600})]

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _solver(system, scene, cfg):
        from .solver import Contact, SpringMassSolver

        contact = None
        if scene.floor is not None:
            contact = Contact(z=float(scene.floor.z), friction=float(scene.floor.friction), restitution=cfg.restitution)
        return SpringMassSolver(system, contact, drag=cfg.drag, cfl=cfg.cfl, min_substeps=cfg.min_substeps,
                                max_substeps=cfg.max_substeps, max_halvings=cfg.max_halvings)

    @staticmethod
    def _points(model: SpringGausModel, scene, X):
        P = model.skinning.points(scene.rest_points, X, model.system.rest)
        P[..., scene.fixed, :] = scene.rest_points[scene.fixed]
        return P

    # ------------------------------------------------------------------ fit
    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted:
        cfg = make_config(config)
        obs = scene.observed
        if obs is None or obs.n_frames < 2:
            raise NotApplicable("spring_gaus needs an observed segment with at least 2 frames")
        if scene.fixed.all():
            raise NotApplicable("every point is fixed: nothing to simulate")
        t_start = time.perf_counter()
        system, skinning = build_system(scene, cfg, seed)
        solver = self._solver(system, scene, cfg)
        A = system.n_nodes
        loss_kind = cfg.loss if cfg.loss != "auto" else ("l2" if obs.tracked else "chamfer")
        if loss_kind == "l2" and not obs.tracked:
            raise NotApplicable("l2 loss needs tracked observations (use loss='chamfer')")
        diag = scene.bbox_diag
        T = obs.n_frames
        dt = float(scene.dt)
        g = np.asarray(obs.gravity, float)
        fext = skinning.weights.T @ obs.external_force(scene.n_points)
        X0 = system.rest
        V0 = np.zeros_like(X0)
        fixed = scene.fixed

        def loss_grad(X):
            """Loss over frames 1..T-1 and dL/dX (T, A, 3)."""
            P = self._points(SpringGausModel(system, skinning, None, None, cfg, ""), scene, X)
            G = np.zeros_like(P)
            if loss_kind == "l2":
                R = P[1:] - obs.points[1:]
                n = (T - 1) * scene.n_points
                val = float(np.sum(R * R) / (n * diag**2))
                G[1:] = 2.0 * R / (n * diag**2)
            else:
                vals = []
                for t in range(1, T):
                    v_, g_ = chamfer_and_grad(P[t], np.asarray(obs.frames[t], float), diag)
                    vals.append(v_)
                    G[t] = g_ / (T - 1)
                val = float(np.mean(vals))
            G[:, fixed] = 0.0  # reported at rest: no dependence on the nodes
            return val, skinning.pull_back(G)

        # bounds of the log parameters: stiffness must stay stable at max_substeps
        th_hi = solver.max_log_stiffness(dt)
        th_lo = th_hi - cfg.grid_span - 4.0
        m_med = float(np.median(system.mass))

        def damping_for(theta_k):
            # c = 2 zeta sqrt(k m): a damping ratio zeta per spring at the median mass
            return np.log(2 * cfg.damping_ratio * np.sqrt(np.exp(theta_k) * m_med))

        c_hi = lambda tk: damping_for(tk) + np.log(20.0)  # at most zeta ~ 20 zeta_0  # noqa: E731

        if cfg.gradient not in ("adjoint", "autodiff"):
            raise ValueError(f"spring_gaus: gradient must be 'adjoint' or 'autodiff', got '{cfg.gradient}'")

        def run(tk, tc, store):
            return solver.simulate_safe(tk, tc, X0, V0, g, fext, T, dt, diag, store=store,
                                        fused=cfg.gradient == "adjoint")

        # 1) coarse global search over a uniform log-stiffness
        coarse = np.linspace(th_hi - cfg.grid_span, th_hi - 0.3, max(cfg.grid_points, 1))
        best = (np.inf, None)
        grid_losses = []
        grid = []

        def try_theta(th):
            nonlocal best
            tk, tc = solver.project_stable(np.full(A, th), damping_for(np.full(A, th)), dt)
            try:
                X, _ = run(tk, tc, False)
                val, _ = loss_grad(X)
            except Diverged:
                val = np.inf
            grid.append(float(th))
            grid_losses.append(val)
            if val < best[0]:
                best = (val, th)

        for th in coarse:
            try_theta(th)
        if best[1] is not None and len(coarse) > 1:  # refine around the best coarse point
            step, centre = coarse[1] - coarse[0], best[1]
            for frac in (-2 / 3, -1 / 3, 1 / 3, 2 / 3):
                if centre + frac * step <= th_hi:
                    try_theta(centre + frac * step)
        if best[1] is None:
            raise Diverged("spring_gaus: every initial stiffness diverged")
        theta_k, theta_c = solver.project_stable(np.full(A, best[1]), damping_for(np.full(A, best[1])), dt)
        # 2) Adam on per-node log-stiffness and log-damping
        lr = cfg.lr
        opt_k, opt_c = _Adam(lr), _Adam(lr)
        n_worse = 0
        best_state = (best[0], theta_k.copy(), theta_c.copy())
        history = []
        t_adam = time.perf_counter()
        from tqdm import tqdm

        bar = tqdm(range(cfg.iters), desc="spring_gaus fit", disable=not (cfg.progress or sys.stderr.isatty()),
                   leave=False)
        budget_cut = None
        tape_peak = 0
        for it in bar:
            if time.perf_counter() - t_adam > cfg.max_fit_seconds:
                budget_cut = (f"wall-time cap max_fit_seconds = {cfg.max_fit_seconds:g} s reached after {it} of "
                              f"{cfg.iters} Adam iterations")
                break
            try:
                X, _ = run(theta_k, theta_c, True)
                tape_peak = max(tape_peak, solver.tape_bytes())
            except Diverged:
                # back off towards the best parameters seen so far (halve the step)
                theta_k = 0.5 * (theta_k + best_state[1])
                theta_c = 0.5 * (theta_c + best_state[2])
                continue
            val, dX = loss_grad(X)
            gk, gc = solver.backward(dX)
            if not (np.isfinite(val) and np.isfinite(gk).all() and np.isfinite(gc).all()):
                theta_k = 0.5 * (theta_k + best_state[1])
                theta_c = 0.5 * (theta_c + best_state[2])
                continue
            history.append(val)
            if val < best_state[0]:
                best_state = (val, theta_k.copy(), theta_c.copy())
                n_worse = 0
            else:
                n_worse += 1
            bar.set_postfix(loss=f"{val:.3e}")
            if n_worse >= cfg.patience:
                # the contact/oscillation loss is rough: restart from the best point with
                # half the step (and fresh moments) instead of wandering
                lr *= 0.5
                opt_k, opt_c = _Adam(lr), _Adam(lr)
                theta_k, theta_c = best_state[1].copy(), best_state[2].copy()
                n_worse = 0
                continue
            if not cfg.fit_damping:
                gc = np.zeros_like(gc)
            theta_k = np.clip(opt_k.step(theta_k, gk), th_lo, th_hi)
            if cfg.fit_damping:
                theta_c = np.clip(opt_c.step(theta_c, gc), th_lo - 20, c_hi(theta_k))
            theta_k, theta_c = solver.project_stable(theta_k, theta_c, dt)
        best_loss, theta_k, theta_c = best_state
        solver.release()
        # state at the end of the observed window (future rollout of untracked scenes)
        X, V = run(theta_k, theta_c, False)
        fit_time = time.perf_counter() - t_start
        k_e, c_e = system.spring_params(theta_k, theta_c)
        skipped = []
        if scene.floor is None:
            skipped.append("no floor contact (scene has no floor)")
        if not system.pinned.any():
            skipped.append("no pinned nodes (scene has no fixed points)")
        if scene.representation == "gaussians":
            skipped.append("no covariance update (splat centres only, as the point supervision)")
        else:
            skipped.append("no covariance update (input is not splats)")
        skipped.append("no rendering loss (3D point supervision)")
        info = dict(
            loss=loss_kind, final_loss=float(best_loss), initial_loss=float(history[0]) if history else float(best_loss),
            grid_log_k=[float(v) for v in grid], grid_losses=[float(v) for v in grid_losses],
            loss_history=[float(v) for v in history], iters_run=len(history), budget_cut=budget_cut, final_lr=float(lr),
            n_nodes=int(A), n_springs=int(system.n_springs), n_pinned=int(system.pinned.sum()),
            voxel=float(skinning.voxel), substeps_per_frame=int(solver.last_substeps or 0),
            stiffness_median=float(np.median(k_e)), stiffness_min=float(k_e.min()) if len(k_e) else 0.0,
            stiffness_max=float(k_e.max()) if len(k_e) else 0.0, damping_median=float(np.median(c_e)) if len(c_e) else 0.0,
            fit_time_s=float(fit_time), config=asdict(cfg), skipped=skipped,
            node_mass_total=float(system.mass.sum()), scene_mass_total=float(scene.total_mass),
            tape_bytes=int(tape_peak),  # largest backward tape of the fit (SpringMassSolver.tape_bytes)
        )
        model = SpringGausModel(system, skinning, theta_k, theta_c, cfg, scene.fingerprint(), (X[-1], V[-1]))
        return Fitted(self.name, model, info)

    # ------------------------------------------------------------------ rollout
    def rollout(self, fitted: Fitted, scene, segment: str) -> np.ndarray:
        model: SpringGausModel = fitted.payload
        if model.fingerprint != scene.fingerprint():
            raise ValueError("spring_gaus: this model was fitted on a different scene (fingerprint mismatch)")
        seg = scene.segment(segment)
        if seg is None:
            raise NotApplicable(f"scene has no '{segment}' segment")
        cfg = model.config
        system = model.system
        solver = self._solver(system, scene, cfg)
        fext = model.skinning.weights.T @ seg.external_force(scene.n_points)
        g = np.asarray(seg.gravity, float)
        X0 = system.rest
        dt = float(scene.dt)
        if segment in ("observed", "novel"):
            x0, v0 = X0, np.zeros_like(X0)
            X, _ = solver.simulate_safe(model.theta_k, model.theta_c, x0, v0, g, fext, seg.n_frames, dt,
                                        scene.bbox_diag)
        elif segment == "future":
            x0, v0 = self.future_start(model, scene)
            X, _ = solver.simulate_safe(model.theta_k, model.theta_c, x0, v0, g, fext, seg.n_frames + 1, dt,
                                        scene.bbox_diag)
            X = X[1:]
        else:
            raise ValueError(f"unknown segment '{segment}'")
        return check_rollout(self._points(model, scene, X), scene, segment)

    def future_start(self, model: SpringGausModel, scene):
        """Node state (x, v) (A,3) at the last observed frame (see the module docstring)."""
        obs = scene.observed
        dt = float(scene.dt)
        system, skinning = model.system, model.skinning
        if not obs.tracked:
            return model.end_state
        damp = model.config.lsq_damp
        T = obs.n_frames
        xs = [skinning.invert(scene.rest_points, obs.points[T - 1 - i], system.rest, damp) for i in range(min(3, T))]
        x = xs[0]
        if T >= 3:
            v = (3 * xs[0] - 4 * xs[1] + xs[2]) / (2 * dt)  # O(dt^2) backward difference
        else:
            v = (xs[0] - xs[1]) / dt
        x[system.pinned] = system.rest[system.pinned]
        v[system.pinned] = 0.0
        return x, v
