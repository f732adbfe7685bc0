"""GDGen fitting (paper section 4, algorithm 1, appendix A) in Torch.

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
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from gdgen.fit.config import FitConfig
from gdgen.fit.eigenmodes import EigenmodeField, evaluate, ortho_loss
from gdgen.fit.energy import energy_terms
from gdgen.fit.handles import deform, deform_with_F, quat_to_matrix, to_world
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
    joint_anchors: dict | None = None  # joint anchors {"points" (k,3), "w" (k,J+1)} (gdgen.fit.anchors)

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

    def predict(self, handles: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
        """phi(x) (T,M,3) m for world handles (T,J+1,7) at points (default rest points)."""
        from gdgen.fit.handles import handles_to_z

        x = self.rest_points if points is None else np.asarray(points, float)
        w, _ = self.eigenmodes(x)
        z = handles_to_z(handles)  # (T,H,3,4)
        disp = np.einsum("thab,nb->tnha", z[..., :3], x) + z[:, None, :, :, 3]
        return x[None] + np.einsum("nh,tnha->tna", w, disp)

    def reduced_model(self):
        """:class:`gdgen.reduced_model.ReducedModel` on the rest sample points."""
        from gdgen.reduced_model import ReducedModel

        w, gw = self.eigenmodes(self.rest_points)
        info = {"method": "gdgen", "J": self.field.n_handles, "E_scale": self.config.E_scale,
                "isotropic": self.config.isotropic, "mode": self.config.mode,
                "kinematic_fit": dict(self.kinematic_fit)}
        return ReducedModel(rest_points=np.array(self.rest_points, float), w=w, grad_w=gw,
                            volume=np.array(self.volume, float), mass=np.array(self.mass, float),
                            E=np.array(self.E, float), nu=float(self.nu), axes=np.array(self.axes, float),
                            info=info, joint_anchors=None if self.joint_anchors is None else
                            {"points": np.array(self.joint_anchors["points"], float), "w": np.array(self.joint_anchors["w"], float)})


# ---------------------------------------------------------------------------------- helpers
def _normalisation(rest: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = rest.min(0), rest.max(0)
    centre = 0.5 * (lo + hi)
    scale = 0.5 * float(np.linalg.norm(hi - lo))
    return centre, max(scale, 1e-12)


class _Trajectories:
    """All observed frames t >= 1 of O trajectories, flattened, in normalised coordinates."""

    def __init__(self, segments, centre, scale, n_points, dtype):
        self.seg_frames = []  # per trajectory: number of frames T_o
        self.tracked_ids, self.untracked_ids = [], []
        tracked, untracked = [], []
        k = 0
        for o, seg in enumerate(segments):
            T = seg.n_frames
            self.seg_frames.append(T)
            for t in range(1, T):
                pts = (np.asarray(seg.frame(t), float) - centre) / scale
                if seg.tracked:
                    if pts.shape != (n_points, 3):
                        raise ValueError(f"observed trajectory {o} frame {t}: shape {pts.shape}, expected ({n_points},3)")
                    tracked.append(pts)
                    self.tracked_ids.append(k)
                else:
                    untracked.append(torch.as_tensor(pts, dtype=dtype))
                    self.untracked_ids.append(k)
                k += 1
        self.n = k
        self.is_tracked = np.zeros(k, bool)
        self.is_tracked[self.tracked_ids] = True
        self.row = np.full(k, -1)
        self.row[self.tracked_ids] = np.arange(len(self.tracked_ids))
        self.row[self.untracked_ids] = np.arange(len(self.untracked_ids))
        self.tracked = torch.as_tensor(np.stack(tracked), dtype=dtype) if tracked else None
        self.untracked = untracked


def _chamfer_torch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chamfer (metrics convention, squared distances, mean both ways) of (M,3), (K,3)."""
    d = torch.cdist(a, b) ** 2
    return d.min(1).values.mean() + d.min(0).values.mean()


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
    return decay + (1 - decay) * 0.5 * (1 + math.cos(math.pi * min(step, total) / max(total, 1)))


