"""DiffMPM baseline: system identification of a global isotropic material by differentiable MPM.

What the original does: the paper's "DiffMPM" is OmniPhysGS / NCLaw / PhysDreamer-style
differentiable MPM (difftaichi's ``diffmpm`` scheme) that renders the simulated Gaussians and
back-propagates an image loss to material parameters through the whole simulation.

What we changed for 3D point supervision, and why (the paper does the same, appendix
"DiffMPM"):

- no renderer: the loss is the L2 point displacement against the observed tracked frames,
  L = 1/|S||P| sum_{t in S} sum_{i in P} |x_i(t) - x_i^obs(t)|^2 / diag^2 (S = observed
  frames 1.. with ``frame_stride``, P = a seeded subset of ``max_loss_points`` points, diag =
  rest bbox diagonal); for untracked observations the per-frame Chamfer distance is used
  instead (gradient of the nearest-neighbour terms computed on the host);
- the parameters are one global log E and nu (nu = nu_max * sigmoid(u)), fitted with Adam,
  isotropic fixed-corotated (or Neo-Hookean) elasticity, the material our MLS-MPM shares
  with PhysGaussian; E is kept within [E_min, min(E_max, E_cfl)], E_cfl the stiffest E whose
  CFL substep fits ``max_substeps`` per frame (reported in ``info``);
- gradient: Taichi reverse-mode autodiff of each substep kernel (``kernel.grad()``), the grid
  recomputed from the stored particle slot before each substep's adjoint (difftaichi's
  recompute scheme). With ``checkpoint_frames`` (the default) the forward keeps the particle
  state (x, v, C, F) at the frames only, and the backward recomputes one frame's substeps
  from its checkpoint at a time (last frame first, the state adjoint carried between
  frames): one extra forward pass, the same gradient up to the summation order of the
  atomic adds; without it one slot per substep of the whole fit window is kept;
- only the first ``fit_frames`` observed frames are simulated in the fit (budget).

Memory: per slot 2 x 24 float64 per particle (x, v, C, F and their adjoints) = 384 B per
particle; slots = substeps per frame + 1 with checkpoints (plus 192 B per particle and
frame of checkpoints), else all substeps + 1 (2000 particles, 40 substeps x 19 frames:
31 + 7 MB instead of 584 MB); stated in ``info['memory_per_step_bytes']`` and
``info['state_buffer_mb']``.
"""
from __future__ import annotations

import math
import time

import numpy as np

from baselines.mpm.common import model_for_scene
from baselines.mpm.config import DiffMPMConfig, config_dict, resolve_config
from baselines.mpm.mls_mpm import MPMControl, MPMModel, MPMSolver
from baselines.mpm.physgaussian import MPMMethodBase, model_info, skipped_work
from gdcore.methods import Diverged, Fitted, NotApplicable
from gdcore.metrics import chamfer_and_grad

BYTES_PER_PARTICLE_STEP = 2 * 24 * 8


def _sigmoid(u):
    return 1.0 / (1.0 + math.exp(-u))


