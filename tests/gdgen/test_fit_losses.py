"""The training losses (gdgen.fit.losses) against references and closed forms."""
import numpy as np
import pytest
import torch

from gdcore.metrics import chamfer
from gdgen.fit import FitConfig
from gdgen.fit.energy import energy_density
from gdgen.fit.handles import quat_to_matrix
from gdgen.fit.losses import (ContrastiveSchedule, ObservedFrames, chamfer_loss, closed_form_moduli, contrast_loss,
                              cubature_weights, inv_E_loss, mean_energy, recon_loss)
from scenes.scene import Segment


def test_chamfer_loss_matches_the_metric():
    """The differentiable Chamfer and gdcore.metrics.chamfer (KD-tree) share one convention."""
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(40, 3)), rng.normal(size=(55, 3))
    got = chamfer_loss(torch.as_tensor(a), torch.as_tensor(b)).item()
    assert got == pytest.approx(chamfer(a, b), rel=1e-12)


def test_recon_loss_mixes_tracked_l2_and_untracked_chamfer():
    """Mean over frames of D: squared L2 mean over points (tracked), Chamfer (untracked; all
    observed points are used when chamfer_points exceeds their count)."""
    rng = np.random.default_rng(1)
    N, T = 10, 3
    tracked = Segment(time=np.arange(T) / 30, gravity=np.zeros(3), points=rng.normal(size=(T, N, 3)))
    frames = [rng.normal(size=(7, 3)) for _ in range(T)]
    untracked = Segment(time=np.arange(T) / 30, gravity=np.zeros(3), frames=frames)
    obs = ObservedFrames([tracked, untracked], np.zeros(3), 1.0, N, torch.float64)
    assert obs.n == 2 * (T - 1) and list(obs.is_tracked) == [True, True, False, False]
    fr = torch.tensor([1, 2])  # tracked frame t = 2, untracked frame t = 1
    pid = torch.tensor([0, 3, 5, 9])
    pred = torch.as_tensor(rng.normal(size=(2, 4, 3)))
    got = recon_loss(pred, fr, pid, obs, torch.Generator().manual_seed(0), chamfer_points=100).item()
    l2 = np.mean(np.sum((pred[0].numpy() - tracked.points[2][pid.numpy()]) ** 2, -1))
    want = 0.5 * (l2 + chamfer(pred[1].numpy(), frames[1]))
    assert got == pytest.approx(want, rel=1e-12)


def test_contrastive_schedule_closed_form_and_noise():
    """alpha_e = 1 - gamma^(e/E): 1 - gamma at the last epoch, increasing; sigma = 0 gives
    T_neg = T_pos; otherwise eps has std sigma."""
    sch = ContrastiveSchedule.for_steps(gamma=0.1, sigma=0.0, steps=60, steps_per_epoch=25)
    assert sch.n_epochs == 3
    a = [sch.alpha(e) for e in (1, 2, 3)]
    assert a[-1] == pytest.approx(0.9, rel=1e-15) and a[0] < a[1] < a[2]
    assert a[0] == pytest.approx(1 - 0.1 ** (1 / 3), rel=1e-15)
    q = torch.nn.functional.normalize(torch.randn(4, 3, 4, dtype=torch.float64), dim=-1)
    t = torch.randn(4, 3, 3, dtype=torch.float64)
    R_neg, t_neg = sch.negatives(q, t, 3, torch.Generator().manual_seed(0))
    assert torch.equal(R_neg, quat_to_matrix(q)) and torch.equal(t_neg, t)
    noisy = ContrastiveSchedule(gamma=0.1, sigma=0.05, n_epochs=3)
    t0 = torch.zeros(20000, 3, dtype=torch.float64)
    _, t_neg = noisy.negatives(torch.ones(20000, 4, dtype=torch.float64), t0, 3, torch.Generator().manual_seed(1))
    # t_neg = alpha eps, std alpha sigma; sample std of 6e4 normals is within ~1 % (5 sigma)
    assert t_neg.std().item() == pytest.approx(0.9 * 0.05, rel=0.015)