def _progress(total, enabled, desc):
    from tqdm.auto import tqdm
    import sys

    return tqdm(total=total, disable=not (enabled and sys.stderr.isatty()), desc=desc, leave=False)


def _setup(scene, cfg: FitConfig, seed: int):
    """Shared start of both fits: torch threads and seeds, the rest points in world (xw) and
    normalised (xn) coordinates, volumes and unit anisotropy axes, as tensors of cfg.dtype.
    Returns (dtype, gen, rest, N, centre, scale, J, H, xw, xn, vol, axes)."""
    torch.set_num_threads(max(1, cfg.threads))
    dtype = getattr(torch, cfg.dtype)
    gen = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))  # network inits
    rest = np.asarray(scene.rest_points, float)
    centre, scale = _normalisation(rest)
    xw = torch.as_tensor(rest, dtype=dtype)  # world (the field normalises internally)
    xn = (xw - torch.as_tensor(centre, dtype=dtype)) / scale
    vol = torch.as_tensor(np.asarray(scene.volume, float), dtype=dtype)
    axes = torch.as_tensor(np.asarray(cfg.axes, float), dtype=dtype)
    axes = axes / axes.norm(dim=-1, keepdim=True)
    J = cfg.n_handles
    return dtype, gen, rest, len(rest), centre, scale, J, J + 1, xw, xn, vol, axes


def _fixed_sampler(scene, xw, gen, n: int):
    """Returns f() -> world points of up to n random fixed points per call (None: no fixed)."""
    fixed = np.nonzero(np.asarray(scene.fixed, bool))[0]
    if len(fixed) == 0:
        return None
    fx = torch.as_tensor(fixed)

    def sample():
        return xw[fx[torch.randperm(len(fx), generator=gen)[:n]]]

    return sample


def _detect_joint(scene, cfg: FitConfig):
    """(joint or None, reason): :func:`gdgen.fit.anchors.detect_joint` on the tracked observation."""
    if not cfg.joint_anchors:
        return None, "off"
    obs = scene.observed
    if obs is None or not obs.tracked:
        return None, "observation is not tracked"
    from gdgen.fit.anchors import detect_joint

    return detect_joint(scene.rest_points, obs.points, scene.fixed, scene.bbox_diag, cfg.anchor_still)


def _apply_dirichlet(field_net, scene, cfg: FitConfig) -> None:
    """Gate the learned modes to 0 on the scene's fixed points (``cfg.dirichlet_gate``)."""
    fixed = np.asarray(scene.fixed, bool)
    if cfg.dirichlet_gate and fixed.any():
        rest = np.asarray(scene.rest_points, float)
        ramp = 0.0
        if cfg.dirichlet_ramp > 0:  # in median nearest-neighbour spacings of the sample points
            from scipy.spatial import cKDTree

            nn = cKDTree(rest).query(rest, k=2)[0][:, 1]
            ramp = cfg.dirichlet_ramp * float(np.median(nn))
        field_net.set_dirichlet(rest, fixed, ramp)


def _fixed_loss(field_net, sample) -> torch.Tensor:
    """Mean squared learned weight (columns 1..J) on sampled fixed points (0 without any)."""
    if sample is None:
        return torch.zeros(())
    return field_net(sample()).pow(2).mean()


