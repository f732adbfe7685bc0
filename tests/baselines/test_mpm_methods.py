"""PhysGaussian / DiffMPM baselines: autodiff gradient check and end-to-end method contract."""
import math

import numpy as np
import pytest

from baselines.mpm.common import estimate_deformation, model_for_scene
from baselines.mpm.config import DiffMPMConfig, PhysGaussianConfig, resolve_config
from baselines.mpm.diffmpm import DiffMPMMethod, DiffMPMObjective
from baselines.mpm.mls_mpm import MPMControl
from baselines.mpm.physgaussian import PhysGaussianMethod
from gdcore.methods import check_rollout, get_method
from scenes.scene import Floor, Gaussians, Segment, make_scene


def cube(n, side, lo):
    a = np.linspace(0, side, n)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3) + np.asarray(lo, float)


@pytest.mark.parametrize("model", ["fixed_corotated", "neo_hookean"])
def test_autodiff_gradient_matches_central_differences(model):
    """dL/dlogE and dL/dnu of the differentiable rollout (Taichi reverse mode through 10
    substeps incl. floor contact) vs central differences. FD truncation error is
    h^2 L'''/6: with h = 1e-4 in log E that is ~1e-8 relative; lambda(nu) has a pole at
    nu = 1/2, so L''' in nu is large and nu uses h = 1e-5 (h = 1e-4 is off by 2e-4 there);
    f64 round-off ~ 1e-16 L / h. rtol 1e-5 covers both with margin."""
    rng = np.random.default_rng(0)
    g = cube(4, 0.1, (0, 0, 0.02))
    sc = make_scene("c", "points", g, floor=Floor(0.0, 0.5))
    cfg = resolve_config(DiffMPMConfig, {"mpm": {"n_grid": 16, "max_substeps": 10, "model": model}})
    m = model_for_scene(sc, cfg.mpm, None)
    times = np.arange(6) / 60
    targets = np.stack([g + 0.01 * rng.normal(size=g.shape)] * 6)
    obj = DiffMPMObjective(m, cfg, targets, times, MPMControl(np.array([0, 0, -9.81])), range(1, 6),
                           np.arange(len(g)), sc.bbox_diag, 1.0)
    lE, nu, h = math.log(2e3), 0.3, 1e-4
    L, dlE, dnu = obj.evaluate(lE, nu)
    fd_E = (obj.evaluate(lE + h, nu, False)[0] - obj.evaluate(lE - h, nu, False)[0]) / (2 * h)
    hn = 1e-5
    fd_nu = (obj.evaluate(lE, nu + hn, False)[0] - obj.evaluate(lE, nu - hn, False)[0]) / (2 * hn)
    assert abs(fd_E) > 1e-6 * L  # the loss does depend on E here (contact with the floor)
    assert dlE == pytest.approx(fd_E, rel=1e-5)
    assert dnu == pytest.approx(fd_nu, rel=1e-5, abs=1e-9 * L)


def test_checkpointed_backward_matches_whole_window_tape():
    """The default fit keeps the particle state at the frames only and recomputes each frame's
    substeps in the backward pass; the forward is the same arithmetic (bit for bit) and the
    gradient equals the one through a tape of every substep up to the order of the backward
    kernels' atomic sums (f64 round-off, rtol 1e-9). Frames of different lengths and the
    floor contact are exercised; the memory is the slots of one frame plus the checkpoints."""
    rng = np.random.default_rng(3)
    g = cube(4, 0.1, (0, 0, 0.02))
    sc = make_scene("c", "points", g, floor=Floor(0.0, 0.5))
    times = np.array([0.0, 1 / 60, 2 / 60, 3.5 / 60, 4 / 60, 5 / 60])
    targets = np.stack([g + 0.01 * rng.normal(size=g.shape)] * 6)
    out = {}
    for ck in (True, False):
        cfg = resolve_config(DiffMPMConfig, {"checkpoint_frames": ck, "mpm": {"n_grid": 16, "max_substeps": 10}})
        m = model_for_scene(sc, cfg.mpm, None)
        obj = DiffMPMObjective(m, cfg, targets, times, MPMControl(np.array([0, 0, -9.81])), [1, 3, 5],
                               np.arange(len(g)), sc.bbox_diag, 1.0)
        X, slots, _ = obj.forward(2e3, 0.3)
        out[ck] = (X[slots], obj.evaluate(math.log(2e3), 0.3), obj.memory_bytes(), obj.n_sub)
    np.testing.assert_array_equal(out[True][0], out[False][0])
    (L1, dE1, dnu1), (L0, dE0, dnu0) = out[True][1], out[False][1]
    assert L1 == L0 and abs(dE0) > 0 and abs(dnu0) > 0
    assert dE1 == pytest.approx(dE0, rel=1e-9) and dnu1 == pytest.approx(dnu0, rel=1e-9)
    n_sub, N = out[True][3], len(g)
    assert out[True][2] == 384 * N * (n_sub + 1) + 192 * N * 6
    assert out[False][2] == 384 * N * (5 * n_sub + 1)