def test_mean_energy_rigid_zero_and_uniform_stretch():
    """W(T) vanishes under rotations; under F = diag(l, 1, 1) at every point it is the energy
    density itself (the volume weights sum to 1), whatever the weights."""
    vol = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    vc = cubature_weights(vol)
    assert vc.sum().item() == pytest.approx(1.0, rel=1e-15)
    axes = torch.eye(3, dtype=torch.float64)
    E = torch.tensor([[1.0, 0.5, 0.2, 0.1]] * 3, dtype=torch.float64)
    R = quat_to_matrix(torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64))
    F_rot = R.expand(2, 3, 3, 3)
    assert abs(mean_energy(F_rot, E, vc, 0.3, axes, True).item()) < 1e-14
    F = torch.diag(torch.tensor([1.2, 1.0, 1.0], dtype=torch.float64)).expand(2, 3, 3, 3)
    want = energy_density(F[0, 0], E[0], 0.3, axes, True).item()
    assert mean_energy(F, E, vc, 0.3, axes, True).item() == pytest.approx(want, rel=1e-14)


def test_contrast_and_inverse_E_terms():
    W_neg = torch.tensor(0.25, dtype=torch.float64, requires_grad=True)
    W_pos = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    assert contrast_loss(W_neg, W_pos, "reciprocal", 0.0).item() == pytest.approx(4.0)
    r = contrast_loss(W_neg, W_pos, "ratio", 0.0)
    r.backward()
    assert r.item() == pytest.approx(2.0) and W_pos.grad is None  # W(T_pos) is held constant
    assert W_neg.grad.item() == pytest.approx(-0.5 / 0.25**2)
    assert contrast_loss(torch.tensor(-1.0), W_pos, "reciprocal", 1e-6).item() == pytest.approx(1e6)
    with pytest.raises(ValueError, match="contrast_form"):
        contrast_loss(W_neg, W_pos, "nope", 0.0)
    E = torch.tensor([[2.0, 4.0, 4.0, 4.0], [0.5, 1.0, 1.0, 1.0]], dtype=torch.float64)
    assert inv_E_loss(E, 1).item() == pytest.approx((0.5 + 2.0) / 2)
    assert inv_E_loss(E, 4).item() == pytest.approx((0.5 + 3 * 0.25 + 2.0 + 3 * 1.0) / 8)


def test_closed_form_moduli_is_the_minimiser():
    """d/dE_ik [w_energy v_i E_ik psi_ik + w_inv_E / (N n_E E_ik)] = 0 at the returned E (autograd)."""
    rng = np.random.default_rng(2)
    psi = torch.as_tensor(rng.uniform(0.1, 2.0, (6, 4)))
    vol = torch.as_tensor(rng.uniform(0.5, 1.5, 6))
    E = closed_form_moduli(psi, vol, w_energy=1.0, w_inv_E=1e2, n_E=4).requires_grad_(True)
    v = (vol / vol.sum())[:, None]
    loss = (1.0 * v * E * psi).sum() + (1e2 / (6 * 4 * E)).sum()
    (g,) = torch.autograd.grad(loss, E)
    assert g.abs().max().item() < 1e-12 * (v * psi).max().item()
    iso = closed_form_moduli(psi, vol, 1.0, 1e2, n_E=1)
    assert torch.all(iso[:, 1:] == 0) and torch.all(iso[:, 0] > 0)
    p = closed_form_moduli(psi, vol, 1.0, 1e2, n_E=4, power=1.0)  # rescaled to the same median
    assert torch.allclose(p.median(0).values, E.detach().median(0).values, rtol=1e-12)


@pytest.mark.parametrize("field,value", [("energy_trains_field", "everything"), ("contrast_form", "log")])
def test_config_rejects_unknown_loss_modes(field, value):
    with pytest.raises(ValueError, match=f"FitConfig.{field}"):
        FitConfig(**{field: value})