def _check_handles(scene, cfg: FitConfig) -> None:
    """J must not exceed the number of sample points (the eigenmode fit is rank-deficient)."""
    n = int(scene.n_points)
    if cfg.n_handles > n:
        from scenes.errors import SceneError

        raise SceneError(scene.source or scene.name, "n_handles", f"J <= N = {n} sample points",
                         f"J = {cfg.n_handles}")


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
    dtype, gen, rest, N, centre, scale, J, H, xw, xn, vol, axes = _setup(scene, cfg, seed)

    joint, joint_why = _detect_joint(scene, cfg)
    with _f32_init():
        field_net = EigenmodeField(J, cfg.mlp_layers, cfg.mlp_width, centre, scale / cfg.input_gain)
    # a joint to the fixed body: gate the modes there (the anchors, not the modes, hold the part)
    _apply_dirichlet(field_net, scene, cfg if joint is None or cfg.dirichlet_gate else replace(
        cfg, dirichlet_gate=True, dirichlet_ramp=0.0))
    field_net = field_net.to(dtype)
    field_net.data_init(xw, cfg.init_w_std)
    traj = _Trajectories(segments, centre, scale, N, dtype)
    n_fr = traj.n
    # handle parameters of frames t >= 1 (frame 0 is the identity, not a parameter)
    q_par = torch.zeros(n_fr, H, 4, dtype=dtype)
    q_par[..., 0] = 1.0
    q_par.requires_grad_(True)
    t_par = torch.zeros(n_fr, H, 3, dtype=dtype, requires_grad=True)

    skipped = []
    if joint is None and cfg.joint_anchors:
        skipped.append(f"no joint anchors ({joint_why})")
    if not traj.tracked_ids:
        skipped.append("no tracked-point L2 (observations are untracked: Chamfer recon)")
    if not traj.untracked_ids:
        skipped.append("no Chamfer recon (observations are tracked: L2 recon)")
    if extra_observations:
        pass
    else:
        skipped.append("no multi-trajectory voting (one observed trajectory)")

    losses: dict[str, list] = {k: [] for k in ("total", "recon", "ortho", "energy", "contrast", "inv_E", "fixed")}
    nb = min(cfg.batch_points, N)
    fixed_sample = _fixed_sampler(scene, xw, gen, nb)
    if fixed_sample is None:
        skipped.append("no fixed-point (Dirichlet) term (no fixed points)")
    nc = min(cfg.cubature_points, N)

    def sample_frames():
        k = min(cfg.batch_frames, n_fr)
        return torch.randperm(n_fr, generator=gen)[:k]

    def handles_of(fr):
        return quat_to_matrix(q_par[fr]), t_par[fr]

    def recon_loss(fr, R, t, pid, w):
        """Mean recon over the sampled frames: squared L2 (tracked) or Chamfer (untracked),
        in normalised units, on the sampled points pid with weights w (len(pid),H)."""
        fr_np = fr.numpy()
        tr = traj.is_tracked[fr_np]
        loss = torch.zeros((), dtype=dtype)
        pred = deform(xn[pid], w, R, t)  # (B,P,3)
        if tr.all():
            tgt = traj.tracked[torch.as_tensor(traj.row[fr_np])][:, pid]
            return ((pred - tgt) ** 2).sum(-1).mean()
        if tr.any():
            sel = torch.as_tensor(np.nonzero(tr)[0])
            tgt = traj.tracked[torch.as_tensor(traj.row[fr_np[tr]])][:, pid]
            loss = loss + ((pred[sel] - tgt) ** 2).sum(-1).mean() * int(tr.sum())
        for b in np.nonzero(~tr)[0]:
            obs = traj.untracked[traj.row[fr_np[b]]]
            oid = torch.randperm(len(obs), generator=gen)[:cfg.chamfer_points]
            loss = loss + _chamfer_torch(pred[b], obs[oid])
        return loss / len(fr_np)

    def sample_points(n_grad: int):
        """pid = [cubature ids (n_grad, with d w/d x) | further recon ids]; returns pid, w, gw."""
        pid = torch.randperm(N, generator=gen)[:max(nb, n_grad)]
        if n_grad == 0:
            return pid, field_net.weights(xw[pid]), None
        w_c, gw_c = field_net.weights(xw[pid[:n_grad]], with_grad=True)
        if len(pid) > n_grad:
            w_r = field_net.weights(xw[pid[n_grad:]])
            w = torch.cat([w_c, w_r], 0)
        else:
            w = w_c
        return pid, w, gw_c * scale  # d w / d x~ (normalised units)

    total_steps = cfg.steps_stage1 + cfg.steps_stage2
    bar = _progress(total_steps, progress, f"gdgen fit {scene.name}")
    nan = torch.tensor(float("nan"))

    def record(**terms):
        for k in losses:
            losses[k].append(terms.get(k, nan).detach())

    # -------------------------------------------------------------- stage 1
    opt = torch.optim.Adam([{"params": field_net.parameters(), "lr": cfg.lr},
                            {"params": [q_par, t_par], "lr": cfg.lr_handles}])
    base_lrs = [g["lr"] for g in opt.param_groups]
    for step in range(cfg.steps_stage1):
        for g, lr0 in zip(opt.param_groups, base_lrs):
            g["lr"] = lr0 * _cosine(step, cfg.steps_stage1, cfg.lr_decay)
        fr = sample_frames()
        R, t = handles_of(fr)
        pid, w, _ = sample_points(0)
        l_rec = recon_loss(fr, R, t, pid, w)
        l_orth = ortho_loss(w[:, 1:])
        l_fix = _fixed_loss(field_net, fixed_sample).to(dtype)
        loss = cfg.w_recon * l_rec + cfg.w_ortho * l_orth + cfg.w_fixed * l_fix
        _check_finite(loss, "stage 1", step, recon=l_rec, ortho=l_orth, fixed=l_fix)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        record(total=loss, recon=l_rec, ortho=l_orth, fixed=l_fix)
        if step % 20 == 0:
            bar.set_postfix(stage=1, recon=f"{l_rec.item():.2e}", ortho=f"{l_orth.item():.2e}")
        bar.update(1)

    # -------------------------------------------------------------- stage 2
    knn = knn_indices(rest, cfg.knn)
    nbr = torch.as_tensor(knn)
    Lop = torch.as_tensor(lsq_gradient_operator(xn.double().numpy(), knn), dtype=dtype)
    anchors = torch.randperm(N, generator=gen)[:min(cfg.n_global_anchors, N)]
    with _f32_init():
        material = MaterialField(J, cfg.material_inputs, cfg.attn_dim, cfg.attn_layers, cfg.isotropic)
    material = material.to(dtype)
    Wprev = torch.zeros(N, 5, dtype=dtype)  # log-scaled per-term energy: uniform at start
    feat = None
    n_E = 1 if cfg.isotropic else 4
    n_epochs = max(1, math.ceil(cfg.steps_stage2 / cfg.wprev_every))

    @torch.no_grad()
    def refresh_features(E_all: torch.Tensor | None):
        """Per-epoch features for the material net (detached) and W_prev."""
        nonlocal Wprev
        w_l = field_net(xw)
        g = lsq_gradient(w_l, nbr, Lop)  # d w / d x~ (normalised units)
        var = local_variance(w_l, nbr)
        if E_all is not None:
            fr = torch.arange(n_fr)[:: max(1, n_fr // 16)]
            R, t = handles_of(fr)
            w, gw = field_net.weights(xw, with_grad=True)
            _, F = deform_with_F(xn, w, gw * scale, R, t)
            Wt = energy_terms(F, E_all[None], cfg.nu, axes, cfg.stable).mean(0)  # (N,5)
            Wt = Wt.clamp_min(0.0)  # the paper's mu term can be < 0 under compression
            Wprev = torch.log1p(Wt / Wt.mean(0).clamp_min(1e-12))
        return material.features(w_l, g, var, Wprev)

    # continue stage 1's Adam (a fresh Adam moves every field weight by ~lr on its first
    # steps whatever the gradient, which undoes the reconstruction) and add the material net
    opt2 = opt
    for g, lr0 in zip(opt2.param_groups, base_lrs):
        g["lr"] = lr0 * cfg.stage2_field_lr
    opt2.add_param_group({"params": list(material.parameters()), "lr": cfg.lr})
    base2 = [g["lr"] for g in opt2.param_groups]
    E_all = None
    for step in range(cfg.steps_stage2):
        epoch = step // cfg.wprev_every + 1
        if step % cfg.wprev_every == 0:
            feat = refresh_features(E_all)
        for g, lr0 in zip(opt2.param_groups, base2):
            g["lr"] = lr0 * _cosine(step, cfg.steps_stage2, cfg.lr_decay)
        fr = sample_frames()
        R, t = handles_of(fr)
        pid, w, gw_c = sample_points(nc)
        l_rec = recon_loss(fr, R, t, pid, w)
        l_orth = ortho_loss(w[:, 1:])
        # energy terms on the cubature subset (first nc sampled points)
        cid = pid[:nc]
        w_c = w[:nc]
        ef = slice(0, min(cfg.energy_frames, len(fr)))  # frames are already a random subset
        qe, Re, te = q_par[fr[ef]], R[ef], t[ef]
        if cfg.energy_trains_field not in ("all", "positive", "field", "field_contrast", "none"):
            raise ValueError("energy_trains_field must be all/positive/field/field_contrast/none, "
                             f"got {cfg.energy_trains_field!r}")
        if cfg.energy_trains_field == "none":
            w_c, gw_c, qe, Re, te = w_c.detach(), gw_c.detach(), qe.detach(), Re.detach(), te.detach()
        elif cfg.energy_trains_field in ("field", "field_contrast"):
            # the energy terms shape theta_w (and theta_E); the handles follow recon only
            qe, Re, te = qe.detach(), Re.detach(), te.detach()
        E_c = material(xn[cid], feat, nbr[cid], anchors)
        vc = vol[cid] / vol[cid].sum()
        _, F_pos = deform_with_F(xn[cid], w_c, gw_c, Re, te)
        W_pos = (energy_terms(F_pos, E_c[None], cfg.nu, axes, cfg.stable).sum(-1) * vc).sum(-1).mean()
        alpha_e = 1.0 - cfg.contrast_gamma ** (epoch / n_epochs)
        eps_q = torch.randn(qe.shape, generator=gen, dtype=dtype) * cfg.contrast_sigma
        eps_t = torch.randn(te.shape, generator=gen, dtype=dtype) * cfg.contrast_sigma
        if cfg.energy_trains_field in ("positive", "field"):
            w_n, gw_n, qn_, tn_ = w_c.detach(), gw_c.detach(), qe.detach(), te.detach()
        else:
            w_n, gw_n, qn_, tn_ = w_c, gw_c, qe, te
        R_neg = quat_to_matrix(qn_ + alpha_e * eps_q)
        _, F_neg = deform_with_F(xn[cid], w_n, gw_n, R_neg, tn_ + alpha_e * eps_t)
        W_neg = (energy_terms(F_neg, E_c[None], cfg.nu, axes, cfg.stable).sum(-1) * vc).sum(-1).mean()
        if cfg.contrast_form == "reciprocal":
            l_con = 1.0 / (W_neg.clamp_min(0.0) + cfg.contrast_floor)
        elif cfg.contrast_form == "ratio":
            l_con = W_pos.detach() / (W_neg.clamp_min(0.0) + cfg.contrast_floor)
        else:
            raise ValueError(f"contrast_form must be reciprocal/ratio, got {cfg.contrast_form!r}")
        l_invE = (1.0 / E_c[:, :n_E]).mean()
        l_fix = _fixed_loss(field_net, fixed_sample).to(dtype)
        loss = (cfg.w_recon * l_rec + cfg.w_ortho * l_orth + cfg.w_energy * W_pos
                + cfg.w_contrast * l_con + cfg.w_inv_E * l_invE + cfg.w_fixed * l_fix)
        _check_finite(loss, "stage 2", step, recon=l_rec, ortho=l_orth, energy=W_pos, contrast=l_con, inv_E=l_invE)
        opt2.zero_grad(set_to_none=True)
        loss.backward()
        opt2.step()
        record(total=loss, recon=l_rec, ortho=l_orth, energy=W_pos, contrast=l_con, inv_E=l_invE, fixed=l_fix)
        if step % 20 == 0:
            bar.set_postfix(stage=2, recon=f"{l_rec.item():.2e}", W=f"{W_pos.item():.2e}",
                            invE=f"{l_invE.item():.2e}")
        bar.update(1)
        if (step + 1) % cfg.wprev_every == 0 or step == cfg.steps_stage2 - 1:
            with torch.no_grad():
                E_all = _material_all(material, xn, feat, nbr, anchors)
    bar.close()
    losses = {k: torch.stack(v).tolist() if v else [] for k, v in losses.items()}

    with torch.no_grad():
        if E_all is None:
            E_tilde = torch.zeros(N, 4, dtype=torch.float64)
            E_tilde[:, 0] = 1.0
            skipped.append("no material field (stage 2 has 0 steps): uniform E = E_scale")
            material_out = None
        else:
            feat = refresh_features(E_all)
            E_tilde = _material_all(material, xn, feat, nbr, anchors).double()
            material_out = material
        if cfg.material_mode == "closed_form":
            E_tilde = _closed_form_moduli(cfg, field_net, xw, xn, scale, vol, axes, handles_of, n_fr, n_E)
            material_out = None
            skipped.append(f"no material network (closed-form E, power {cfg.closed_form_power:g})")
        E = (E_tilde * cfg.E_scale).numpy()
        # world handles, frame 0 = identity, per trajectory
        qn = (q_par / q_par.norm(dim=-1, keepdim=True)).double().numpy()
        tn = t_par.double().numpy()
    handles = []
    k = 0
    ident = np.zeros((1, H, 7))
    ident[..., 0] = 1.0
    for T in traj.seg_frames:
        hw = to_world(qn[k:k + T - 1], tn[k:k + T - 1], centre, scale)
        handles.append(np.concatenate([ident, hw], 0))
        k += T - 1

    result = FitResult(
        config=cfg, field=field_net, material=material_out, E=E, nu=cfg.nu,
        axes=np.asarray(axes.double().numpy()), handles=handles, losses=losses, info={},
        kinematic_fit={}, rest_points=rest.copy(), volume=np.asarray(scene.volume, float).copy(),
        mass=np.asarray(scene.mass, float).copy(), fingerprint=scene.fingerprint(),
        scene_name=scene.name, scene_source=getattr(scene, "source", ""),
    )
    result.kinematic_fit = kinematic_fit(result, scene, segments)
    if joint is not None:
        from gdgen.fit.anchors import anchor_weights

        w_rest, _ = result.eigenmodes(rest)
        result.joint_anchors = {"points": joint["points"], "w": anchor_weights(joint, rest, w_rest)}
    fit_time = time.perf_counter() - t_start
    result.info = {
        "fit_time_s": fit_time, "n_points": N, "J": J, "n_trajectories": len(segments),
        "steps": [cfg.steps_stage1, cfg.steps_stage2], "seed": int(seed),
        "final_losses": {k: (float(np.nanmean(v[-20:])) if len(v) and not np.all(np.isnan(v[-20:])) else None)
                         for k, v in losses.items()},
        "E_median_Pa": np.median(E, 0).tolist(), "kinematic_fit": dict(result.kinematic_fit),
        "skipped": skipped, "joint": joint_why if joint is not None else None,
    }
    return result


@torch.no_grad()
def _closed_form_moduli(cfg: FitConfig, field_net, xw, xn, scale, vol, axes, handles_of, n_fr: int,
                        n_E: int) -> torch.Tensor:
    """Per-point moduli E~ (N,4) that minimise the paper's material terms for the fitted motion.

    Per point i and term k the stage-2 loss has w_energy v_i E_ik psi_ik + w_inv_E / (N n_E E_ik)
    (v_i = vol_i / sum vol, psi_ik the frame-mean energy density of term k at unit modulus
    under the fitted handles: iso = mu + lambda terms per unit E_iso, aniso per unit E_k),
    minimised at E_ik = sqrt(w_inv_E / (N n_E w_energy v_i psi_ik)) (power 1/2; the contrastive
    term is left out). ``closed_form_power`` p != 1/2 uses (that)^(2p) rescaled to the same
    median. psi is floored at 1e-4 of its maximum over points (a dynamic range of 1e2 at p = 1/2)
    so unstrained points get a finite stiffness."""
    N = len(xw)
    fr = torch.arange(n_fr)
    R, t = handles_of(fr)
    w, gw = field_net.weights(xw, with_grad=True)
    unit = torch.ones(4, dtype=xw.dtype)
    psi = torch.zeros(N, 4, dtype=torch.float64)
    for s0 in range(0, n_fr, 8):
        _, F = deform_with_F(xn, w, gw * scale, R[s0:s0 + 8], t[s0:s0 + 8])
        terms = energy_terms(F, unit, cfg.nu, axes, cfg.stable).double()  # (b,N,5)
        iso = (terms[..., 0] + terms[..., 1]).clamp_min(0.0)
        psi[:, 0] += iso.sum(0)
        psi[:, 1:] += terms[..., 2:].clamp_min(0.0).sum(0)
    psi = psi / n_fr
    psi = torch.maximum(psi, 1e-4 * psi.max(0).values.clamp_min(1e-300))
    v = (vol / vol.sum()).double()[:, None]
    E = torch.sqrt(cfg.w_inv_E / (N * n_E * cfg.w_energy * v * psi))
    p = float(cfg.closed_form_power)
    if p != 0.5:
        med = E.median(0).values
        E = E ** (2 * p)
        E = E * med / E.median(0).values
    if n_E == 1:
        E[:, 1:] = 0.0
    return E


def _material_all(material, xn, feat, nbr, anchors, chunk: int = 4096) -> torch.Tensor:
    out = [material(xn[s:s + chunk], feat, nbr[s:s + chunk], anchors) for s in range(0, len(xn), chunk)]
    return torch.cat(out)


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
    dtype, gen, rest, N, centre, scale, J, H, xw, xn, vol, axes = _setup(scene, cfg, seed)
    with _f32_init():
        field_net = EigenmodeField(J, cfg.mlp_layers, cfg.mlp_width, centre, scale / cfg.notraj_input_gain)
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
        _, F = deform_with_F(xn[cid], w, gw * scale, eye + z[..., :3], z[..., 3])
        vc = vol[cid] / vol[cid].sum()
        W = (energy_terms(F, E_t, cfg.nu, axes, cfg.stable).sum(-1) * vc).sum(-1).mean()
        l_orth = ortho_loss(field_net(xw[cid]))
        l_fix = _fixed_loss(field_net, fixed_sample).to(dtype)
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
        handles=[], losses=losses, info={}, kinematic_fit={}, rest_points=rest.copy(),
        volume=np.asarray(scene.volume, float).copy(), mass=np.asarray(scene.mass, float).copy(),
        fingerprint=scene.fingerprint(), scene_name=scene.name, scene_source=getattr(scene, "source", ""),
    )
    result.info = {
        "fit_time_s": time.perf_counter() - t_start, "n_points": N, "J": J, "n_trajectories": 0,
        "steps": [cfg.steps_notraj], "seed": int(seed),
        "final_losses": {k: float(np.mean(v[-20:])) for k, v in losses.items() if v},
        "skipped": ["no reconstruction (no observed trajectory used)",
                    "no material network (constant E, Simplicits-like)"],
    }
    return result