class DiffMPMObjective:
    """Differentiable rollout loss L(log E, nu) on the observed window.

    model: the MPM model; targets: (T,N,3) tracked frames or a list of (M_t,3) sets;
    times (T,) s; control: observed gravity/force; loss_frames: frame indices in the loss;
    loss_points: (P,) point indices (tracked only); diag: length scale (m); v_max: speed
    bound (m/s) used for the CFL substep count.
    """

    def __init__(self, model: MPMModel, cfg: DiffMPMConfig, targets, times, control: MPMControl,
                 loss_frames, loss_points, diag: float, v_max: float, tracked: bool = True):
        self.model, self.cfg = model, cfg
        self.targets, self.times = targets, np.asarray(times, float)
        self.control = control
        self.loss_frames = list(loss_frames)
        self.loss_points = np.asarray(loss_points, int)
        self.diag, self.v_max, self.tracked = float(diag), float(v_max), tracked
        self.solver: MPMSolver | None = None
        self.n_sub = None
        self.evals = 0

    def substeps(self, E: float, nu: float) -> int:
        spans = np.diff(self.times)
        return max(self.model.substeps(E, nu, self.v_max, float(s), self.cfg.mpm) for s in spans)

    def _ensure_solver(self, n_steps: int):
        if self.solver is None or self.solver.n_slots < n_steps + 1:
            self.solver = None  # free the old buffer first
            self.solver = MPMSolver(self.model, n_slots=n_steps + 1, needs_grad=True)
            self.solver.set_control(self.control)
        return self.solver

    @property
    def checkpoint(self) -> bool:
        return bool(getattr(self.cfg, "checkpoint_frames", True))

    def forward(self, E: float, nu: float) -> tuple[np.ndarray, list[int], list[float]]:
        """Run the rollout; returns (positions (S,N,3), frame slots into them, substep dts).
        With checkpoints S is the number of frames (the frame states are kept in
        ``self.checkpoints``); without, every substep's slot is returned."""
        n_sub = self.substeps(E, nu)
        spans = np.diff(self.times)
        n_steps = n_sub * len(spans)
        s = self._ensure_solver(n_sub if self.checkpoint else n_steps)
        s.set_material(E, nu)
        s.set_state(0, self.model.x_rest)
        self.n_sub, self.n_steps = n_sub, n_steps
        dts = [float(span) / n_sub for span in spans for _ in range(n_sub)]
        if self.checkpoint:
            self.checkpoints = [s.get_state(0)]
            for span in spans:
                dt = float(span) / n_sub
                for i in range(n_sub):
                    s.step(i, i + 1, None, dt)
                st = s.get_state(n_sub)
                self.checkpoints.append(st)
                s.set_state(0, st["x"], st["v"], st["C"], st["F"])
            return np.stack([c["x"] for c in self.checkpoints]), list(range(len(spans) + 1)), dts
        slot, frame_slots = 0, [0]
        for span in spans:
            dt = float(span) / n_sub
            for _ in range(n_sub):
                s.step(slot, slot + 1, None, dt)
                slot += 1
            frame_slots.append(slot)
        X = s.x.to_numpy()
        return X, frame_slots, dts

    def _backward_checkpointed(self, grads: dict):
        """Reverse pass frame by frame: frame k's substeps recomputed from checkpoint k, the
        adjoint of the state at frame k + 1 carried in from the later frame (grads: frame
        index -> dL/dx (N,3)); accumulates into the solver's E, nu grads."""
        s, n_sub, N = self.solver, self.n_sub, self.model.n_particles
        spans = np.diff(self.times)
        s.zero_grad()
        carry = None
        shapes = {"x": (N, 3), "v": (N, 3), "C": (N, 3, 3), "F": (N, 3, 3)}
        for k in reversed(range(len(spans))):
            ck = self.checkpoints[k]
            dt = float(spans[k]) / n_sub
            s.set_state(0, ck["x"], ck["v"], ck["C"], ck["F"])
            for i in range(n_sub):
                s.step(i, i + 1, None, dt)
            for name, shp in shapes.items():
                g = np.zeros((s.n_slots, *shp))
                if carry is not None:
                    g[n_sub] = carry[name]
                elif name == "x" and len(spans) in grads:
                    g[n_sub] = grads[len(spans)]
                if name == "x" and k in grads:
                    g[0] = grads[k]
                getattr(s, name).grad.from_numpy(g)
            for i in reversed(range(n_sub)):
                s.step_grad(i, i + 1, dt)
            carry = {name: getattr(s, name).grad.to_numpy()[0] for name in shapes}

    def _loss_grad_frames(self, X, frame_slots):
        """Loss and dL/dx at the frame slots (dict slot -> (N,3))."""
        loss, grads = 0.0, {}
        nf = len(self.loss_frames)
        N = X.shape[1]
        for f in self.loss_frames:
            x = X[frame_slots[f]]
            g = np.zeros((N, 3))
            if self.tracked:
                P = self.loss_points
                d = x[P] - self.targets[f][P]
                loss += float((d**2).sum()) / (len(P) * nf * self.diag**2)
                g[P] = 2 * d / (len(P) * nf * self.diag**2)
            else:
                val, grad = chamfer_and_grad(x, np.asarray(self.targets[f], float), self.diag)
                loss += val / nf
                g += grad / nf
            grads[frame_slots[f]] = g
        return loss, grads

    def evaluate(self, log_E: float, nu: float, need_grad: bool = True):
        """(loss, dL/dlogE, dL/dnu) (grads None when not ``need_grad``). Raises Diverged on NaN."""
        E = math.exp(log_E)
        X, frame_slots, dts = self.forward(E, nu)
        self.evals += 1
        if not np.isfinite(X).all():
            raise Diverged("DiffMPM: non-finite positions in the fit rollout")
        loss, grads = self._loss_grad_frames(X, frame_slots)
        if not need_grad:
            return loss, None, None
        s = self.solver
        if self.checkpoint:
            self._backward_checkpointed(grads)
            return loss, float(s.E.grad.to_numpy()[0]) * E, float(s.nu.grad.to_numpy()[0])
        s.zero_grad()
        G = np.zeros((s.n_slots, self.model.n_particles, 3))
        for slot, g in grads.items():
            G[slot] = g
        s.x.grad.from_numpy(G)
        for k in reversed(range(len(dts))):
            s.step_grad(k, k + 1, dts[k])
        dE = float(s.E.grad.to_numpy()[0])
        dnu = float(s.nu.grad.to_numpy()[0])
        return loss, dE * E, dnu

    def memory_bytes(self) -> int:
        """Bytes of the differentiable state: the solver's slots and, with checkpoints, the
        frame states (x, v, C, F: 24 float64 per particle and frame)."""
        if self.solver is None:
            return 0
        ck = 24 * 8 * self.model.n_particles * len(getattr(self, "checkpoints", []) if self.checkpoint else [])
        return BYTES_PER_PARTICLE_STEP * self.model.n_particles * self.solver.n_slots + ck


