"""The training losses of the GDGen fit (paper section 4, eqs. loss_ortho, loss_recon_single,
loss_recon_multiple, loss1 and lossfull; appendix A "Training Scheme").

    stage 1:  L1 = w_recon L_recon + w_ortho L_ortho (+ w_fixed L_fixed)
    stage 2:  L  = L1 + w_energy W(T_pos) + w_contrast L_contrast(W(T_neg)) + w_inv_E L_inv_E

Units: inside the fit every length is in normalised coordinates x~ = (x - c) / s (c the rest
bounding-box centre, s its half diagonal, see :mod:`gdgen.fit.config`), so L_recon is in units
of s^2; deformation gradients are dimensionless; moduli are E~ = E / E_scale, so the energy
densities W are in units of E_scale (J/m^3 / E_scale) and L_inv_E in 1 / E_scale. Every function
here is differentiable in Torch and draws its random numbers (if any) from the generator it is
given, in a fixed order, so a seeded fit is reproducible.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from gdgen.fit.energy import energy_terms
from gdgen.fit.handles import quat_to_matrix

# ---------------------------------------------------------------------------- reconstruction
class ObservedFrames:
    """Every observed frame t >= 1 of O trajectories, flattened into one index k, in normalised
    coordinates (the targets of L_recon; frame 0 is the rest shape, fitted by identity handles).

    segments: scenes.scene.Segment list; centre (3,) m and scale (m) of the normalisation;
    n_points: N, the sample-point count a tracked frame must have; dtype: torch dtype.

    Attributes: ``seg_frames`` frames T_o per trajectory; ``n`` total frames sum_o (T_o - 1);
    ``is_tracked`` (n,) bool; ``row`` (n,) row of frame k in ``tracked`` or ``untracked``;
    ``tracked`` (n_tracked, N, 3) tensor or None; ``untracked`` list of (M_k, 3) tensors;
    ``tracked_ids`` / ``untracked_ids`` the frame indices k of either kind.
    """

    def __init__(self, segments, centre, scale, n_points, dtype):
        self.seg_frames = []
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


def chamfer_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Differentiable Chamfer distance of point sets a (M,3) and b (K,3), in squared units of
    the coordinates: mean_a min_b |a - b|^2 + mean_b min_a |a - b|^2 (the convention of
    :func:`gdcore.metrics.chamfer`, which scores but does not differentiate)."""
    d = torch.cdist(a, b) ** 2
    return d.min(1).values.mean() + d.min(0).values.mean()


def recon_loss(pred: torch.Tensor, frames: torch.Tensor, pid: torch.Tensor, obs: ObservedFrames,
               gen: torch.Generator, chamfer_points: int) -> torch.Tensor:
    """L_recon: the mean over the sampled frames of D(x_t, x^_t) (units s^2).

    pred (B,P,3): phi(x~) of the sampled points ``pid`` (P,) on the sampled frames ``frames``
    (B,) (indices into ``obs``). A tracked frame uses the squared L2 distance, mean over the P
    points, D = mean_i |x^_i - x_i|^2; an untracked one :func:`chamfer_loss` against
    ``chamfer_points`` observed points drawn from ``gen`` (one draw per untracked frame, in
    frame order)."""
    fr_np = frames.numpy()
    tr = obs.is_tracked[fr_np]
    loss = torch.zeros((), dtype=pred.dtype)
    if tr.all():
        tgt = obs.tracked[torch.as_tensor(obs.row[fr_np])][:, pid]
        return ((pred - tgt) ** 2).sum(-1).mean()
    if tr.any():
        sel = torch.as_tensor(np.nonzero(tr)[0])
        tgt = obs.tracked[torch.as_tensor(obs.row[fr_np[tr]])][:, pid]
        loss = loss + ((pred[sel] - tgt) ** 2).sum(-1).mean() * int(tr.sum())
    for b in np.nonzero(~tr)[0]:
        pts = obs.untracked[obs.row[fr_np[b]]]
        oid = torch.randperm(len(pts), generator=gen)[:chamfer_points]
        loss = loss + chamfer_loss(pred[b], pts[oid])
    return loss / len(fr_np)


# ---------------------------------------------------------------------------- eigenmodes
def ortho_loss(w: torch.Tensor) -> torch.Tensor:
    """L_ortho = (1/J^2) sum_jj' (w_j . w_j' / N - delta_jj')^2 (dimensionless) over the J
    *learned* columns w (N,J) (the constant handle is not included; the paper's Simplicits
    orthogonality with the Gram matrix divided by N so it does not depend on the sample count)."""
    N, J = w.shape
    G = w.T @ w / N
    return ((G - torch.eye(J, dtype=w.dtype, device=w.device)) ** 2).sum() / J**2


def fixed_loss(field, points: torch.Tensor | None, dtype: torch.dtype) -> torch.Tensor:
    """L_fixed = mean |w_1..J|^2 (dimensionless) of the eigenmode field ``field`` (an
    :class:`~gdgen.fit.eigenmodes.EigenmodeField`) at sampled fixed points (M,3) m; 0 when the
    scene has none (``points`` None). An addition to the paper (``FitConfig.w_fixed``)."""
    if points is None:
        return torch.zeros((), dtype=dtype)
    return field(points).pow(2).mean().to(dtype)


