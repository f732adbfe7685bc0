"""Material attention field E = f(x, w, g, W_prev; theta_E) in R^4_+ (paper eq. E).

Inputs per point (features are recomputed once per "epoch" and detached: the material net
reads the eigenmodes, it does not reshape them):

- x~ (3): rest position normalised to the rest bbox; the attention *query*;
- w (J): learned eigenmode weights; local variance of w over the K nearest neighbours (J);
- g (3J): least-squares gradient of w over the K = 20 nearest neighbours,
  g_i = argmin_g sum_{j in NN_K(i)} |(w_j - w_i) - g (x_j - x_i)|^2, and |g| per column (J);
- W_prev (5): per-term energy densities of the previous epoch, log-scaled (uniform at start).

These [w, var, g, |g|, W_prev] form the key/value. Each block combines a local attention over
the K nearest neighbours and a global attention over a fixed (seeded) subset of key points,
with the per-point query refined residually. A final linear layer + exp gives positive
E~ = E / E_scale (log-parameterised), initialised at 1 (uniform stiffness).

Ablations (appendix table): ``no_w`` drops w and its variance, ``no_g`` drops g and |g|,
``no_Wprev`` drops W_prev, ``none`` removes the attention (an MLP of x alone).
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as Fn

from gdcore.geometry import knn


def knn_indices(points: np.ndarray, k: int) -> np.ndarray:
    """(N,k) indices of the k nearest neighbours of each point, excluding itself (k capped at
    N - 1; :func:`gdcore.geometry.knn`)."""
    pts = np.asarray(points, float)
    k = min(k, len(pts) - 1)
    return knn(pts, pts, k + 1)[1][:, 1:]


def lsq_gradient_operator(points: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """L (N,3,K) with g_i = L_i (f_{idx_i} - f_i) the least-squares gradient of a field f.

    L_i = pinv(D_i), D_i (K,3) = x_{idx_i} - x_i; exact for linear fields when D_i has rank 3.
    Degenerate neighbourhoods (flat/line samples) get the minimum-norm solution.
    """
    pts = np.asarray(points, float)
    D = pts[idx] - pts[:, None]  # (N,K,3)
    return np.linalg.pinv(D)  # (N,3,K)


def lsq_gradient(f: torch.Tensor, idx: torch.Tensor, L: torch.Tensor) -> torch.Tensor:
    """g (N,C,3) of a field f (N,C) with the operator of :func:`lsq_gradient_operator`."""
    df = f[idx] - f[:, None]  # (N,K,C)
    return torch.einsum("nik,nkc->nci", L, df)


def local_variance(f: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Variance (N,C) of f over each point and its K neighbours."""
    nb = torch.cat([f[:, None], f[idx]], 1)
    return nb.var(1, unbiased=False)


class _AttnBlock(nn.Module):
    def __init__(self, d: int, d_feat: int):
        super().__init__()
        self.kv_local = nn.Linear(d_feat, 2 * d)
        self.kv_global = nn.Linear(d_feat, 2 * d)
        self.q_local = nn.Linear(d, d)
        self.q_global = nn.Linear(d, d)
        self.mlp = nn.Sequential(nn.Linear(3 * d, d), nn.ELU(), nn.Linear(d, d))
        self.d = d

    def forward(self, h, feat, nbr, key_ids):
        """h (B,d) queries of B points; feat (N,d_feat); nbr (B,K) neighbour ids; key_ids (S,)
        ids of the global attention's key points."""
        d = self.d
        kl, vl = self.kv_local(feat[nbr]).split(d, -1)  # (B,K,d)
        ql = self.q_local(h)
        a = torch.softmax((kl @ ql[:, :, None]).squeeze(-1) / math.sqrt(d), -1)
        loc = (a[..., None] * vl).sum(1)
        kg, vg = self.kv_global(feat[key_ids]).split(d, -1)  # (S,d)
        ag = torch.softmax(self.q_global(h) @ kg.T / math.sqrt(d), -1)
        glo = ag @ vg
        return h + self.mlp(torch.cat([h, loc, glo], -1))


class MaterialField(nn.Module):
    """f(x, w, g, W_prev) -> E~ (B,4) > 0 (column 0 isotropic, 1..3 directional)."""

    def __init__(self, n_handles: int, inputs: str = "full", d: int = 32, layers: int = 2,
                 isotropic: bool = False):
        super().__init__()
        if inputs not in ("full", "no_w", "no_g", "no_Wprev", "none"):
            raise ValueError(f"material_inputs must be full/no_w/no_g/no_Wprev/none, got '{inputs}'")
        self.arch = {"n_handles": int(n_handles), "inputs": inputs, "d": int(d), "layers": int(layers),
                     "isotropic": bool(isotropic)}
        J = n_handles
        self.use_w = inputs in ("full", "no_g", "no_Wprev")
        self.use_g = inputs in ("full", "no_w", "no_Wprev")
        self.use_W = inputs in ("full", "no_w", "no_g")
        self.attention = inputs != "none"
        self.d_feat = (2 * J if self.use_w else 0) + (4 * J if self.use_g else 0) + (5 if self.use_W else 0)
        self.embed = nn.Sequential(nn.Linear(3, d), nn.ELU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(_AttnBlock(d, self.d_feat) for _ in range(layers)) if self.attention else None
        self.head = nn.Sequential(nn.ELU(), nn.Linear(d, 1 if isotropic else 4))
        self.isotropic = isotropic
        with torch.no_grad():
            self.head[-1].weight.mul_(0.1)
            self.head[-1].bias.zero_()  # exp(0) = 1: uniform E~ at init

    def features(self, w: torch.Tensor, g: torch.Tensor, var: torch.Tensor, Wprev: torch.Tensor) -> torch.Tensor:
        """Key/value features (N,d_feat) from learned w (N,J), g (N,J,3) (normalised units),
        var (N,J), W_prev (N,5) (already log-scaled)."""
        parts = []
        if self.use_w:
            # w and var standardised so one scale fits every scene
            parts += [w, torch.sqrt(var + 1e-12)]
        if self.use_g:
            parts += [g.reshape(len(g), -1), g.norm(dim=-1)]
        if self.use_W:
            parts += [Wprev]
        if not parts:
            return torch.zeros(len(w), 0, dtype=w.dtype, device=w.device)
        return torch.cat(parts, -1)

    def forward(self, xn: torch.Tensor, feat: torch.Tensor, nbr: torch.Tensor, key_ids: torch.Tensor) -> torch.Tensor:
        """E~ (B,4) at B query points with normalised positions xn (B,3), neighbour ids
        nbr (B,K) into the N-point feature table feat (N,d_feat), ids key_ids (S,) of the
        global attention's key points."""
        h = self.embed(xn)
        if self.attention:
            for blk in self.blocks:
                h = blk(h, feat, nbr, key_ids)
        # log-parameterised: Adam steps change E multiplicatively, so E can spread over
        # decades (rigid vs soft regions) in a few hundred steps (softplus grows only linearly)
        out = torch.exp(self.head(h).clamp(-30.0, 30.0))
        if self.isotropic:
            out = torch.cat([out, torch.zeros_like(out).expand(-1, 3)], -1)
        return out