def test_deformation_estimate_recovers_affine_map():
    rng = np.random.default_rng(1)
    X = cube(5, 0.1, (0, 0, 0))
    A = np.eye(3) + 0.2 * rng.normal(size=(3, 3))
    F = estimate_deformation(X, X @ A.T + [0.1, 0.2, 0.3], k=12)
    np.testing.assert_allclose(F, np.broadcast_to(A, F.shape), atol=1e-4)  # reg 1e-6 bias only
    # a rope (1D neighbourhoods): rotation about z is recovered, no blow-up off-axis
    a = np.linspace(0, 1, 30)
    rope = np.stack([a, 0 * a, 0 * a], 1)
    c, s = math.cos(0.5), math.sin(0.5)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    Fr = estimate_deformation(rope, rope @ R.T, k=6)
    np.testing.assert_allclose(Fr[:, :, 0], np.broadcast_to(R[:, 0], (30, 3)), atol=1e-6)
    assert np.isfinite(Fr).all()


def toy_scene(gaussians=False, fixed=False, floor=True):
    """A falling soft cube simulated by our own MPM (E = 3e4 Pa) as the 'observation'."""
    g = cube(5, 0.1, (0, 0, 0.03))
    fx = g[:, 2] > 0.125 if fixed else None
    gs = None
    if gaussians:
        cov = np.tile(np.diag([1e-4, 2e-4, 3e-4]), (len(g), 1, 1))
        gs = Gaussians(g.copy(), cov, np.full(len(g), 0.9), np.full((len(g), 3), 0.5), np.sqrt(np.tile([1e-4, 2e-4, 3e-4], (len(g), 1))),
                       np.tile([1.0, 0, 0, 0], (len(g), 1)))
    fl = Floor(0.0, 0.5) if floor else None
    sc = make_scene("toy", "gaussians" if gaussians else "points", g, fixed=fx, floor=fl, gaussians=gs)
    t = np.arange(10) / 30
    grav = np.array([0, 0, -9.81])
    sc.observed = Segment(time=t, gravity=grav, points=np.stack([g] * 10))
    pg = PhysGaussianMethod()
    f = pg.fit(sc, {"preset": "quick", "E": 3e4})
    sc.observed = Segment(time=t, gravity=grav, points=pg.rollout(f, sc, "observed"))
    sc.future = Segment(time=(10 + np.arange(4)) / 30, gravity=grav, points=np.stack([g] * 4))
    mask = g[:, 0] > 0.05
    sc.novel = Segment(time=np.arange(5) / 30, gravity=np.array([0, 0, -3.0]), points=np.stack([g] * 5),
                       force=np.array([2.0, 0, 0]), force_mask=mask)
    return sc


@pytest.mark.parametrize("gaussians", [False, True])
def test_physgaussian_contract(gaussians):
    sc = toy_scene(gaussians=gaussians)
    m = get_method("physgaussian")
    f = m.fit(sc, {"preset": "quick"}, seed=0)
    assert "no material fitting (PhysGaussian uses a predefined material)" in f.info["skipped"]
    assert ("no covariance update (input is not splats)" in f.info["skipped"]) != gaussians
    for seg in ("observed", "future", "novel"):
        X = check_rollout(m.rollout(f, sc, seg), sc, seg)
        if seg != "future":
            np.testing.assert_allclose(X[0], sc.rest_points)  # frame 0 = rest
    # novel: force +x on half the points, weaker gravity -> net +x drift of the centroid
    Xn = m.rollout(f, sc, "novel")
    assert Xn[-1, :, 0].mean() > sc.rest_points[:, 0].mean()
    # future starts where the observation ended and keeps moving continuously
    Xf = m.rollout(f, sc, "future")
    step = np.abs(Xf[0] - sc.observed.points[-1]).max()
    assert step < 0.5 * sc.bbox_diag
    if gaussians:
        S = m.covariances(f, sc, "observed")
        assert S.shape == (sc.observed.n_frames, sc.n_points, 3, 3)
        np.testing.assert_allclose(S[0], sc.gaussians.covariances, atol=1e-15)  # F = I at rest
        np.testing.assert_allclose(S, np.swapaxes(S, -1, -2), atol=1e-15)
        assert (np.linalg.eigvalsh(S) > 0).all()