class DiffMPMMethod(MPMMethodBase):
    """Differentiable MLS-MPM fitting global log E and nu (see module docstring)."""

    name = "diffmpm"

    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted:
        from tqdm import tqdm

        cfg = resolve_config(DiffMPMConfig, config)
        obs = scene.observed
        if obs is None or obs.n_frames < 2:
            raise NotApplicable("DiffMPM needs an observed segment with at least 2 frames")
        t_start = time.perf_counter()
        model = model_for_scene(scene, cfg.mpm, cfg.density)
        rng = np.random.default_rng(seed)
        T = obs.n_frames if cfg.fit_frames is None else int(min(max(cfg.fit_frames, 2), obs.n_frames))
        times = np.asarray(obs.time, float)[:T]
        N = scene.n_points
        diag = scene.bbox_diag or 1.0
        if obs.tracked:
            targets = np.asarray(obs.points, float)[:T]
            P = np.arange(N) if cfg.max_loss_points is None or cfg.max_loss_points >= N else \
                np.sort(rng.choice(N, cfg.max_loss_points, replace=False))
            vel = np.diff(targets, axis=0) / np.diff(times)[:, None, None]
            v_max = float(np.sqrt((vel**2).sum(-1)).max()) if len(vel) else 0.0
        else:
            targets = [np.asarray(f, float) for f in obs.frames[:T]]
            P = np.arange(N)
            v_max = 0.0
        loss_frames = list(range(1, T, max(1, cfg.frame_stride)))
        control = MPMControl(np.asarray(obs.gravity, float), obs.external_force(N))
        obj = DiffMPMObjective(model, cfg, targets, times, control, loss_frames, P, diag, 1.5 * v_max, obs.tracked)
        # E bound from the substep budget: the stiffest E whose CFL step fits max_substeps per frame
        min_span = float(np.diff(times).min())
        E_cfl = model.max_stable_E(cfg.nu_max, 1.5 * v_max, min_span, cfg.mpm)
        E_hi = min(cfg.E_max, E_cfl) if E_cfl > 0 else cfg.E_max
        E_lo = min(cfg.E_min, E_hi)
        logE = math.log(min(max(cfg.E_init, E_lo), E_hi))
        u = math.log(cfg.nu_init / (cfg.nu_max - cfg.nu_init)) if 0 < cfg.nu_init < cfg.nu_max else 0.0
        params = np.array([logE, u])
        m = np.zeros(2)
        vv = np.zeros(2)
        b1, b2, eps = 0.9, 0.999, 1e-8
        lr = cfg.lr
        history = []
        best = (math.inf, params.copy())
        it_times = []
        bar = tqdm(range(cfg.iters), desc="diffmpm fit", disable=None, leave=False)
        t_adam, budget_cut = time.perf_counter(), None
        for it in bar:
            if it > 0 and time.perf_counter() - t_adam > cfg.max_fit_seconds:
                budget_cut = (f"wall-time cap max_fit_seconds = {cfg.max_fit_seconds:g} s reached after {it} of "
                              f"{cfg.iters} Adam iterations")
                break
            t0 = time.perf_counter()
            nu = cfg.nu_max * _sigmoid(params[1])
            try:
                loss, dlogE, dnu = obj.evaluate(float(params[0]), nu, need_grad=True)
            except Diverged:
                # step back towards the best point with a smaller step
                params = 0.5 * (params + best[1])
                lr *= 0.5
                history.append(float("nan"))
                continue
            history.append(loss)
            if loss < best[0]:
                best = (loss, params.copy())
            du = dnu * cfg.nu_max * _sigmoid(params[1]) * (1 - _sigmoid(params[1]))
            grad = np.array([dlogE, du if cfg.fit_nu else 0.0])
            if not np.isfinite(grad).all():
                lr *= 0.5
                continue
            m = b1 * m + (1 - b1) * grad
            vv = b2 * vv + (1 - b2) * grad**2
            mh, vh = m / (1 - b1 ** (it + 1)), vv / (1 - b2 ** (it + 1))
            params = params - lr * mh / (np.sqrt(vh) + eps)
            params[0] = min(max(params[0], math.log(E_lo)), math.log(E_hi))
            it_times.append(time.perf_counter() - t0)
            bar.set_postfix(loss=f"{loss:.3g}", E=f"{math.exp(params[0]):.3g}")
        # the last Adam step was not evaluated: keep the best evaluated parameters
        final_loss, final = best
        if not math.isfinite(final_loss):
            raise Diverged("DiffMPM: every fit iteration diverged")
        E = math.exp(final[0])
        nu = cfg.nu_max * _sigmoid(final[1]) if cfg.fit_nu else cfg.nu_max * _sigmoid(params[1])
        info = {
            "E_Pa": E, "nu": nu, "final_loss": final_loss, "loss_history": history,
            "iters": cfg.iters, "iters_run": len(history), "budget_cut": budget_cut, "fit_frames": T, "loss_frames": len(loss_frames), "loss_points": int(len(P)),
            "loss": "L2 point displacement / diag^2" if obs.tracked else "Chamfer / diag^2 (untracked observation)",
            "substeps_per_frame": obj.n_sub, "E_upper_bound_Pa": E_hi, "E_cfl_limit_Pa": E_cfl,
            "memory_per_step_bytes": BYTES_PER_PARTICLE_STEP * N,
            "state_buffer_mb": obj.memory_bytes() / 2**20,
            "mean_iter_time_s": float(np.mean(it_times)) if it_times else None,
            "fit_time_s": time.perf_counter() - t_start, **model_info(model),
            "skipped": skipped_work(scene, [] if cfg.fit_nu else ["nu not fitted (fit_nu=False)"]),
            "config": config_dict(cfg),
        }
        obj.solver = None
        payload = {"cfg": cfg, "model": model, "E": E, "nu": nu, "fingerprint": scene.fingerprint(), "F": {}}
        return Fitted(self.name, payload, info)

    @staticmethod
    def budget_sweep():
        return [(f"it{i}_grid{n}", {"iters": i, "mpm": {"n_grid": n}}) for i, n in ((5, 24), (10, 32), (20, 32), (40, 40))]
