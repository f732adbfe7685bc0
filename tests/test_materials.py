"""Lame parameters: one reference (gdcore.materials) and its twins equal to it.

mu = E / (2 (1 + nu)), lam = E nu / ((1 + nu) (1 - 2 nu)), alpha_k = E_k / (2 (1 + nu)).
"""
import numpy as np

from gdcore import materials

E = np.array([1e3, 1.5e4, 2.0e5, 7.3e9])
NU = np.array([0.0, 0.3, 0.45, 0.25])


def test_reference_closed_forms():
    mu, lam = materials.lame(E, NU)
    # nu = 0: no lateral coupling, lam = 0 and mu = E / 2
    assert lam[0] == 0.0 and mu[0] == E[0] / 2
    # the bulk modulus K = lam + 2 mu / 3 = E / (3 (1 - 2 nu))
    np.testing.assert_allclose(lam + 2 * mu / 3, E / (3 * (1 - 2 * NU)), rtol=1e-14)
    # E = mu (3 lam + 2 mu) / (lam + mu)
    np.testing.assert_allclose(mu * (3 * lam + 2 * mu) / (lam + mu), E, rtol=1e-14)
    np.testing.assert_allclose(materials.fibre_moduli(E, NU), mu, rtol=0)  # same relation as mu


def test_reduced_solver_lame_is_the_reference():
    from gdgen.sim.kernels import lame

    Ea = np.outer(E, [0.1, 0.2, 0.3])
    mu, lam, alpha = lame(E, Ea, 0.3)
    ref_mu, ref_lam = materials.lame(E, 0.3)
    np.testing.assert_array_equal(mu, ref_mu)
    np.testing.assert_array_equal(lam, ref_lam)
    np.testing.assert_array_equal(alpha, materials.fibre_moduli(Ea, 0.3))


def test_reference_on_torch_tensors():
    """The fit's Torch energy (gdgen.fit.energy) calls the reference on tensors: the values
    are the NumPy ones (the same IEEE operations) and autograd gives d mu / d E = 1 / (2 (1 + nu)),
    d lam / d E = nu / ((1 + nu) (1 - 2 nu)) (both linear in E)."""
    import torch

    for nu in (0.0, 0.3, 0.45):
        Et = torch.tensor(E, dtype=torch.float64, requires_grad=True)
        mu, lam = materials.lame(Et, nu)
        ref_mu, ref_lam = materials.lame(E, nu)
        np.testing.assert_array_equal(mu.detach().numpy(), ref_mu)
        np.testing.assert_array_equal(lam.detach().numpy(), ref_lam)
        (dmu,) = torch.autograd.grad(mu.sum(), Et)
        (dlam,) = torch.autograd.grad(lam.sum(), Et)
        np.testing.assert_allclose(dmu.numpy(), 1.0 / (2.0 * (1.0 + nu)), rtol=1e-15)
        np.testing.assert_allclose(dlam.numpy(), nu / ((1.0 + nu) * (1.0 - 2.0 * nu)), rtol=1e-15)
    mu, lam = materials.lame(torch.tensor(2.6, dtype=torch.float64), 0.3)
    assert abs(mu.item() - 1.0) < 1e-15  # E/(2(1+nu)) = 2.6/2.6
    assert abs(lam.item() - 2.6 * 0.3 / (1.3 * 0.4)) < 1e-15


def test_mpm_kernel_twin_matches_the_reference():
    from baselines.mpm import kernels as K
    from gdcore.runtime import ensure_init

    ti = ensure_init()
    nd = ti.types.ndarray(dtype=ti.f64, ndim=1)

    @ti.kernel
    def eval_lame(E_: nd, nu_: nd, mu_: nd, lam_: nd):
        for i in range(E_.shape[0]):
            m, l_ = K.lame(E_[i], nu_[i])
            mu_[i] = m
            lam_[i] = l_

    mu, lam = np.zeros(len(E)), np.zeros(len(E))
    eval_lame(E, NU, mu, lam)
    ref_mu, ref_lam = materials.lame(E, NU)
    np.testing.assert_allclose(mu, ref_mu, rtol=1e-14)
    np.testing.assert_allclose(lam, ref_lam, rtol=1e-14)
