"""SpringGausMethod through the shared method interface (gdcore/methods.py)."""
import numpy as np
import pytest

from baselines.spring_mass import SpringGausMethod
from baselines.spring_mass.spring_gaus import build_system, make_config
from baselines.spring_mass.solver import SpringMassSolver
from gdcore.methods import Fitted, NotApplicable, get_method
from gdcore.metrics import chamfer, tracked_l2
from scenes.scene import Floor, Segment, make_scene

G = np.array([0.0, 0.0, -9.81])


def _beam_scene(n=300, T=12, T2=6, T3=8, seed=0, untracked=False):
    """A cantilever (one end fixed) sagging under gravity; reference motion from a finer,
    differently seeded spring network of the same solver (not the fitted one)."""
    rng = np.random.default_rng(seed)
    pts = rng.uniform([0, 0, 0.5], [0.4, 0.1, 0.6], size=(n, 3))
    fixed = pts[:, 0] < 0.05
    sc = make_scene("beam", "points", pts, fixed=fixed, density=500.0)
    s, b = build_system(sc, make_config({"n_nodes": 120}), seed=99)
    sol = SpringMassSolver(s, None, max_substeps=400)
    tk = np.full(s.n_nodes, sol.max_log_stiffness(sc.dt) - 6)
    tc = np.log(2 * 0.1 * np.sqrt(np.exp(tk) * np.median(s.mass)))
    X, _ = sol.simulate(tk, tc, s.rest, 0 * s.rest, G, 0 * s.rest, T + T2, sc.dt)
    P = b.points(pts, X, s.rest)
    P[:, fixed] = pts[fixed]
    mask = pts[:, 0] > 0.35
    force = np.array([0.0, 0.0, 2.0])
    Xn, _ = sol.simulate(tk, tc, s.rest, 0 * s.rest, G * 0.5, b.weights.T @ _force(n, mask, force), T3, sc.dt)
    Pn = b.points(pts, Xn, s.rest)
    t = np.arange(T + T2) * sc.dt
    if untracked:
        frames = [P[i][rng.choice(n, n // 2, replace=False)] for i in range(T)]
        sc.observed = Segment(t[:T], G, frames=frames)
    else:
        sc.observed = Segment(t[:T], G, points=P[:T])
    sc.future = Segment(t[T:], G, points=P[T:])
    sc.novel = Segment(np.arange(T3) * sc.dt, G * 0.5, points=Pn, force=force, force_mask=mask)
    return sc


def _force(n, mask, force):
    f = np.zeros((n, 3))
    f[mask] = force / mask.sum()
    return f


@pytest.fixture(scope="module")
def beam():
    return _beam_scene()


@pytest.fixture(scope="module")
def fitted(beam):
    return SpringGausMethod().fit(beam, {"preset": "quick"}, seed=0)


def test_registry_and_interface():
    m = get_method("spring_gaus")
    assert isinstance(m, SpringGausMethod) and m.name == "spring_gaus"


def test_quick_fit_and_rollouts(beam, fitted):
    m = SpringGausMethod()
    assert isinstance(fitted, Fitted) and fitted.method == "spring_gaus"
    info = fitted.info
    assert info["final_loss"] <= info["initial_loss"]
    assert info["n_pinned"] > 0 and "no floor contact (scene has no floor)" in info["skipped"]
    assert np.isfinite(info["stiffness_median"]) and info["stiffness_median"] > 0
    rest = beam.rest_points
    out = {}
    for seg in ("observed", "future", "novel"):
        r = m.rollout(fitted, beam, seg)
        assert r.shape == (beam.segment(seg).n_frames, beam.n_points, 3) and np.isfinite(r).all()
        np.testing.assert_array_equal(r[:, beam.fixed], np.broadcast_to(rest[beam.fixed], r[:, beam.fixed].shape))
        out[seg] = r
    np.testing.assert_allclose(out["observed"][0], rest, atol=1e-12)  # frame 0 = rest
    np.testing.assert_allclose(out["novel"][0], rest, atol=1e-12)
    # the fit explains the observed sag better than standing still
    obs = beam.observed.points
    still = np.broadcast_to(rest, obs.shape)
    assert tracked_l2(out["observed"], obs, beam.bbox_diag) < 0.5 * tracked_l2(still, obs, beam.bbox_diag)
    # the future continues from the observed end: its first frame is about one frame of
    # motion away from the ground truth, much closer than the rest state is
    fut = beam.future.points
    err0 = np.linalg.norm(out["future"][0] - fut[0], axis=1).mean()
    assert err0 < 0.2 * np.linalg.norm(fut[0] - rest, axis=1).mean()
    # the novel force (upwards on the tip, half gravity) changes the motion
    assert np.abs(out["novel"][-1] - out["observed"][len(out["novel"]) - 1]).max() > 1e-3


def test_seeded_and_deterministic(beam):
    m = SpringGausMethod()
    cfg = {"preset": "quick", "iters": 2, "grid_points": 2}
    a = m.fit(beam, cfg, seed=3)
    b = m.fit(beam, cfg, seed=3)
    c = m.fit(beam, cfg, seed=4)
    np.testing.assert_array_equal(a.payload.theta_k, b.payload.theta_k)
    np.testing.assert_array_equal(m.rollout(a, beam, "observed"), m.rollout(b, beam, "observed"))
    assert not np.array_equal(a.payload.skinning.node_idx, c.payload.skinning.node_idx)


def test_untracked_observations_use_chamfer():
    sc = _beam_scene(untracked=True)
    m = SpringGausMethod()
    f = m.fit(sc, {"preset": "quick"}, seed=0)
    assert f.info["loss"] == "chamfer"
    assert f.info["final_loss"] <= f.info["initial_loss"]
    r = m.rollout(f, sc, "future")  # starts from the model's own end state
    assert r.shape == (sc.future.n_frames, sc.n_points, 3) and np.isfinite(r).all()
    with pytest.raises(NotApplicable):
        m.fit(sc, {"preset": "quick", "loss": "l2"})


def test_floor_scene_and_errors(beam, fitted):
    m = SpringGausMethod()
    with pytest.raises(ValueError):
        make_config({"no_such_key": 1})
    with pytest.raises(ValueError):
        make_config({"preset": "huge"})
    no_obs = make_scene("x", "points", beam.rest_points)
    with pytest.raises(NotApplicable):
        m.fit(no_obs)
    other = _beam_scene(seed=1)
    with pytest.raises(ValueError):
        m.rollout(fitted, other, "observed")
    # a dropped block on a floor: the floor path is used and nothing falls through it
    rng = np.random.default_rng(2)
    pts = rng.uniform([0, 0, 0.02], [0.1, 0.1, 0.12], size=(200, 3))
    sc = make_scene("drop", "points", pts, floor=Floor(z=0.0, friction=0.5))
    T = 15
    t = np.arange(T) * sc.dt
    fall = pts[None] + 0.5 * G * (t[:, None, None] ** 2)
    fall[..., 2] = np.maximum(fall[..., 2], pts[None, :, 2] - 0.02)  # stopped by the floor
    sc.observed = Segment(t, G, points=fall)
    f = m.fit(sc, {"preset": "quick"}, seed=0)
    assert not any("floor" in s for s in f.info["skipped"])
    r = m.rollout(f, sc, "observed")
    assert np.isfinite(r).all()
    # nodes (the simulated bodies) never go below the plane, even long after landing
    p = f.payload
    X, _ = m._solver(p.system, sc, p.config).simulate_safe(p.theta_k, p.theta_c, p.system.rest, 0 * p.system.rest, G,
                                                           0 * p.system.rest, 40, sc.dt, sc.bbox_diag)
    assert X[..., 2].min() >= 0.0
    assert X[-1, :, 2].max() < 0.12 - 0.02  # it did fall


def test_recovers_known_stiffness():
    # system identification: observations made by the fitted model class itself (same
    # nodes/springs, uniform stiffness k_true, damping ratio 0.05) must be explained by a
    # stiffness close to k_true. The coarse search has 1 log-unit spacing and Adam refines it.
    rng = np.random.default_rng(7)
    pts = rng.uniform([0, 0, 0.5], [0.3, 0.06, 0.56], size=(200, 3))
    sc = make_scene("cantilever", "points", pts, fixed=pts[:, 0] < 0.04, density=400.0)
    cfg = {"preset": "quick", "grid_points": 15, "iters": 25, "lr": 0.1}
    s, b = build_system(sc, make_config(cfg), seed=0)
    sol = SpringMassSolver(s, None, max_substeps=make_config(cfg).max_substeps)
    th_true = sol.max_log_stiffness(sc.dt) - 4.0
    tk = np.full(s.n_nodes, th_true)
    tc = np.log(2 * 0.05 * np.sqrt(np.exp(tk) * np.median(s.mass)))
    T = 20
    X, _ = sol.simulate(tk, tc, s.rest, 0 * s.rest, G, 0 * s.rest, T, sc.dt)
    P = b.points(pts, X, s.rest)
    P[:, sc.fixed] = pts[sc.fixed]
    sc.observed = Segment(np.arange(T) * sc.dt, G, points=P)
    f = SpringGausMethod().fit(sc, cfg, seed=0)
    th_fit = np.log(f.info["stiffness_median"])
    assert abs(th_fit - th_true) < np.log(1.5)
    assert f.info["final_loss"] < 0.05 * max(f.info["grid_losses"])


def test_adjoint_and_taichi_autodiff_fits_agree(beam):
    # the fit's gradient path is interchangeable: Taichi autodiff of the substep kernel and the
    # hand-written adjoint give the same Adam trajectory (to round-off)
    cfg = {"preset": "quick", "iters": 3, "grid_points": 2, "n_nodes": 30}
    a = SpringGausMethod().fit(beam, {**cfg, "gradient": "adjoint"}, seed=0)
    b = SpringGausMethod().fit(beam, {**cfg, "gradient": "autodiff"}, seed=0)
    np.testing.assert_allclose(a.info["loss_history"], b.info["loss_history"], rtol=1e-9)
    np.testing.assert_allclose(a.payload.theta_k, b.payload.theta_k, rtol=1e-9, atol=1e-9)


def test_fitted_pickles_and_info_is_json(beam, fitted):
    # the comparison runner may cache fits and writes info into its results table
    import json
    import pickle

    f2 = pickle.loads(pickle.dumps(fitted))
    m = SpringGausMethod()
    np.testing.assert_array_equal(m.rollout(f2, beam, "future"), m.rollout(fitted, beam, "future"))
    json.dumps(fitted.info)


def test_wall_time_cap_stops_the_adam_loop_and_says_so(beam):
    """max_fit_seconds bounds the Adam loop (after the global stiffness search): a cap that has
    already passed when the loop starts runs no Adam iteration, and info["budget_cut"] says so;
    the fitted model (the search's best stiffness) still rolls out."""
    m = SpringGausMethod()
    f = m.fit(beam, {"preset": "quick", "max_fit_seconds": 1e-9}, seed=0)
    assert f.info["iters_run"] == 0 and f.info["loss_history"] == []
    assert "max_fit_seconds" in f.info["budget_cut"] and "after 0 of" in f.info["budget_cut"]
    assert np.isfinite(m.rollout(f, beam, "observed")).all()
