"""Saved + loaded GDGen models reproduce predictions bit-for-bit; wrong scenes are refused."""
import numpy as np
import pytest
import torch

from gdgen.fit import FitConfig, fit_gdgen, load_model, save_model
from gdgen.fit.handles import handles_to_z
from scenes.scene import Segment, make_scene


def _small_scene(seed=0, n=120, T=6):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-0.05, 0.05, (n, 3))
    # a slow rigid rotation about z as the observation
    fr = []
    for k in range(T):
        th = 0.2 * k / (T - 1)
        c, s = np.cos(th), np.sin(th)
        fr.append(pts @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T)
    obs = Segment(time=np.arange(T) / 30.0, gravity=np.array([0, 0, -9.81]), points=np.stack(fr))
    return make_scene("io_test", "points", pts, observed=obs)


@pytest.fixture(scope="module")
def fitted():
    sc = _small_scene()
    cfg = FitConfig.preset("quick", steps_stage1=20, steps_stage2=12, wprev_every=5)
    return sc, fit_gdgen(sc, cfg, seed=3, progress=False)


def test_save_load_bit_for_bit(fitted, tmp_path):
    sc, res = fitted
    path = tmp_path / "m.pt"
    save_model(path, res, sc)
    back = load_model(path, sc)
    probe = np.random.default_rng(1).uniform(-0.06, 0.06, (50, 3))
    for pts in (sc.rest_points, probe):
        w1, g1 = res.eigenmodes(pts)
        w2, g2 = back.eigenmodes(pts)
        assert np.array_equal(w1, w2) and np.array_equal(g1, g2)
    assert np.array_equal(res.E, back.E)
    assert np.array_equal(res.handles_array, back.handles_array)
    assert np.array_equal(res.predict(res.handles[0]), back.predict(back.handles[0]))
    a, b = res.reduced_model(), back.reduced_model()
    for k in ("w", "grad_w", "E", "volume", "mass", "rest_points", "axes"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert back.config == res.config and back.kinematic_fit == res.kinematic_fit


def test_config_field_stored_under_its_earlier_name_loads(fitted, tmp_path):
    """A model file whose config names the global attention's key count n_global_anchors (the
    field's earlier name) loads, with that value in FitConfig.n_global_keys."""
    sc, res = fitted
    path = tmp_path / "m.pt"
    save_model(path, res, sc)
    d = torch.load(path, weights_only=True)
    d["config"]["n_global_anchors"] = d["config"].pop("n_global_keys")
    torch.save(d, path)
    back = load_model(path, sc)
    assert back.config == res.config and back.config.n_global_keys == res.config.n_global_keys
    assert np.array_equal(res.E, back.E)


def test_joint_anchors_survive_save_load(fitted, tmp_path):
    from dataclasses import replace

    sc, res = fitted
    J1 = res.field.n_handles + 1
    anchors = {"points": np.array([[0.0, 0.0, -0.05], [0.0, 0.0, 0.05]]), "w": np.full((2, J1), 0.5)}
    res2 = replace(res, joint_anchors=anchors)
    path = tmp_path / "a.pt"
    save_model(path, res2, sc)
    m = load_model(path, sc).reduced_model()
    for k in ("points", "w"):
        assert np.array_equal(m.joint_anchors[k], anchors[k]), k
    assert res.reduced_model().joint_anchors is None


def test_load_refuses_other_scene(fitted, tmp_path):
    sc, res = fitted
    path = tmp_path / "m.pt"
    save_model(path, res, sc)
    other = _small_scene(seed=5)
    with pytest.raises(ValueError, match="fingerprint"):
        load_model(path, other)


def test_reduced_model_contract(fitted):
    """ReducedModel shapes/units and that it reproduces the fit's own handle predictions."""
    sc, res = fitted
    rm = res.reduced_model()
    N, H = sc.n_points, res.n_handles
    assert rm.w.shape == (N, H) and rm.grad_w.shape == (N, H, 3) and rm.E.shape == (N, 4)
    assert np.all(rm.w[:, 0] == 1.0) and np.all(rm.grad_w[:, 0] == 0.0)
    assert np.all(rm.E[:, 0] > 0)
    assert res.handles_array.shape == (1, sc.observed.n_frames, H, 7)
    # frame 0 handles are the identity: rest shape exactly
    z = handles_to_z(res.handles[0])
    assert np.array_equal(rm.positions(z[0]), sc.rest_points)
    pred = res.predict(res.handles[0])
    for t in range(len(z)):
        np.testing.assert_allclose(rm.positions(z[t]), pred[t], rtol=0, atol=1e-12)


def test_save_load_keeps_the_dirichlet_gate(tmp_path):
    """A model fitted with the Dirichlet ramp gate saves its buffers and loads bit-for-bit."""
    sc = _small_scene()
    sc.fixed = sc.rest_points[:, 0] < -0.03
    cfg = FitConfig.preset("quick", steps_stage1=10, steps_stage2=5, wprev_every=5, dirichlet_gate=True,
                           dirichlet_ramp=1.5)
    res = fit_gdgen(sc, cfg, seed=0, progress=False)
    w, _ = res.eigenmodes(sc.rest_points)
    assert np.all(w[sc.fixed, 1:] == 0)
    save_model(tmp_path / "g.pt", res, sc)
    back = load_model(tmp_path / "g.pt", sc)
    probe = np.random.default_rng(2).uniform(-0.06, 0.06, (40, 3))
    for pts in (sc.rest_points, probe):
        assert all(np.array_equal(a, b) for a, b in zip(res.eigenmodes(pts), back.eigenmodes(pts)))
