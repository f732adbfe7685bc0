"""Anisotropic Neo-Hookean W_total (paper eq. W_total): invariances, signs, analytic stress."""
import numpy as np
import pytest
import torch

from gdcore.materials import lame
from gdgen.fit.energy import energy_density, energy_terms, piola
from gdgen.fit.handles import deform_with_F, quat_to_matrix

AXES = torch.eye(3, dtype=torch.float64)
D = torch.float64


def _rand_E(n, rng):
    return torch.as_tensor(rng.uniform(0.1, 10.0, (n, 4)))


def _rand_rot(n, rng):
    return quat_to_matrix(torch.as_tensor(rng.normal(size=(n, 4))))


def test_zero_under_rigid_motion_of_the_body():
    """T_0 rigid (random rotation + translation), other handles identity, any weights and E:
    F = R_0 so tr C = 3, det F = 1, a^T C a = 1 and every term vanishes (to round-off)."""
    rng = np.random.default_rng(0)
    M, H, B = 64, 5, 6
    x = torch.as_tensor(rng.normal(size=(M, 3)))
    w = torch.cat([torch.ones(M, 1, dtype=D), torch.as_tensor(rng.normal(size=(M, H - 1)))], 1)
    gw = torch.cat([torch.zeros(M, 1, 3, dtype=D), torch.as_tensor(rng.normal(size=(M, H - 1, 3)))], 1)
    R = torch.eye(3, dtype=D).repeat(B, H, 1, 1)
    t = torch.zeros(B, H, 3, dtype=D)
    R[:, 0] = _rand_rot(B, rng)
    t[:, 0] = torch.as_tensor(rng.normal(size=(B, 3)))
    pos, F = deform_with_F(x, w, gw, R, t)
    # the body moves rigidly: phi(x) = R_0 x + t_0
    np.testing.assert_allclose(pos.numpy(), (torch.einsum("bij,mj->bmi", R[:, 0], x) + t[:, None, 0]).numpy(), atol=1e-12)
    E = _rand_E(M, rng) * 1e5  # Pa scale: zero is still zero
    W = energy_terms(F, E[None], 0.3, AXES)
    assert W.abs().max().item() < 1e-9 * 1e5  # round-off relative to E


def test_positive_under_stretch_and_shear():
    rng = np.random.default_rng(1)
    E = _rand_E(20, rng)
    for s in (1.01, 1.2, 2.0):
        F = torch.diag(torch.tensor([s, 1.0, 1.0], dtype=D)).expand(20, 3, 3)
        assert (energy_density(F, E, 0.3, AXES) > 0).all()
    for g in (0.01, 0.3, 1.0):
        F = torch.eye(3, dtype=D).clone()
        F[0, 1] = g  # simple shear: tr C = 3 + g^2, det F = 1
        W = energy_density(F.expand(20, 3, 3), E, 0.3, AXES)
        mu, _ = lame(E[:, 0], 0.3)
        # closed form: mu/2 g^2 + alpha_2/2 ((F a_2).(F a_2) - 1)^2 = mu/2 g^2 + alpha_2/2 g^4
        alpha2 = E[:, 2] / 2.6
        # tolerance: tr C - 3 cancels ~3 in double precision, relative error ~ eps / g^2
        np.testing.assert_allclose(W.numpy(), (0.5 * mu * g**2 + 0.5 * alpha2 * g**4).numpy(), rtol=1e-14 / g**2)
        assert (W > 0).all()


@pytest.mark.parametrize("k", [0, 1, 2])
def test_aniso_term_penalises_stretch_along_its_axis_only(k):
    """Stretch along a_k changes only the alpha_k term among the directional terms:
    a_m^T C a_m = 1 for m != k when F = I + (s-1) a_k a_k^T (orthonormal axes)."""
    rng = np.random.default_rng(2)
    Q = quat_to_matrix(torch.as_tensor(rng.normal(size=4)))  # rotated orthonormal axes (rows)
    axes = Q.T.contiguous()
    E = _rand_E(10, rng)
    a = axes[k]
    F = torch.eye(3, dtype=D) + 0.3 * torch.outer(a, a)
    terms = energy_terms(F.expand(10, 3, 3), E, 0.3, axes)
    others = [m for m in range(3) if m != k]
    assert terms[:, 2 + k].min() > 0
    assert terms[:, [2 + m for m in others]].abs().max() < 1e-14
    # closed form alpha_k/2 ((1.3)^2 - 1)^2
    np.testing.assert_allclose(terms[:, 2 + k].numpy(), (E[:, 1 + k] / 2.6 / 2 * (1.3**2 - 1) ** 2).numpy(), rtol=1e-12)


def test_analytic_piola_matches_autograd():
    rng = np.random.default_rng(3)
    F = torch.eye(3, dtype=D) + 0.3 * torch.as_tensor(rng.normal(size=(30, 3, 3)))
    F.requires_grad_(True)
    E = _rand_E(30, rng)
    axes = quat_to_matrix(torch.as_tensor(rng.normal(size=4)))
    W = energy_density(F, E, 0.35, axes).sum()
    (P_auto,) = torch.autograd.grad(W, F)
    P = piola(F.detach(), E, 0.35, axes)
    np.testing.assert_allclose(P.numpy(), P_auto.numpy(), rtol=1e-10, atol=1e-12)


def test_stable_variant_rigid_zero_and_rest_stress_free():
    """stable=True adds -mu (J-1): still 0 under rotations, and P(I) = mu I - mu I = 0
    (the paper's form has P(I) = mu I)."""
    rng = np.random.default_rng(5)
    E = _rand_E(16, rng)
    R = _rand_rot(16, rng)
    assert energy_density(R, E, 0.3, AXES, stable=True).abs().max().item() < 1e-12
    I = torch.eye(3, dtype=D).expand(16, 3, 3)
    assert piola(I, E, 0.3, AXES, stable=True).abs().max().item() < 1e-12
    mu, _ = lame(E[:, 0], 0.3)
    np.testing.assert_allclose(piola(I, E, 0.3, AXES).numpy(), (mu[:, None, None] * I).numpy(), rtol=1e-14)
    F = (torch.eye(3, dtype=D) + 0.3 * torch.as_tensor(rng.normal(size=(16, 3, 3)))).requires_grad_(True)
    (P_auto,) = torch.autograd.grad(energy_density(F, E, 0.3, AXES, stable=True).sum(), F)
    np.testing.assert_allclose(piola(F.detach(), E, 0.3, AXES, stable=True).numpy(), P_auto.numpy(), rtol=1e-10, atol=1e-12)
