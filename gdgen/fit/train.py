"""GDGen fitting (paper section 4, algorithm 1, appendix A) in Torch: the orchestration of the
two training stages; every loss term is in :mod:`gdgen.fit.losses`.

Stage 1 trains the eigenmode field theta_w and the handles T with
    L1 = w_recon L_recon + w_ortho L_ortho;
stage 2 adds the material field theta_E and trains everything with
    L = L1 + w_energy W(T_pos) + w_contrast / W(T_neg) + w_inv_E mean(1/E~)
where W(.) is the volume-weighted mean energy density of the anisotropic Neo-Hookean model
(:mod:`gdgen.fit.energy`) with E~ = E / E_scale (so the loss terms balance at the appendix
weights), T_neg = T_pos + alpha_e eps, eps ~ N(0, contrast_sigma^2) on the 7 handle numbers
(the paper's "N(1,0)" read as a zero-mean normal; quaternions re-normalised), and
alpha_e = 1 - gamma^(e/E_total) with e the stage-2 epoch (1-based).

Deviations from the paper, each configurable (see :class:`~gdgen.fit.config.FitConfig`):
``energy_trains_field="none"`` (energy terms train theta_E only; the paper trains all
parameters with all terms, ``"all"``), the stable Neo-Hookean correction (``stable``), the
log-parameterised E (exp instead of softplus), the input gain of the eigenmode MLP, and Adam's
lr 3e-3 (paper 1e-3) for the shorter budget. Reasons are in the config comments.

Per step the recon term uses ``batch_points`` random points on ``batch_frames`` random
frames and the energy terms a random ``cubature_points`` subset (seeded generator): the
estimates are unbiased, so sub-sampling changes the cost, not the optimum.

No-trajectory mode (:func:`fit_eigenmodes_geometry_only`, also ``mode="no_trajectory"``):
Simplicits-like, energy + ortho under random affine handle perturbations, constant E.
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from gdcore.geometry import median_spacing, nearest
from gdgen.fit.anchors import detect_joint, model_anchors
from gdgen.fit.config import FitConfig
from gdgen.fit.eigenmodes import EigenmodeField, evaluate
from gdgen.fit.energy import energy_terms
from gdgen.fit.handles import deform, deform_with_F, handles_to_z, quat_to_matrix, to_world
from gdgen.fit.losses import (ContrastiveSchedule, ObservedFrames, chamfer_loss, closed_form_moduli,
                              contrast_loss, cubature_weights, fixed_loss, inv_E_loss, mean_energy, ortho_loss, recon_loss)
from gdgen.fit.material_field import (MaterialField, knn_indices, local_variance, lsq_gradient,
                                      lsq_gradient_operator)


# ---------------------------------------------------------------------------------- result
@dataclass
class FitResult:
    """Output of :func:`fit_gdgen`.

    field: the eigenmode MLP (J learned columns; world-coordinate input);
    material: the material net or None (no-trajectory mode / loaded without it);
    E (N,4) Pa per rest sample point = [E_iso, E_aniso_1..3]; nu; axes (3,3) rows a_k;
    handles: per trajectory (T_o, J+1, 7) world handles [quaternion wxyz, b (m)], stacked to
    (O,T,J+1,7) when all trajectories have the same length (frame 0 = identity);
    losses: {term: [value per step]}; info: fit time, final losses, skipped work, ...;
    kinematic_fit: {"chamfer", "l2"?} of the handle fit on the observed window (gdcore.metrics).
    rest_points (N,3) m, volume (N,) m^3, mass (N,) kg: copied from the scene.
    """

    config: FitConfig
    field: EigenmodeField
    material: MaterialField | None
    E: np.ndarray
    nu: float
    axes: np.ndarray
    handles: list
    losses: dict
    info: dict
    kinematic_fit: dict
    rest_points: np.ndarray
    volume: np.ndarray
    mass: np.ndarray
    fingerprint: str = ""
    scene_name: str = ""
    scene_source: str = ""
    joint_anchors: dict | None = None  # joint anchors (gdgen.fit.anchors.model_anchors)

    @property
    def n_handles(self) -> int:
        """J + 1 (including the constant handle)."""
        return self.field.n_handles + 1

    @property
    def handles_array(self):
        """(O,T,J+1,7) if every trajectory has the same length, else the list."""
        if len({h.shape for h in self.handles}) == 1:
            return np.stack(self.handles)
        return self.handles

    def eigenmodes(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(w (M,J+1), grad_w (M,J+1,3) 1/m) at any points (M,3) m (mesh vertices, splat
        centres); column 0 is the constant handle. Float64, exact gradient by forward mode."""
        return evaluate(self.field, points)

    def model_weights(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The reduced model's (w (M,K/4), grad_w (M,K/4,3) 1/m) at points (M,3) m: the
        eigenmodes, plus, with a jointed rigid part (``FitConfig.rigid_part_mode``), its
        indicator (that of the nearest rest sample point; gradient 0) as the last column."""
        w, gw = self.eigenmodes(points)
        part = None if self.joint_anchors is None else self.joint_anchors.get("rigid_part")
        if part is not None:
            _, k = nearest(np.asarray(points, float), np.asarray(self.rest_points, float))
            w = np.concatenate([w, np.asarray(part, float)[k][:, None]], 1)
            gw = np.concatenate([gw, np.zeros((len(w), 1, 3))], 1)
        return w, gw

    def predict(self, handles: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """phi(x) (T,M,3) m for world handles (T,J+1,7) at points (default rest points)."""
        x = self.rest_points if points is None else np.asarray(points, float)
        w, _ = self.eigenmodes(x)
        z = handles_to_z(handles)  # (T,H,3,4)
        disp = np.einsum("thab,nb->tnha", z[..., :3], x) + z[:, None, :, :, 3]
        return x[None] + np.einsum("nh,tnha->tna", w, disp)

    def reduced_model(self):
        """:class:`gdgen.reduced_model.ReducedModel` on the rest sample points."""
        from gdgen.reduced_model import ReducedModel

        w, gw = self.model_weights(self.rest_points)
        info = {"method": "gdgen", "J": self.field.n_handles, "E_scale": self.config.E_scale,
                "isotropic": self.config.isotropic, "mode": self.config.mode,
                "kinematic_fit": dict(self.kinematic_fit)}
        return ReducedModel(rest_points=np.array(self.rest_points, float), w=w, grad_w=gw,
                            volume=np.array(self.volume, float), mass=np.array(self.mass, float),
                            E=np.array(self.E, float), nu=float(self.nu), axes=np.array(self.axes, float),
                            info=info, joint_anchors=None if self.joint_anchors is None else
                            {k: np.array(v, float) for k, v in self.joint_anchors.items()})


# ---------------------------------------------------------------------------------- setup
@dataclass(frozen=True)
class FitSetup:
    """What both fits start from: the seeded generator and the scene's rest samples as tensors
    of the training dtype (built by :func:`make_setup`).

    rest (N,3) m and xw (N,3) m: rest sample points (NumPy float64 / tensor; the eigenmode
    field normalises world points internally); xn (N,3): the same in normalised coordinates
    (x - centre) / scale; centre (3,) m and scale (m, > 0): the rest bounding-box centre and
    half diagonal; vol (N,) m^3; axes (3,3): unit anisotropy axes a_k (rows); n_handles: J
    learned handles; gen: the generator every per-step random draw uses."""

    dtype: torch.dtype
    gen: torch.Generator
    rest: np.ndarray
    centre: np.ndarray
    scale: float
    n_handles: int
    xw: torch.Tensor
    xn: torch.Tensor
    vol: torch.Tensor
    axes: torch.Tensor

    @property
    def n_points(self) -> int:
        """N, the number of rest sample points."""
        return len(self.rest)

    @property
    def H(self) -> int:
        """J + 1 handles (with the constant handle 0)."""
        return self.n_handles + 1


def _normalisation(rest: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre (3,) m, half diagonal (m)) of the rest bounding box."""
    lo, hi = rest.min(0), rest.max(0)
    centre = 0.5 * (lo + hi)
    scale = 0.5 * float(np.linalg.norm(hi - lo))
    return centre, max(scale, 1e-12)


def auto_threads() -> int:
    """Torch threads of ``FitConfig.threads = 0``: $OMP_NUM_THREADS where it is a positive
    integer, else the CPUs this process may run on."""
    try:
        n = int(os.environ.get("OMP_NUM_THREADS", ""))
    except ValueError:
        n = 0
    if n >= 1:
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def make_setup(scene, cfg: FitConfig, seed: int) -> FitSetup:
    """Set torch's threads and seeds (the global seed drives the network inits, the returned
    generator every per-step draw) and convert the scene's rest samples to ``cfg.dtype``."""
    torch.set_num_threads(cfg.threads or auto_threads())
    dtype = getattr(torch, cfg.dtype)
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    rest = np.asarray(scene.rest_points, float)
    centre, scale = _normalisation(rest)
    xw = torch.as_tensor(rest, dtype=dtype)
    xn = (xw - torch.as_tensor(centre, dtype=dtype)) / scale
    vol = torch.as_tensor(np.asarray(scene.volume, float), dtype=dtype)
    axes = torch.as_tensor(np.asarray(cfg.axes, float), dtype=dtype)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    return FitSetup(dtype=dtype, gen=gen, rest=rest, centre=centre, scale=scale, n_handles=cfg.n_handles,
                    xw=xw, xn=xn, vol=vol, axes=axes)


# ---------------------------------------------------------------------------------- helpers
def _check_finite(loss: torch.Tensor, stage: str, step: int, **terms) -> None:
    """Raise gdcore.methods.Diverged (never continue silently) on a non-finite loss."""
    if not torch.isfinite(loss):
        from gdcore.methods import Diverged

        vals = ", ".join(f"{k}={v.item():.3g}" for k, v in terms.items())
        raise Diverged(f"gdgen fit diverged in {stage} at step {step}: {vals}")


class _f32_init:
    """Build modules under float32 default dtype, so the seeded init is the same whatever the
    caller's torch default dtype is (then cast to the training dtype)."""

    def __enter__(self):
        self.prev = torch.get_default_dtype()
        torch.set_default_dtype(torch.float32)

    def __exit__(self, *exc):
        torch.set_default_dtype(self.prev)


def _cosine(step: int, total: int, decay: float) -> float:
    """Cosine learning-rate factor from 1 at step 0 to ``decay`` at step ``total``."""
    return decay + (1 - decay) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def _progress(total, enabled, desc):
    from tqdm.auto import tqdm
    import sys

    return tqdm(total=total, disable=not (enabled and sys.stderr.isatty()), desc=desc, leave=False)


def _fixed_sampler(scene, xw, gen, n: int):
    """f() -> world points (<= n, 3) m of random fixed sample points per call, or None when the
    scene has no fixed points."""
    fixed = np.nonzero(np.asarray(scene.fixed, bool))[0]
    if len(fixed) == 0:
        return None
    fx = torch.as_tensor(fixed)

    def sample():
        return xw[fx[torch.randperm(len(fx), generator=gen)[:n]]]

    return sample


def _fixed_term(field_net, sample_fixed, w_fixed: float, dtype) -> torch.Tensor | None:
    """L_fixed on this step's fixed points, or None when ``w_fixed`` is 0 (the field is then
    not evaluated there; the points are drawn either way, so the random stream is the same)."""
    points = sample_fixed()
    return None if w_fixed == 0 else fixed_loss(field_net, points, dtype)


def rest_recon(obs: ObservedFrames, xn: torch.Tensor) -> float:
    """L_recon of the rest shape (identity handles on every frame, units s^2): the mean over
    frames of mean_i |x~_i - x_ti|^2 (tracked) or the Chamfer of rest vs frame (untracked,
    every observed point) -- the size of the observed motion in the recon loss's units."""
    vals = []
    if obs.tracked is not None:
        vals += ((obs.tracked - xn[None]) ** 2).sum(-1).mean(-1).tolist()
    with torch.no_grad():
        vals += [float(chamfer_loss(xn, pts)) for pts in obs.untracked]
    return float(np.mean(vals)) if vals else 0.0


def stage1_stop(recon: list, window: int, target: float, plateau: float) -> str | None:
    """Why stage 1 stops after ``len(recon)`` steps, or None to go on (``FitConfig.stage1_stop_*``).

    recon: the recon loss per step so far; checked only after a whole number (>= 2) of windows
    of ``window`` steps: stop when the last window's mean is <= ``target`` or is not lower than
    (1 - ``plateau``) x the window before's (window 0: never)."""
    n = len(recon)
    if window <= 0 or n < 2 * window or n % window:
        return None
    last = float(np.mean(recon[n - window:]))
    prev = float(np.mean(recon[n - 2 * window:n - window]))
    if last <= target:
        return f"recon {last:.3g} <= target {target:.3g} after {n} steps"
    if last > (1.0 - plateau) * prev:
        return f"recon plateau after {n} steps ({prev:.3g} -> {last:.3g})"
    return None


def _detect_joint(scene, cfg: FitConfig):
    """(joint or None, reason): :func:`gdgen.fit.anchors.detect_joint` on the tracked observation."""
    if not cfg.joint_anchors:
        return None, "off"
    obs = scene.observed
    if obs is None or not obs.tracked:
        return None, "observation is not tracked"
    return detect_joint(scene.rest_points, obs.points, scene.fixed, scene.bbox_diag, cfg.anchor_still,
                        cfg.joint_detection)


def _apply_dirichlet(field_net, scene, cfg: FitConfig) -> None:
    """Gate the learned modes to 0 on the scene's fixed points (``cfg.dirichlet_gate``)."""
    fixed = np.asarray(scene.fixed, bool)
    if cfg.dirichlet_gate and fixed.any():
        rest = np.asarray(scene.rest_points, float)
        ramp = 0.0
        if cfg.dirichlet_ramp > 0:  # in median nearest-neighbour spacings of the sample points
            ramp = cfg.dirichlet_ramp * median_spacing(rest)
        field_net.set_dirichlet(rest, fixed, ramp)


def _check_handles(scene, cfg: FitConfig) -> None:
    """J must not exceed the number of sample points (the eigenmode fit is rank-deficient)."""
    n = int(scene.n_points)
    if cfg.n_handles > n:
        from scenes.errors import SceneError

        raise SceneError(scene.source or scene.name, "n_handles", f"J <= N = {n} sample points",
                         f"J = {cfg.n_handles}")


class _Handles:
    """The handle parameters of the n observed frames t >= 1 (frame 0 is the identity, not a
    parameter), in normalised coordinates: q (n,H,4) quaternions wxyz (normalised where used),
    t (n,H,3) translations."""

    def __init__(self, n_frames: int, H: int, dtype: torch.dtype):
        self.q = torch.zeros(n_frames, H, 4, dtype=dtype)
        self.q[..., 0] = 1.0
        self.q.requires_grad_(True)
        self.t = torch.zeros(n_frames, H, 3, dtype=dtype, requires_grad=True)

    def of(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(R (B,H,3,3), t (B,H,3)) of the frames (B,)."""
        return quat_to_matrix(self.q[frames]), self.t[frames]

    @torch.no_grad()
    def world(self, seg_frames: list, centre: np.ndarray, scale: float) -> list:
        """Per trajectory of T_o frames: world handles (T_o, H, 7) [quaternion, b (m)], frame 0
        the identity."""
        qn = (self.q / self.q.norm(dim=-1, keepdim=True)).double().numpy()
        tn = self.t.double().numpy()
        H = qn.shape[1]
        ident = np.zeros((1, H, 7))
        ident[..., 0] = 1.0
        out, k = [], 0
        for T in seg_frames:
            out.append(np.concatenate([ident, to_world(qn[k:k + T - 1], tn[k:k + T - 1], centre, scale)], 0))
            k += T - 1
        return out


class _Sampler:
    """Per-step random sub-sets (all from the setup's generator): frames of the observation
    and points, the first ``n_grad`` of which also get d w / d x (the cubature subset)."""

    def __init__(self, setup: FitSetup, cfg: FitConfig, field_net, n_frames: int):
        self.s, self.field, self.n_frames = setup, field_net, n_frames
        self.n_batch = min(cfg.batch_points, setup.n_points)
        self.n_frames_step = min(cfg.batch_frames, n_frames)

    def frames(self) -> torch.Tensor:
        """(B,) random distinct frame indices."""
        return torch.randperm(self.n_frames, generator=self.s.gen)[:self.n_frames_step]

    def points(self, n_grad: int):
        """(pid (P,), w (P,H), gw (n_grad,H,3) d w / d x~ in normalised units or None): pid =
        [cubature ids (n_grad) | further recon ids]."""
        s = self.s
        pid = torch.randperm(s.n_points, generator=s.gen)[:max(self.n_batch, n_grad)]
        if n_grad == 0:
            return pid, self.field.weights(s.xw[pid]), None
        w_c, gw_c = self.field.weights(s.xw[pid[:n_grad]], with_grad=True)
        if len(pid) > n_grad:
            w = torch.cat([w_c, self.field.weights(s.xw[pid[n_grad:]])], 0)
        else:
            w = w_c
        return pid, w, gw_c * s.scale


class _MaterialInputs:
    """The material net's per-epoch inputs: kNN graph, least-squares gradient operator, the
    global attention's key points, and the features (w, d w / d x~, local variance, W_prev) refreshed each
    epoch from the current field and moduli (detached)."""

    def __init__(self, setup: FitSetup, cfg: FitConfig, field_net, handles: _Handles, n_frames: int):
        s = setup
        self.s, self.cfg, self.field, self.handles, self.n_frames = s, cfg, field_net, handles, n_frames
        knn = knn_indices(s.rest, cfg.knn)
        self.nbr = torch.as_tensor(knn)
        self.Lop = torch.as_tensor(lsq_gradient_operator(s.xn.double().numpy(), knn), dtype=s.dtype)
        self.key_ids = torch.randperm(s.n_points, generator=s.gen)[:min(cfg.n_global_keys, s.n_points)]
        self.Wprev = torch.zeros(s.n_points, 5, dtype=s.dtype)  # log-scaled per-term energy: uniform at start
        self.feat = None

    @torch.no_grad()
    def refresh(self, material, E_all: torch.Tensor | None) -> None:
        """Recompute the features; with moduli E_all (N,4) also W_prev = log(1 + W_k / mean W_k)
        of the frame-mean per-term energy on up to 16 evenly spaced frames."""
        s, cfg = self.s, self.cfg
        w_l = self.field(s.xw)
        g = lsq_gradient(w_l, self.nbr, self.Lop)  # d w / d x~ (normalised units)
        var = local_variance(w_l, self.nbr)
        if E_all is not None:
            fr = torch.arange(self.n_frames)[:: max(1, self.n_frames // 16)]
            R, t = self.handles.of(fr)
            w, gw = self.field.weights(s.xw, with_grad=True)
            _, F = deform_with_F(s.xn, w, gw * s.scale, R, t)
            Wt = energy_terms(F, E_all[None], cfg.nu, s.axes, cfg.stable).mean(0)  # (N,5)
            Wt = Wt.clamp_min(0.0)  # the paper's mu term can be < 0 under compression
            self.Wprev = torch.log1p(Wt / Wt.mean(0).clamp_min(1e-12))
        self.feat = material.features(w_l, g, var, self.Wprev)

    def moduli(self, material, ids: torch.Tensor) -> torch.Tensor:
        """E~ (len(ids),4) at the sample points ``ids``."""
        return material(self.s.xn[ids], self.feat, self.nbr[ids], self.key_ids)

    def moduli_all(self, material, chunk: int = 4096) -> torch.Tensor:
        """E~ (N,4) at every sample point, in chunks."""
        xn = self.s.xn
        out = [material(xn[s:s + chunk], self.feat, self.nbr[s:s + chunk], self.key_ids)
               for s in range(0, len(xn), chunk)]
        return torch.cat(out)


def _energy_inputs(mode: str, w, gw, q, R, t):
    """Route the energy terms' gradients (``FitConfig.energy_trains_field``): returns the
    positive inputs (w, gw, q, R, t) and the negative ones (w, gw, q, t), detached where a term
    must not train theta_w / the handles."""
    if mode == "none":
        w, gw, q, R, t = w.detach(), gw.detach(), q.detach(), R.detach(), t.detach()
    elif mode in ("field", "field_contrast"):
        # the energy terms shape theta_w (and theta_E); the handles follow recon only
        q, R, t = q.detach(), R.detach(), t.detach()
    if mode in ("positive", "field"):
        neg = (w.detach(), gw.detach(), q.detach(), t.detach())
    else:
        neg = (w, gw, q, t)
    return (w, gw, q, R, t), neg


class _LossLog:
    """{term: [value per step]}; a term absent from a step is recorded as NaN."""

    def __init__(self, keys):
        self.v = {k: [] for k in keys}
        self.nan = torch.tensor(float("nan"))

    def record(self, **terms):
        for k in self.v:
            self.v[k].append(terms.get(k, self.nan).detach())

    def lists(self) -> dict:
        return {k: torch.stack(v).tolist() if v else [] for k, v in self.v.items()}


# ---------------------------------------------------------------------------------- fit
def fit_gdgen(scene, config: FitConfig | dict | None = None, seed: int = 0, progress: bool = True,
              extra_observations: list | None = None) -> FitResult:
    """Fit GDGen's eigenmode field, handles and material field to ``scene.observed``.

    ``extra_observations``: further observed Segments of the same body (multi-trajectory
    voting: one shared w, per-trajectory handles). A scene with no observation at all (and no
    extra observations) gets :func:`fit_eigenmodes_geometry_only`, as in the paper. ``config``: FitConfig, a dict of overrides
    (``"preset"`` = "default"/"quick") or None. Every random choice uses ``seed``.
    """
    cfg = FitConfig.coerce(config)
    _check_handles(scene, cfg)
    if cfg.mode == "no_trajectory":
        return fit_eigenmodes_geometry_only(scene, cfg, seed, progress)
    segments = ([scene.observed] if scene.observed is not None else []) + list(extra_observations or [])
    if not segments:
        # the paper (appendix "No observation trajectories"): without observations GDGen
        # reduces to the Simplicits-like geometry-only fit
        res = fit_eigenmodes_geometry_only(scene, cfg, seed, progress)
        res.info["skipped"].insert(0, "no observed trajectory: geometry-only eigenmodes (mode no_trajectory)")
        return res
    t_start = time.perf_counter()
    s = make_setup(scene, cfg, seed)

    joint, joint_why = _detect_joint(scene, cfg)
    with _f32_init():
        field_net = EigenmodeField(s.n_handles, cfg.mlp_layers, cfg.mlp_width, s.centre, s.scale / cfg.input_gain)
    # a joint to the fixed body: gate the modes there (the anchors, not the modes, hold the part)
    _apply_dirichlet(field_net, scene, cfg if joint is None or cfg.dirichlet_gate else replace(
        cfg, dirichlet_gate=True, dirichlet_ramp=0.0))
    field_net = field_net.to(s.dtype)
    field_net.data_init(s.xw, cfg.init_w_std)
    obs = ObservedFrames(segments, s.centre, s.scale, s.n_points, s.dtype)
    handles = _Handles(obs.n, s.H, s.dtype)

    skipped = []
    if joint is None and cfg.joint_anchors:
        skipped.append(f"no joint anchors ({joint_why})")
    if not obs.tracked_ids:
        skipped.append("no tracked-point L2 (observations are untracked: Chamfer recon)")
    if not obs.untracked_ids:
        skipped.append("no Chamfer recon (observations are tracked: L2 recon)")
    if not extra_observations:
        skipped.append("no multi-trajectory voting (one observed trajectory)")

    log = _LossLog(("total", "recon", "ortho", "energy", "contrast", "inv_E", "fixed"))
    sampler = _Sampler(s, cfg, field_net, obs.n)
    fixed_sample = _fixed_sampler(scene, s.xw, s.gen, sampler.n_batch)
    if fixed_sample is None:
        skipped.append("no fixed-point (Dirichlet) term (no fixed points)")
    sample_fixed = (lambda: None) if fixed_sample is None else fixed_sample
    bar = _progress(cfg.steps_stage1 + cfg.steps_stage2, progress, f"gdgen fit {scene.name}")

    def recon(fr, R, t, pid, w):
        return recon_loss(deform(s.xn[pid], w, R, t), fr, pid, obs, s.gen, cfg.chamfer_points)

    # -------------------------------------------------------------- stage 1: recon + ortho
    t_stage1 = time.perf_counter()
    stop_target = cfg.stage1_stop_frac ** 2 * rest_recon(obs, s.xn) if cfg.stage1_stop_window else 0.0
    recon_hist, stopped = [], None
    opt = torch.optim.Adam([{"params": field_net.parameters(), "lr": cfg.lr},
                            {"params": [handles.q, handles.t], "lr": cfg.lr_handles}])
    base_lrs = [g["lr"] for g in opt.param_groups]
    for step in range(cfg.steps_stage1):
        for g, lr0 in zip(opt.param_groups, base_lrs):
            g["lr"] = lr0 * _cosine(step, cfg.steps_stage1, cfg.lr_decay)
        fr = sampler.frames()
        R, t = handles.of(fr)
        pid, w, _ = sampler.points(0)
        l_rec = recon(fr, R, t, pid, w)
        l_orth = ortho_loss(w[:, 1:])
        l_fix = _fixed_term(field_net, sample_fixed, cfg.w_fixed, s.dtype)
        fix = {} if l_fix is None else {"fixed": l_fix}
        loss = cfg.w_recon * l_rec + cfg.w_ortho * l_orth + (0.0 if l_fix is None else cfg.w_fixed * l_fix)
        _check_finite(loss, "stage 1", step, recon=l_rec, ortho=l_orth, **fix)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        log.record(total=loss, recon=l_rec, ortho=l_orth, **fix)
        if step % 20 == 0:
            bar.set_postfix(stage=1, recon=f"{l_rec.item():.2e}", ortho=f"{l_orth.item():.2e}")
        bar.update(1)
        if cfg.stage1_stop_window:
            recon_hist.append(l_rec.item())
            stopped = stage1_stop(recon_hist, cfg.stage1_stop_window, stop_target, cfg.stage1_stop_plateau)
            if stopped:
                break
    steps1 = len(log.v["recon"])

    # -------------------------------------------------------------- stage 2: full loss
    t_stage2 = time.perf_counter()
    mat_in = _MaterialInputs(s, cfg, field_net, handles, obs.n)
    with _f32_init():
        material = MaterialField(s.n_handles, cfg.material_inputs, cfg.attn_dim, cfg.attn_layers, cfg.isotropic)
    material = material.to(s.dtype)
    n_E = 1 if cfg.isotropic else 4
    nc = min(cfg.cubature_points, s.n_points)
    schedule = ContrastiveSchedule.for_steps(cfg.contrast_gamma, cfg.contrast_sigma, cfg.steps_stage2,
                                             cfg.wprev_every)

    # continue stage 1's Adam (a fresh Adam moves every field weight by ~lr on its first
    # steps whatever the gradient, which undoes the reconstruction) and add the material net
    for g, lr0 in zip(opt.param_groups, base_lrs):
        g["lr"] = lr0 * cfg.stage2_field_lr
    opt.add_param_group({"params": list(material.parameters()), "lr": cfg.lr})
    base2 = [g["lr"] for g in opt.param_groups]
    E_all = None
    for step in range(cfg.steps_stage2):
        epoch = step // cfg.wprev_every + 1
        if step % cfg.wprev_every == 0:
            mat_in.refresh(material, E_all)
        for g, lr0 in zip(opt.param_groups, base2):
            g["lr"] = lr0 * _cosine(step, cfg.steps_stage2, cfg.lr_decay)
        fr = sampler.frames()
        R, t = handles.of(fr)
        pid, w, gw_c = sampler.points(nc)
        l_rec = recon(fr, R, t, pid, w)
        l_orth = ortho_loss(w[:, 1:])
        # energy terms on the cubature subset (the first nc sampled points) and on the first
        # energy_frames of the step's frames (already a random subset)
        cid = pid[:nc]
        ef = slice(0, min(cfg.energy_frames, len(fr)))
        (w_p, gw_p, _, R_p, t_p), (w_n, gw_n, q_n, t_n) = _energy_inputs(
            cfg.energy_trains_field, w[:nc], gw_c, handles.q[fr[ef]], R[ef], t[ef])
        E_c = mat_in.moduli(material, cid)
        vc = cubature_weights(s.vol[cid])
        _, F_pos = deform_with_F(s.xn[cid], w_p, gw_p, R_p, t_p)
        W_pos = mean_energy(F_pos, E_c, vc, cfg.nu, s.axes, cfg.stable)
        R_neg, t_neg = schedule.negatives(q_n, t_n, epoch, s.gen)
        _, F_neg = deform_with_F(s.xn[cid], w_n, gw_n, R_neg, t_neg)
        W_neg = mean_energy(F_neg, E_c, vc, cfg.nu, s.axes, cfg.stable)
        l_con = contrast_loss(W_neg, W_pos, cfg.contrast_form, cfg.contrast_floor)
        l_invE = inv_E_loss(E_c, n_E)
        l_fix = _fixed_term(field_net, sample_fixed, cfg.w_fixed, s.dtype)
        fix = {} if l_fix is None else {"fixed": l_fix}
        loss = (cfg.w_recon * l_rec + cfg.w_ortho * l_orth + cfg.w_energy * W_pos
                + cfg.w_contrast * l_con + cfg.w_inv_E * l_invE + (0.0 if l_fix is None else cfg.w_fixed * l_fix))
        _check_finite(loss, "stage 2", step, recon=l_rec, ortho=l_orth, energy=W_pos, contrast=l_con, inv_E=l_invE)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        log.record(total=loss, recon=l_rec, ortho=l_orth, energy=W_pos, contrast=l_con, inv_E=l_invE, **fix)
        if step % 20 == 0:
            bar.set_postfix(stage=2, recon=f"{l_rec.item():.2e}", W=f"{W_pos.item():.2e}",
                            invE=f"{l_invE.item():.2e}")
        bar.update(1)
        if (step + 1) % cfg.wprev_every == 0 or step == cfg.steps_stage2 - 1:
            with torch.no_grad():
                E_all = mat_in.moduli_all(material)
    bar.close()
    stage_time_s = [t_stage2 - t_stage1, time.perf_counter() - t_stage2]
    losses = log.lists()

    with torch.no_grad():
        if E_all is None:
            E_tilde = torch.zeros(s.n_points, 4, dtype=torch.float64)
            E_tilde[:, 0] = 1.0
            skipped.append("no material field (stage 2 has 0 steps): uniform E = E_scale")
            material_out = None
        else:
            mat_in.refresh(material, E_all)
            E_tilde = mat_in.moduli_all(material).double()
            material_out = material
        if cfg.material_mode == "closed_form":
            psi = _unit_energy_densities(cfg, s, field_net, handles, obs.n)
            E_tilde = closed_form_moduli(psi, s.vol, cfg.w_energy, cfg.w_inv_E, n_E, cfg.closed_form_power)
            material_out = None
            skipped.append(f"no material network (closed-form E, power {cfg.closed_form_power:g})")
        E = (E_tilde * cfg.E_scale).numpy()

    result = FitResult(
        config=cfg, field=field_net, material=material_out, E=E, nu=cfg.nu,
        axes=np.asarray(s.axes.double().numpy()), handles=handles.world(obs.seg_frames, s.centre, s.scale),
        losses=losses, info={}, kinematic_fit={}, rest_points=s.rest.copy(),
        volume=np.asarray(scene.volume, float).copy(), mass=np.asarray(scene.mass, float).copy(),
        fingerprint=scene.fingerprint(), scene_name=scene.name, scene_source=getattr(scene, "source", ""),
    )
    result.kinematic_fit = kinematic_fit(result, scene, segments)
    if joint is not None:
        w_rest, _ = result.eigenmodes(s.rest)
        part = joint.get("part") if cfg.rigid_part_mode else None
        if part is not None and not np.asarray(part, bool)[~np.asarray(scene.fixed, bool)].all():
            part = None  # the first of several links: its indicator would cut it loose from the next
        if part is not None:  # the rigid part's indicator as one more mode (FitConfig.rigid_part_mode)
            w_rest = np.concatenate([w_rest, np.asarray(part, float)[:, None]], 1)
        result.joint_anchors = model_anchors(joint, s.rest, w_rest)
        if part is not None:
            result.joint_anchors["rigid_part"] = np.asarray(part, float)
    result.info = {
        "fit_time_s": time.perf_counter() - t_start, "n_points": s.n_points, "J": s.n_handles,
        "n_trajectories": len(segments), "steps": [steps1, cfg.steps_stage2], "seed": int(seed),
        "stage_time_s": stage_time_s, "stage1_stop": stopped,
        "final_losses": {k: (float(np.nanmean(v[-20:])) if len(v) and not np.all(np.isnan(v[-20:])) else None)
                         for k, v in losses.items()},
        "E_median_Pa": np.median(E, 0).tolist(), "kinematic_fit": dict(result.kinematic_fit),
        "skipped": skipped, "joint": joint_why if joint is not None else None,
    }
    return result


@torch.no_grad()
def _unit_energy_densities(cfg: FitConfig, s: FitSetup, field_net, handles: _Handles, n_frames: int) -> torch.Tensor:
    """psi (N,4) float64: the frame-mean energy density per unit modulus of the fitted motion
    on every sample point ([iso = mu + lambda terms per unit E_iso, aniso_k per unit E_k],
    negative parts clamped to 0), floored at 1e-4 of its maximum over points (a dynamic range
    of 1e2 in :func:`~gdgen.fit.losses.closed_form_moduli` at power 1/2) so unstrained points
    get a finite stiffness."""
    R, t = handles.of(torch.arange(n_frames))
    w, gw = field_net.weights(s.xw, with_grad=True)
    unit = torch.ones(4, dtype=s.xw.dtype)
    psi = torch.zeros(s.n_points, 4, dtype=torch.float64)
    for s0 in range(0, n_frames, 8):
        _, F = deform_with_F(s.xn, w, gw * s.scale, R[s0:s0 + 8], t[s0:s0 + 8])
        terms = energy_terms(F, unit, cfg.nu, s.axes, cfg.stable).double()  # (b,N,5)
        iso = (terms[..., 0] + terms[..., 1]).clamp_min(0.0)
        psi[:, 0] += iso.sum(0)
        psi[:, 1:] += terms[..., 2:].clamp_min(0.0).sum(0)
    psi = psi / n_frames
    return torch.maximum(psi, 1e-4 * psi.max(0).values.clamp_min(1e-300))


def kinematic_fit(result: FitResult, scene, segments=None) -> dict:
    """Per-frame handle fit on the observed window(s), scored with :func:`gdcore.metrics.score_segment`
    (averaged over trajectories): this is the appendix's handle-table number, not a simulation error."""
    from gdcore.metrics import score_segment

    segments = segments or [scene.observed]
    scores = []
    for h, seg in zip(result.handles, segments):
        pred = result.predict(h)
        scores.append(score_segment(pred, seg, scene.bbox_diag))
    out = {"chamfer": float(np.mean([s["chamfer"] for s in scores]))}
    if all("l2" in s for s in scores):
        out["l2"] = float(np.mean([s["l2"] for s in scores]))
    return out


# ---------------------------------------------------------------------------------- no trajectory
def fit_eigenmodes_geometry_only(scene, config: FitConfig | dict | None = None, seed: int = 0,
                                 progress: bool = True) -> FitResult:
    """Simplicits-style eigenmodes from geometry alone (no observation, paper appendix
    "No observation trajectories"): minimise the volume-weighted mean energy density under
    random affine handle perturbations z ~ N(0, notraj_sigma^2) (normalised coordinates; the
    learned handles only, the constant handle's energy does not depend on w; handle j's
    perturbation is divided by the RMS of w_j so the energy is invariant to each column's scale) plus
    ``notraj_w_ortho`` * L_ortho; at the end the columns are linearly orthonormalised on the
    rest points (``notraj_orthonormalize``: exact ortho, same affine subspace; the ortho term
    alone converges slowly). No recon term, no material network: E is constant
    (E_iso = E_scale; isotropic unless ``isotropic=False``, then E_k = E_scale too).
    """
    cfg = FitConfig.coerce(config)
    _check_handles(scene, cfg)
    t_start = time.perf_counter()
    s = make_setup(scene, cfg, seed)
    dtype, gen, N, H, xw, xn, vol, axes = s.dtype, s.gen, s.n_points, s.H, s.xw, s.xn, s.vol, s.axes
    with _f32_init():
        field_net = EigenmodeField(s.n_handles, cfg.mlp_layers, cfg.mlp_width, s.centre, s.scale / cfg.notraj_input_gain)
    _apply_dirichlet(field_net, scene, cfg)
    field_net = field_net.to(dtype)
    # unit-std columns: the ortho term starts near its optimum (no recon term to grow them)
    field_net.data_init(xw, 1.0)
    E_t = torch.zeros(4, dtype=dtype)
    E_t[0] = 1.0
    if not cfg.isotropic:
        E_t[1:] = 1.0
    opt = torch.optim.Adam(field_net.parameters(), lr=cfg.lr)
    nc = min(cfg.cubature_points, N)
    B = cfg.notraj_samples
    losses = {"total": [], "energy": [], "ortho": [], "fixed": []}
    fixed_sample = _fixed_sampler(scene, xw, gen, nc)
    sample_fixed = (lambda: None) if fixed_sample is None else fixed_sample
    bar = _progress(cfg.steps_notraj, progress, f"gdgen eigenmodes {scene.name}")
    eye = torch.eye(3, dtype=dtype)
    for step in range(cfg.steps_notraj):
        for g in opt.param_groups:
            g["lr"] = cfg.lr * _cosine(step, cfg.steps_notraj, cfg.lr_decay)
        cid = torch.randperm(N, generator=gen)[:nc]
        w, gw = field_net.weights(xw[cid], with_grad=True)
        z = torch.randn(B, H, 3, 4, generator=gen, dtype=dtype) * cfg.notraj_sigma
        z[:, 0] = 0.0
        # perturb handle j by z_j / rms(w_j): the energy then measures each mode's shape, not
        # its size (else the energy alone is minimised by shrinking every column to 0)
        rms = torch.cat([torch.ones(1, dtype=dtype), w[:, 1:].pow(2).mean(0).sqrt().clamp_min(1e-6)])
        z = z / rms[None, :, None, None]
        _, F = deform_with_F(xn[cid], w, gw * s.scale, eye + z[..., :3], z[..., 3])
        W = mean_energy(F, E_t, cubature_weights(vol[cid]), cfg.nu, axes, cfg.stable)
        l_orth = ortho_loss(field_net(xw[cid]))
        l_fix = fixed_loss(field_net, sample_fixed(), dtype)
        loss = cfg.w_energy * W + cfg.notraj_w_ortho * l_orth + cfg.w_fixed * l_fix
        _check_finite(loss, "geometry-only", step, energy=W, ortho=l_orth, fixed=l_fix)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        for k, v in (("total", loss), ("energy", W), ("ortho", l_orth), ("fixed", l_fix)):
            losses[k].append(v.item())
        if step % 20 == 0:
            bar.set_postfix(W=f"{W.item():.2e}", ortho=f"{l_orth.item():.2e}")
        bar.update(1)
    bar.close()
    if cfg.notraj_orthonormalize:
        field_net.orthonormalise(xw)
    E = np.tile((E_t.double() * cfg.E_scale).numpy(), (N, 1))
    cfg_out = cfg.update({"mode": "no_trajectory"})
    result = FitResult(
        config=cfg_out, field=field_net, material=None, E=E, nu=cfg.nu, axes=axes.double().numpy(),
        handles=[], losses=losses, info={}, kinematic_fit={}, rest_points=s.rest.copy(),
        volume=np.asarray(scene.volume, float).copy(), mass=np.asarray(scene.mass, float).copy(),
        fingerprint=scene.fingerprint(), scene_name=scene.name, scene_source=getattr(scene, "source", ""),
    )
    result.info = {
        "fit_time_s": time.perf_counter() - t_start, "n_points": N, "J": s.n_handles, "n_trajectories": 0,
        "steps": [cfg.steps_notraj], "seed": int(seed),
        "final_losses": {k: float(np.mean(v[-20:])) for k, v in losses.items() if v},
        "skipped": ["no reconstruction (no observed trajectory used)",
                    "no material network (constant E, Simplicits-like)"],
    }
    return result
