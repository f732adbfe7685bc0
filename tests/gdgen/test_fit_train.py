"""End-to-end GDGen fits on synthetic scenes made with make_scene (small budgets)."""
from collections import Counter

import numpy as np
import pytest

from gdgen.fit import FitConfig, fit_eigenmodes_geometry_only, fit_gdgen
from scenes.scene import Segment, make_scene


def _two_boxes(n_side=6):
    """Two 0.1 m boxes side by side along x with a 0.02 m gap; part 1 is x > 0."""
    g = np.linspace(0, 1, n_side)
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * 0.1
    a = cube - [0.11, 0, 0]
    b = cube + [0.01, 0, 0]
    return np.concatenate([a, b]), np.r_[np.zeros(len(a), int), np.ones(len(b), int)]


def _hinge_motion(pts, part, T=12, angle=0.8):
    """Part 0 still; part 1 rotates by up to ``angle`` rad about the y axis through the origin
    (the hinge at the boxes' bottom inner edge)."""
    frames = []
    for k in range(T):
        th = angle * k / (T - 1)
        c, s = np.cos(th), np.sin(th)
        Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        p = pts.copy()
        p[part == 1] = pts[part == 1] @ Ry.T
        frames.append(p)
    return np.stack(frames)


def _slide_motion(pts, part, T=12, dist=0.05):
    """Part 1 translates away along +x (a discontinuum motion)."""
    out = np.repeat(pts[None], T, 0)
    out[:, part == 1, 0] += dist * np.linspace(0, 1, T)[:, None]
    return out


def _seg(points, T):
    return Segment(time=np.arange(T) / 30.0, gravity=np.array([0.0, 0.0, -9.81]), points=points)


def part_agreement(w: np.ndarray, part: np.ndarray) -> float:
    """Fraction of points whose argmax learned handle maps (by majority) to their true part."""
    am = w[:, 1:].argmax(1)
    lab = {j: Counter(part[am == j]).most_common(1)[0][0] for j in np.unique(am)}
    return float(np.mean([lab[j] == p for j, p in zip(am, part)]))


def _cfg(**kw):
    return FitConfig.preset("quick", **{"steps_stage1": 300, "steps_stage2": 30, **kw})


def test_two_part_hinge_reconstruction_and_part_separation():
    pts, part = _two_boxes()
    T = 12
    sc = make_scene("hinge", "points", pts, part=part, observed=_seg(_hinge_motion(pts, part, T), T))
    res = fit_gdgen(sc, _cfg(), seed=0, progress=False)
    # a motionless prediction scores ~0.04 (mean displacement / bbox diagonal); the handle fit
    # must be an order of magnitude below it
    still = np.mean(np.linalg.norm(sc.observed.points - pts, axis=-1)) / sc.bbox_diag
    agree = part_agreement(res.eigenmodes(pts)[0], part)
    print(f"hinge: kinematic fit {res.kinematic_fit}, motionless l2 {still:.4f}, part agreement {agree:.3f}")
    assert res.kinematic_fit["l2"] < 0.1 * still
    assert agree >= 0.95
    rm = res.reduced_model()
    assert np.isfinite(rm.E).all() and (rm.E > 0).all()
    assert res.info["fit_time_s"] > 0 and "skipped" in res.info


def test_untracked_chamfer_reconstruction():
    """Untracked frames (shuffled random subsets, no correspondence) use the Chamfer recon."""
    pts, part = _two_boxes(5)
    T = 8
    tracked = _hinge_motion(pts, part, T)
    rng = np.random.default_rng(0)
    frames = [tracked[t][rng.permutation(len(pts))[: int(0.8 * len(pts))]] for t in range(T)]
    seg = Segment(time=np.arange(T) / 30.0, gravity=np.array([0.0, 0.0, -9.81]), frames=frames)
    sc = make_scene("hinge_untracked", "points", pts, part=part, observed=seg)
    res = fit_gdgen(sc, _cfg(steps_stage2=0), seed=1, progress=False)
    from gdcore.metrics import chamfer_sequence

    still = chamfer_sequence([pts] * T, frames, sc.bbox_diag)
    # the exact motion still scores > 0: the frames hold only 80% of the points
    floor = chamfer_sequence(list(tracked), frames, sc.bbox_diag)
    got = res.kinematic_fit["chamfer"]
    print(f"untracked: kinematic chamfer {got:.2e}, exact motion {floor:.2e}, motionless {still:.2e}")
    assert "l2" not in res.kinematic_fit
    assert got - floor < 0.2 * (still - floor)
    assert any("Chamfer" in s or "L2" in s for s in res.info["skipped"])


