"""Anisotropic Neo-Hookean strain energy density (paper eq. W_total), Torch, batched.

    W_total = mu/2 (tr C - 3) + lambda/2 (det F - 1)^2 + sum_k alpha_k/2 (a_k^T C a_k - 1)^2

with C = F^T F, mu = E_iso / (2(1+nu)), lambda = E_iso nu / ((1+nu)(1-2nu)),
alpha_k = E_k / (2(1+nu)) (:func:`gdcore.materials.lame` and
:func:`gdcore.materials.fibre_moduli`), a_k the (unit) anisotropy axes (rows of ``axes``;
world axes by default, a parameter so later work can learn them). Units: E in Pa gives W in
J/m^3; the fit passes E~ = E / E_scale so W is W / E_scale (dimensionless), which keeps the
loss weights of the appendix balanced.

Every term vanishes under a rotation F = R (tr C = 3, det F = 1, a^T C a = |a|^2 = 1).
The paper's form is not stress-free at F = I (dW/dF = mu I there) and goes *negative* under
small compressions (F = sI, s < 1: W ~ 3 mu (s - 1)), which an energy-minimising fit can
exploit by driving E up wherever the motion compresses. ``stable=True`` adds the linear
correction - mu (J - 1) (Smith et al. 2018 "stable Neo-Hookean", also used by Simplicits and
by this project's simulator, :mod:`gdgen.sim.kernels`): the rest state becomes stress-free and
a local minimum, and the value under rigid motion, stretch along an axis and shear is
unchanged in sign (shear keeps J = 1: identical). ``stable=False`` is the paper's formula.
"""
from __future__ import annotations

import torch

from gdcore.materials import fibre_moduli, lame


def det3(F: torch.Tensor) -> torch.Tensor:
    """det F (...) of (...,3,3) by the cofactor expansion (cheaper than LU for 3x3 batches)."""
    return (F[..., 0, 0] * (F[..., 1, 1] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 1])
            - F[..., 0, 1] * (F[..., 1, 0] * F[..., 2, 2] - F[..., 1, 2] * F[..., 2, 0])
            + F[..., 0, 2] * (F[..., 1, 0] * F[..., 2, 1] - F[..., 1, 1] * F[..., 2, 0]))


def energy_terms(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor,
                 stable: bool = False) -> torch.Tensor:
    """Per-term densities (..., 5) = [mu/2 (trC-3) (- mu (J-1) if stable), lambda/2 (J-1)^2,
    alpha_1..3/2 (I4_k-1)^2].

    F (...,3,3); E (...,4) = [E_iso, E_1, E_2, E_3] broadcastable to F's batch shape;
    axes (3,3) rows a_k.
    """
    trC = (F**2).sum((-1, -2))  # tr F^T F
    J = det3(F)
    mu, lam = lame(E[..., 0], nu)
    alpha = fibre_moduli(E[..., 1:], nu)
    # I4_k = a_k^T C a_k = |F a_k|^2
    Fa = torch.einsum("...ij,kj->...ki", F, axes.to(F.dtype))
    I4 = (Fa**2).sum(-1)
    w_mu = 0.5 * mu * (trC - 3.0)
    if stable:
        w_mu = w_mu - mu * (J - 1.0)
    iso = torch.stack([w_mu, 0.5 * lam * (J - 1.0) ** 2], -1)
    aniso = 0.5 * alpha * (I4 - 1.0) ** 2
    return torch.cat([iso, aniso], -1)


def energy_density(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor,
                   stable: bool = False) -> torch.Tensor:
    """W_total (...) for F (...,3,3), E (...,4)."""
    return energy_terms(F, E, nu, axes, stable).sum(-1)


def piola(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor,
          stable: bool = False) -> torch.Tensor:
    """Analytic first Piola-Kirchhoff stress P = dW_total/dF (...,3,3):

    P = mu F + (lambda (J-1) - s mu) J F^{-T} + sum_k 2 alpha_k (a_k^T C a_k - 1) F a_k a_k^T
    (s = 1 if stable else 0)

    (d tr C / dF = 2F, d det F / dF = J F^{-T}, d (a^T C a) / dF = 2 F a a^T).
    """
    mu, lam = lame(E[..., 0], nu)
    alpha = fibre_moduli(E[..., 1:], nu)
    J = torch.linalg.det(F)
    FinvT = torch.linalg.inv(F).transpose(-1, -2)
    a = axes.to(F.dtype)
    Fa = torch.einsum("...ij,kj->...ki", F, a)  # (...,3k,3i)
    I4 = (Fa**2).sum(-1)
    coef = 2 * alpha * (I4 - 1.0)  # (...,3)
    dpsi = lam * (J - 1.0) - (mu if stable else 0.0)
    P = mu[..., None, None] * F + (dpsi * J)[..., None, None] * FinvT
    P = P + torch.einsum("...k,...ki,kj->...ij", coef, Fa, a)
    return P
