"""Anisotropic Neo-Hookean strain energy density (paper eq. W_total), Torch, batched.

    W_total = mu/2 (tr C - 3) + lambda/2 (det F - 1)^2 + sum_k alpha_k/2 (a_k^T C a_k - 1)^2

with C = F^T F, mu = E_iso / (2(1+nu)), lambda = E_iso nu / ((1+nu)(1-2nu)),
alpha_k = E_k / (2(1+nu)), a_k the (unit) anisotropy axes (rows of ``axes``; world axes by
default, a parameter so later work can learn them). Units: E in Pa gives W in J/m^3; the fit
passes E~ = E / E_scale so W is W / E_scale (dimensionless), which keeps the loss weights of
the appendix balanced.

Every term vanishes under a rotation F = R (tr C = 3, det F = 1, a^T C a = |a|^2 = 1).
Note the paper's form is not stress-free at F = I (dW/dF = mu I there) and its isotropic
part can go negative under compression; it is used as written because the contrastive and
1/E terms only need its ordering between observed and perturbed motions.
"""
from __future__ import annotations

import torch


def lame(E_iso: torch.Tensor, nu: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(mu, lambda) in the units of E_iso."""
    return E_iso / (2 * (1 + nu)), E_iso * nu / ((1 + nu) * (1 - 2 * nu))


def energy_terms(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor) -> torch.Tensor:
    """Per-term densities (..., 5) = [mu/2 (trC-3), lambda/2 (J-1)^2, alpha_1..3/2 (I4_k-1)^2].

    F (...,3,3); E (...,4) = [E_iso, E_1, E_2, E_3] broadcastable to F's batch shape;
    axes (3,3) rows a_k.
    """
    C = F.transpose(-1, -2) @ F
    trC = C.diagonal(dim1=-2, dim2=-1).sum(-1)
    J = torch.linalg.det(F)
    mu, lam = lame(E[..., 0], nu)
    alpha = E[..., 1:] / (2 * (1 + nu))
    # I4_k = a_k^T C a_k = |F a_k|^2
    Fa = torch.einsum("...ij,kj->...ki", F, axes.to(F.dtype))
    I4 = (Fa**2).sum(-1)
    iso = torch.stack([0.5 * mu * (trC - 3.0), 0.5 * lam * (J - 1.0) ** 2], -1)
    aniso = 0.5 * alpha * (I4 - 1.0) ** 2
    return torch.cat([iso, aniso], -1)


def energy_density(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor) -> torch.Tensor:
    """W_total (...) for F (...,3,3), E (...,4)."""
    return energy_terms(F, E, nu, axes).sum(-1)


def piola(F: torch.Tensor, E: torch.Tensor, nu: float, axes: torch.Tensor) -> torch.Tensor:
    """Analytic first Piola-Kirchhoff stress P = dW_total/dF (...,3,3):

    P = mu F + lambda (J-1) J F^{-T} + sum_k 2 alpha_k (a_k^T C a_k - 1) F a_k a_k^T

    (d tr C / dF = 2F, d det F / dF = J F^{-T}, d (a^T C a) / dF = 2 F a a^T).
    """
    mu, lam = lame(E[..., 0], nu)
    alpha = E[..., 1:] / (2 * (1 + nu))
    J = torch.linalg.det(F)
    FinvT = torch.linalg.inv(F).transpose(-1, -2)
    a = axes.to(F.dtype)
    Fa = torch.einsum("...ij,kj->...ki", F, a)  # (...,3k,3i)
    I4 = (Fa**2).sum(-1)
    coef = 2 * alpha * (I4 - 1.0)  # (...,3)
    P = mu[..., None, None] * F + (lam * (J - 1.0) * J)[..., None, None] * FinvT
    P = P + torch.einsum("...k,...ki,kj->...ij", coef, Fa, a)
    return P