def test_multi_trajectory_voting_shares_w():
    """Two trajectories (hinge rotation, sliding apart) share one w; per-trajectory handles."""
    pts, part = _two_boxes(5)
    T = 10
    sc = make_scene("two_cube", "points", pts, part=part, observed=_seg(_hinge_motion(pts, part, T), T))
    extra = [_seg(_slide_motion(pts, part, T + 2), T + 2)]
    res = fit_gdgen(sc, _cfg(steps_stage1=500, steps_stage2=0), seed=2, progress=False, extra_observations=extra)
    assert len(res.handles) == 2 and res.handles[0].shape[0] == T and res.handles[1].shape[0] == T + 2
    for h, seg in zip(res.handles, [sc.observed] + extra):
        pred = res.predict(h)
        err = np.mean(np.linalg.norm(pred - seg.points, axis=-1)) / sc.bbox_diag
        still = np.mean(np.linalg.norm(seg.points - pts, axis=-1)) / sc.bbox_diag
        assert err < 0.15 * still, (err, still)
    agree = part_agreement(res.eigenmodes(pts)[0], part)
    print(f"multi-trajectory: part agreement {agree:.3f}")
    assert agree >= 0.95


def test_geometry_only_eigenmodes():
    """No trajectory: Simplicits-like energy + ortho, constant E, energy decreases."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [0.4, 0.05, 0.05], (300, 3))  # a bar
    sc = make_scene("bar", "points", pts)
    res = fit_eigenmodes_geometry_only(sc, FitConfig.preset("quick", steps_notraj=150), seed=0, progress=False)
    e = np.asarray(res.losses["energy"])
    o = np.asarray(res.losses["ortho"])
    assert e[-20:].mean() < 0.5 * e[0]
    assert o[-20:].mean() < o[:5].mean()  # energy is not bought by collapsing the columns
    w = res.eigenmodes(pts)[0][:, 1:]
    # final orthonormalisation: w^T w / N = I up to the float32 storage of the last layer
    np.testing.assert_allclose(w.T @ w / len(w), np.eye(w.shape[1]), atol=1e-4)
    rm = res.reduced_model()
    assert np.all(rm.E == rm.E[0]) and rm.E[0, 0] == res.config.E_scale
    assert res.config.mode == "no_trajectory" and res.handles == []
    # the dict form with mode="no_trajectory" routes to the same function
    res2 = fit_gdgen(sc, {"preset": "quick", "mode": "no_trajectory", "steps_notraj": 5}, seed=0, progress=False)
    assert res2.config.mode == "no_trajectory"


def test_seeded_fits_are_reproducible():
    pts, part = _two_boxes(4)
    T = 6
    sc = make_scene("hinge_small", "points", pts, part=part, observed=_seg(_hinge_motion(pts, part, T), T))
    cfg = FitConfig.preset("quick", steps_stage1=15, steps_stage2=10, wprev_every=5)
    a = fit_gdgen(sc, cfg, seed=7, progress=False)
    b = fit_gdgen(sc, cfg, seed=7, progress=False)
    assert np.array_equal(a.eigenmodes(pts)[0], b.eigenmodes(pts)[0]) and np.array_equal(a.E, b.E)


def test_bad_config_and_missing_observation_fallback():
    pts, _ = _two_boxes(3)
    sc = make_scene("no_obs", "points", pts)
    res = fit_gdgen(sc, {"preset": "quick", "steps_notraj": 3}, progress=False)  # no observation
    assert res.config.mode == "no_trajectory" and "no observed trajectory" in res.info["skipped"][0]
    with pytest.raises(ValueError, match="unknown FitConfig field"):
        FitConfig.coerce({"preset": "quick", "not_a_knob": 1})


def test_non_finite_loss_raises_diverged():
    """A NaN in the observation must stop the fit with Diverged, not return garbage."""
    from gdcore.methods import Diverged

    pts, part = _two_boxes(3)
    T = 4
    obs = _hinge_motion(pts, part, T)
    obs[2, 5, 0] = np.nan
    sc = make_scene("nan_obs", "points", pts, observed=_seg(obs, T))
    with pytest.raises(Diverged, match="stage 1"):
        fit_gdgen(sc, FitConfig.preset("quick", steps_stage1=5, steps_stage2=0), progress=False)


def test_fixed_point_term_localises_modes_away_from_fixed_points():
    """w_fixed penalises mean |w_1..J|^2 on the scene's fixed points: with it on, the learned
    modes' magnitude on the (still, fixed) part must drop relative to the moving part."""
    pts, part = _two_boxes(5)
    T = 8
    fixed = part == 0
    scene = make_scene("hinge_fixed", "points", pts, fixed=fixed, observed=_seg(_hinge_motion(pts, part, T), T))

    def ratio(wf):
        # without joint detection: the hinge would be found from the motion and its Dirichlet
        # gate makes the modes exactly 0 on the fixed part whatever w_fixed
        res = fit_gdgen(scene, {"preset": "quick", "w_fixed": wf, "joint_anchors": False}, seed=0, progress=False)
        w = res.eigenmodes(pts)[0][:, 1:]
        return np.abs(w[fixed]).mean() / np.abs(w[~fixed]).mean(), res.losses["fixed"]

    r_off, _ = ratio(0.0)
    r_on, hist = ratio(1e2)
    assert r_on < 0.5 * r_off, (r_on, r_off)
    assert float(hist[-1]) < float(hist[0])  # the term is optimised, not just reported
