"""Material attention field: positivity, uniform init, ablation switches, and that stage 2
learns directional stiffness from the motion (soft along the stretched axis)."""
import numpy as np
import pytest
import torch

from gdgen.fit import FitConfig, fit_gdgen
from gdgen.fit.material_field import MaterialField, knn_indices
from scenes.scene import Segment, make_scene


@pytest.mark.parametrize("inputs,dim", [("full", 6 * 3 + 5), ("no_w", 4 * 3 + 5), ("no_g", 2 * 3 + 5),
                                        ("no_Wprev", 6 * 3), ("none", 6 * 3 + 5)])
def test_ablation_switches_and_uniform_init(inputs, dim):
    J, N = 3, 60
    torch.manual_seed(0)
    m = MaterialField(J, inputs, d=16, layers=2).double()
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.normal(size=(N, 3)))
    nbr = torch.as_tensor(knn_indices(x.numpy(), 8))
    feat = m.features(torch.randn(N, J, dtype=torch.float64), torch.randn(N, J, 3, dtype=torch.float64),
                      torch.rand(N, J, dtype=torch.float64), torch.randn(N, 5, dtype=torch.float64))
    E = m(x, feat, nbr, torch.arange(20))
    assert E.shape == (N, 4) and (E > 0).all()
    if inputs != "none":
        assert feat.shape == (N, dim)
    assert m.attention == (inputs != "none")
    # head init: exp(0.1 * small) ~ 1, i.e. uniform stiffness E~ = 1 (E = E_scale) at the start
    assert torch.allclose(E, torch.ones_like(E), atol=0.5)
    iso = MaterialField(J, inputs, d=16, layers=1, isotropic=True).double()(x, feat, nbr, torch.arange(20))
    assert (iso[:, 1:] == 0).all() and (iso[:, 0] > 0).all()


def test_stage2_learns_directional_stiffness():
    """A block stretched along x only: the x-axis strain a_1^T C a_1 - 1 is large, y/z ~ 0.
    Energy minimisation against the 1/E regulariser makes E_1 (x) the softest direction:
    at the optimum of alpha_k/2 (I4_k - 1)^2 + c / E_k, E_k ~ |I4_k - 1|^-1."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.1, -0.05, -0.05], [0.1, 0.05, 0.05], (400, 3))
    T = 8
    fr = np.stack([pts * [1 + 0.15 * k / (T - 1), 1, 1] for k in range(T)])
    sc = make_scene("stretch_x", "points", pts, observed=Segment(time=np.arange(T) / 30, gravity=np.zeros(3), points=fr))
    res = fit_gdgen(sc, FitConfig.preset("quick", steps_stage1=200, steps_stage2=100), seed=0, progress=False)
    E = np.median(res.E, 0)
    print(f"stretch-x: median E [iso, x, y, z] = {E}")
    assert E[1] < 0.2 * min(E[2], E[3])
    assert res.kinematic_fit["l2"] < 0.005


def test_closed_form_moduli_are_stationary_for_the_material_terms():
    """material_mode="closed_form": E_ik minimises w_energy v_i E_ik psi_ik + w_inv_E / (N n_E E_ik)
    per point, so d/dE_ik = w_energy v_i psi_ik - w_inv_E / (N n_E E_ik^2) = 0 wherever psi is
    above its floor. psi (iso, per unit E_iso) is recomputed here from the fitted handles through
    the simulator's NumPy energy (gdgen.sim.kernels), an independent path; only float32 training
    round-off separates the two (rtol 1e-3). The stretched axis x must come out softest."""
    from gdgen.fit.handles import handles_to_z
    from gdgen.sim.kernels import energy_density_numpy, lame
    from gdgen.sim.outputs import deformation_gradients
    from gdgen.sim.reduced_solver import handle_index

    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.1, -0.05, -0.05], [0.1, 0.05, 0.05], (300, 3))
    T = 8
    fr = np.stack([pts * [1 + 0.15 * k / (T - 1), 1, 1] for k in range(T)])
    sc = make_scene("stretch_x", "points", pts, observed=Segment(time=np.arange(T) / 30, gravity=np.zeros(3), points=fr))
    cfg = FitConfig.preset("quick", steps_stage1=150, steps_stage2=5, material_mode="closed_form")
    res = fit_gdgen(sc, cfg, seed=0, progress=False)
    assert res.material is None
    E = res.E / cfg.E_scale  # E~
    w, gw = res.eigenmodes(pts)
    Zs = np.stack([handle_index(z) for z in handles_to_z(res.handles[0][1:])])  # frames t >= 1
    F = deformation_gradients(Zs, pts, w, gw)
    mu, lam, al = lame(np.ones(len(pts)), np.zeros((len(pts), 3)), cfg.nu)
    psi = np.mean([energy_density_numpy(Ft, mu, lam, al, None, cfg.stable) for Ft in F], 0)
    v = sc.volume / sc.volume.sum()
    ok = psi > 1e-3 * psi.max()  # well above the 1e-4 floor
    grad = cfg.w_energy * v[ok] * psi[ok] - cfg.w_inv_E / (len(pts) * 4 * E[ok, 0] ** 2)
    np.testing.assert_allclose(grad, 0.0, atol=1e-3 * cfg.w_energy * np.max(v[ok] * psi[ok]))
    Em = np.median(E, 0)
    assert Em[1] < 0.2 * min(Em[2], Em[3])