def test_physgaussian_no_floor_and_fixed():
    sc = toy_scene(fixed=True, floor=False)
    m = PhysGaussianMethod()
    f = m.fit(sc, {"preset": "quick"})
    assert "no floor contact (scene has no floor)" in f.info["skipped"]
    assert f.info["floor_z"] is None
    X = m.rollout(f, sc, "observed")
    np.testing.assert_array_equal(X[:, sc.fixed], np.broadcast_to(sc.rest_points[sc.fixed], X[:, sc.fixed].shape))


def test_diffmpm_fit_moves_towards_truth():
    """Observation made with E = 3e4 Pa; starting from 3e3 Pa the fit must lower the loss and move E up."""
    sc = toy_scene()
    m = DiffMPMMethod()
    f = m.fit(sc, {"preset": "quick", "iters": 4, "E_init": 3e3, "lr": 0.3, "fit_nu": False, "fit_frames": 10}, seed=0)
    h = [x for x in f.info["loss_history"] if np.isfinite(x)]
    assert f.info["final_loss"] < h[0]
    assert f.info["E_Pa"] > 3e3
    assert f.info["memory_per_step_bytes"] == 384 * sc.n_points
    X = check_rollout(m.rollout(f, sc, "observed"), sc, "observed")
    assert X.shape == sc.observed.points.shape
    assert f.info["budget_cut"] is None and f.info["iters_run"] == 4


def test_diffmpm_wall_time_cap_stops_the_fit_and_says_so():
    """max_fit_seconds bounds the Adam loop: with a cap below one iteration's time the fit runs
    exactly one iteration (at least one is always evaluated) and info["budget_cut"] names the cap."""
    sc = toy_scene()
    m = DiffMPMMethod()
    f = m.fit(sc, {"preset": "quick", "iters": 4, "max_fit_seconds": 1e-9, "fit_nu": False}, seed=0)
    assert f.info["iters_run"] == 1 and len(f.info["loss_history"]) == 1
    assert "max_fit_seconds" in f.info["budget_cut"] and "after 1 of 4" in f.info["budget_cut"]
    check_rollout(m.rollout(f, sc, "observed"), sc, "observed")


def test_config_rejects_unknown_keys():
    with pytest.raises(ValueError):
        resolve_config(PhysGaussianConfig, {"E_typo": 1.0})
    c = resolve_config(PhysGaussianConfig, {"preset": "quick", "mpm.n_grid": 20, "E": 5.0})
    assert c.mpm.n_grid == 20 and c.E == 5.0


def test_untracked_chamfer_loss_gradient():
    """Host-side Chamfer loss gradient used for untracked observations vs central differences
    (piecewise quadratic in x: exact up to round-off away from nearest-neighbour ties, h = 1e-7)."""
    rng = np.random.default_rng(5)
    N = 30
    targets = [rng.normal(size=(25, 3)) for _ in range(3)]
    obj = DiffMPMObjective(None, None, targets, np.arange(3) / 30, None, [1, 2], np.arange(N), 2.0, 0.0, tracked=False)
    X = rng.normal(size=(3, N, 3))
    L, G = obj._loss_grad_frames(X, [0, 1, 2])
    h = 1e-7
    for f, p, d in [(1, 0, 0), (1, 7, 2), (2, 11, 1), (2, 29, 0)]:
        Xp, Xm = X.copy(), X.copy()
        Xp[f, p, d] += h
        Xm[f, p, d] -= h
        fd = (obj._loss_grad_frames(Xp, [0, 1, 2])[0] - obj._loss_grad_frames(Xm, [0, 1, 2])[0]) / (2 * h)
        assert G[f][p, d] == pytest.approx(fd, rel=1e-5, abs=1e-9)
