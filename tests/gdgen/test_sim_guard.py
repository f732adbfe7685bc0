"""The rollout guard (gdgen.sim.guard) on the rollouts from rest: a diverged observed / novel
rollout is rerun with more substeps per frame, then held at rest, and says so."""
from dataclasses import replace

import numpy as np
import pytest

from gdcore.methods import Diverged, Fitted
from gdgen.method import ReducedMethodConfig, rollout_reduced
from gdgen.sim.calibrate import segment_rollout
from gdgen.sim.future import FutureConfig
from gdgen.sim.guard import GuardConfig
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
from gdgen.sim.synthetic import lattice_box, smooth_model, synthetic_scene

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

DT = 1 / 30
N_OBS = 20


def _cantilever():
    """A soft bar (0.2 m, E = 3e4 Pa) clamped at its -x end: (model, fixed mask)."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 3, 3])
    model = smooth_model(X, v, 4, E=(3e4, 0, 0, 0))
    return model, X[:, 0] < X[:, 0].min() + 1e-9


def _fitted(model, solver_cfg, guard=None):
    return Fitted("gdgen", {"model": model, "solver_cfg": solver_cfg, "future_cfg": solver_cfg,
                            "future": FutureConfig(), "guard": guard or GuardConfig()}, {"skipped": []})


def _plain(model, scene, cfg, segment="observed"):
    """The unguarded rollout of ``segment`` from rest (raises Diverged)."""
    seg = scene.segment(segment)
    s = ReducedSolver(model, scene.dt, fixed=scene.fixed, floor=scene.floor, config=cfg)
    return s, s.simulate(seg.n_frames, s.control(seg.gravity, seg.external_force(scene.n_points)))


def _whipped_bar():
    """The bar released from rest under 100 g: every step swings it far, and Newton capped at 10
    iterations ends each 1/30 s step short of the minimiser (the iterate gains energy, which the
    solver's energy guard reports), while a quarter step converges in ~6."""
    model, fixed = _cantilever()
    scene = synthetic_scene(model, fixed, gravity=(0.0, 0.0, -100.0), novel_gravity=(0.0, 0.0, -100.0),
                            n_obs=N_OBS, n_future=2, n_novel=N_OBS)
    return model, scene, SolverConfig(n_cubature=10**9, max_iter=10)


@pytest.mark.parametrize("segment", ["observed", "novel"])
def test_rollout_diverging_at_one_substep_is_rerun_with_four_and_reported(segment):
    model, scene, cfg = _whipped_bar()
    solver = ReducedSolver(model, DT, fixed=scene.fixed, config=cfg)
    with pytest.raises(Diverged, match="energy gain"):
        _plain(model, scene, cfg, segment)
    fitted = _fitted(model, cfg)
    pts = rollout_reduced(fitted, scene, segment)
    rep = fitted.info["guard"][segment]
    assert "substeps = 4" in rep["retry"] and "energy gain" in rep["retry_reason"]
    assert "blowup" not in rep
    assert any(s.startswith(f"{segment} rollout diverged") for s in fitted.info["skipped"])
    # the prediction is the rollout at h = dt / 4, every step of it converged ...
    _, at4 = _plain(model, scene, replace(cfg, substeps=4), segment)
    np.testing.assert_allclose(pts, at4.points, rtol=0, atol=1e-12 * solver.scale_len)
    assert fitted.info["newton"][segment]["converged_fraction"] == 1.0
    assert fitted.info["newton"][segment]["steps"] == 4 * (N_OBS - 1)
    # ... so it is backward Euler at h = dt / 4: within the Newton tolerance (tol L per step,
    # accumulated over the 4 (T - 1) steps) of the same rollout with a 10x larger iteration cap
    _, ref = _plain(model, scene, replace(cfg, substeps=4, max_iter=100), segment)
    assert np.abs(pts - ref.points).max() <= 10 * cfg.tol * solver.scale_len * 4 * N_OBS
    assert np.abs(pts - pts[0]).max() > 0.1 * solver.scale_len  # it moves: not the held rest pose


def test_rollout_that_still_diverges_is_held_at_rest_and_reported_or_raises():
    model, fixed = _cantilever()
    scene = synthetic_scene(model, fixed, n_obs=N_OBS, n_future=2, n_novel=2)
    # a state bound the sagging bar leaves in its first step, with any number of substeps
    cfg = SolverConfig(n_cubature=10**9, max_extent=1e-3)
    fitted = _fitted(model, cfg)
    pts = rollout_reduced(fitted, scene, "observed")
    rep = fitted.info["guard"]["observed"]
    assert "retry" in rep and "state left" in rep["blowup"]
    assert any("observed rollout held at its start pose" in s for s in fitted.info["skipped"])
    np.testing.assert_array_equal(pts, np.repeat(model.rest_points[None], N_OBS, 0))
    # no retry: held straight away
    fitted = _fitted(model, cfg, GuardConfig(retry_substeps=1))
    rollout_reduced(fitted, scene, "observed")
    assert "retry" not in fitted.info["guard"]["observed"] and "blowup" in fitted.info["guard"]["observed"]
    for guard in (GuardConfig(on_blowup="raise"), GuardConfig.paper()):
        with pytest.raises(Diverged, match="observed rollout: diverged after 1 of 20 frames: state left"):
            rollout_reduced(_fitted(model, cfg, guard), scene, "observed")


def test_rollout_that_does_not_diverge_is_the_plain_rollout():
    model, fixed = _cantilever()
    scene = synthetic_scene(model, fixed, n_obs=N_OBS, n_future=2, n_novel=2)
    cfg = SolverConfig(n_cubature=10**9)
    _, plain = _plain(model, scene, cfg)
    res = segment_rollout(model, scene, "observed", cfg, guard=GuardConfig(max_motion=3.0))
    np.testing.assert_array_equal(res.Z, plain.Z)
    np.testing.assert_array_equal(res.points, plain.points)
    assert set(res.report) == {"max_motion_rel"} and 0 < res.report["max_motion_rel"] < 3.0
    fitted = _fitted(model, cfg)
    rollout_reduced(fitted, scene, "observed")
    assert "guard" not in fitted.info


def test_max_motion_holds_a_rollout_from_rest_only_when_asked():
    """A free bar under 300 g falls 1/2 a t^2 = 4.6 m ~ 22 L in 0.6 s: with max_motion = 3 that
    is a blow-up (held at rest); the default (0) returns the fall."""
    model, _ = _cantilever()
    scene = synthetic_scene(model, None, gravity=(0.0, 0.0, -300.0), n_obs=N_OBS, n_future=2, n_novel=2)
    cfg = SolverConfig(n_cubature=10**9)
    L = scene.bbox_diag
    fall = segment_rollout(model, scene, "observed", cfg)
    # free fall from rest: every point drops g t^2 / 2 at frame t = (T - 1) dt (backward Euler
    # lags it by g dt t / 2, the first-order error of the scheme)
    t = (N_OBS - 1) * DT
    drop = model.rest_points[:, 2] - fall.points[-1][:, 2]
    assert np.all(drop > 0.5 * 300.0 * t * t) and np.all(drop < 0.5 * 300.0 * t * (t + 2 * DT))
    held = segment_rollout(model, scene, "observed", cfg, guard=GuardConfig(max_motion=3.0))
    assert "a point moved" in held.report["blowup"] and held.report["max_motion_rel"] > 3.0
    np.testing.assert_array_equal(held.points, np.repeat(model.rest_points[None], N_OBS, 0))
    assert np.abs(fall.points - model.rest_points[None]).max() > 3.0 * L


@pytest.mark.parametrize("bad", [{"retry_substeps": 0}, {"retry_substeps": 2.5}, {"max_motion": -1.0},
                                 {"on_blowup": "ignore"}, {"bogus": 1}])
def test_invalid_guard_settings_are_rejected_by_name(bad):
    key = next(iter(bad))
    with pytest.raises(ValueError, match=f"guard.*{key}"):
        ReducedMethodConfig.from_dict({"guard": bad})
