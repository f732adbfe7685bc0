"""Elastic material parameters: the one place Young's modulus / Poisson ratio become Lame
parameters.

Plain arithmetic, so the same functions serve floats, NumPy arrays and Torch tensors
(broadcasting, autograd). The MPM kernels keep a Taichi twin (``baselines.mpm.kernels.lame``),
tested equal to :func:`lame`.
"""
from __future__ import annotations


def lame(E, nu):
    """(mu, lam) in the units of E (Pa): mu = E / (2 (1 + nu)), lam = E nu / ((1 + nu) (1 - 2 nu)).

    E: Young's modulus, any shape; nu: Poisson ratio in (-1, 0.5), broadcastable to E."""
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


def fibre_moduli(E_fibre, nu):
    """The anisotropic (fibre) stiffness alpha_k = E_k / (2 (1 + nu)) of the paper's energy term
    alpha_k / 2 (I4_k - 1)^2, in the units of E_fibre (Pa); any shape."""
    return E_fibre / (2.0 * (1.0 + nu))