# ---------------------------------------------------------------------------- energy
def cubature_weights(vol: torch.Tensor) -> torch.Tensor:
    """v_i = vol_i / sum vol (M,) of the cubature points' volumes (M,) m^3 (dimensionless)."""
    return vol / vol.sum()


def mean_energy(F: torch.Tensor, E: torch.Tensor, vc: torch.Tensor, nu: float, axes: torch.Tensor,
                stable: bool) -> torch.Tensor:
    """W(T) = mean_b sum_i v_i W_total(F_bi; E_i): the volume-weighted mean energy density of
    the anisotropic Neo-Hookean model (:func:`gdgen.fit.energy.energy_terms`), averaged over the
    B frames. F (B,M,3,3) dimensionless; E (M,4) or (4,) E~ = [E_iso, E_1..3] / E_scale;
    vc (M,) from :func:`cubature_weights`; axes (3,3) unit rows a_k. Units of E."""
    return (energy_terms(F, E, nu, axes, stable).sum(-1) * vc).sum(-1).mean()


@dataclass(frozen=True)
class ContrastiveSchedule:
    """Negative handles of the energy-contrastive term (appendix "Regarding contrastive training"):

        T_neg = T_pos + alpha_e eps,   alpha_e = 1 - gamma^(e / n_epochs),   eps ~ N(0, sigma^2)

    on the 7 handle numbers (quaternion wxyz, normalised afterwards, and translation in
    normalised units; the paper's "N(1,0)" read as a zero-mean normal). e is the stage-2 epoch,
    1-based, so alpha_e grows from 1 - gamma^(1/n_epochs) to 1 - gamma."""

    gamma: float  # noise reduction intensity in [0, 1]
    sigma: float  # std of eps
    n_epochs: int  # total stage-2 epochs

    @staticmethod
    def for_steps(gamma: float, sigma: float, steps: int, steps_per_epoch: int) -> "ContrastiveSchedule":
        """The schedule of a stage 2 of ``steps`` steps in epochs of ``steps_per_epoch``."""
        return ContrastiveSchedule(gamma, sigma, max(1, math.ceil(steps / steps_per_epoch)))

    def alpha(self, epoch: int) -> float:
        """alpha_e at the 1-based epoch e."""
        return 1.0 - self.gamma ** (epoch / self.n_epochs)

    def negatives(self, q: torch.Tensor, t: torch.Tensor, epoch: int,
                  gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """(R_neg (...,3,3), t_neg (...,3)) from positive quaternions q (...,4) and translations
        t (...,3); eps is drawn from ``gen``, quaternion part first."""
        alpha = self.alpha(epoch)
        eps_q = torch.randn(q.shape, generator=gen, dtype=q.dtype) * self.sigma
        eps_t = torch.randn(t.shape, generator=gen, dtype=t.dtype) * self.sigma
        return quat_to_matrix(q + alpha * eps_q), t + alpha * eps_t


def contrast_loss(W_neg: torch.Tensor, W_pos: torch.Tensor, form: str, floor: float) -> torch.Tensor:
    """L_contrast from the energies of the negative and positive handles (units of E).

    ``"reciprocal"``: the paper's 1 / W(T_neg) (units 1/E); ``"ratio"``: W(T_pos) / W(T_neg)
    with W(T_pos) held constant (dimensionless, scale-free in E). W_neg is clamped at 0 and
    ``floor`` added (W_neg can approach 0 while alpha_e ~ 0)."""
    if form == "reciprocal":
        return 1.0 / (W_neg.clamp_min(0.0) + floor)
    if form == "ratio":
        return W_pos.detach() / (W_neg.clamp_min(0.0) + floor)
    raise ValueError(f"contrast_form must be reciprocal/ratio, got {form!r}")


# ---------------------------------------------------------------------------- material
def inv_E_loss(E: torch.Tensor, n_E: int) -> torch.Tensor:
    """L_inv_E = mean 1/E~ over the first ``n_E`` moduli of E~ (M,4) (1 isotropic, 4
    anisotropic), units 1/E_scale: keeps the energy terms from driving the stiffness to 0."""
    return (1.0 / E[:, :n_E]).mean()


def closed_form_moduli(psi: torch.Tensor, vol: torch.Tensor, w_energy: float, w_inv_E: float, n_E: int,
                       power: float = 0.5) -> torch.Tensor:
    """Per-point moduli E~ (N,4) that minimise the stage-2 material terms for a fixed motion.

    psi (N,4): frame-mean energy density of each term at unit modulus (iso = mu + lambda terms
    per unit E_iso, aniso per unit E_k), floored by the caller; vol (N,) m^3. Per point i and
    term k the loss holds w_energy v_i E_ik psi_ik + w_inv_E / (N n_E E_ik) (v_i = vol_i / sum
    vol), minimised at E_ik = sqrt(w_inv_E / (N n_E w_energy v_i psi_ik)) (``power`` 1/2; the
    contrastive term is left out). ``power`` p != 1/2 uses (that)^(2p) rescaled to the same
    median. ``n_E`` = 1 zeroes the anisotropic moduli. Float64 like psi."""
    N = len(psi)
    v = (vol / vol.sum()).double()[:, None]
    E = torch.sqrt(w_inv_E / (N * n_E * w_energy * v * psi))
    p = float(power)
    if p != 0.5:
        med = E.median(0).values
        E = E ** (2 * p)
        E = E * med / E.median(0).values
    if n_E == 1:
        E[:, 1:] = 0.0
    return E
