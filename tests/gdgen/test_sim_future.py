"""The future rollout (gdgen.sim.future): start velocity, settled-scene equilibrium, blow-up guard."""
from dataclasses import replace

import numpy as np
import pytest

from gdcore.methods import Diverged, Fitted
from gdgen.method import ReducedMethodConfig, rollout_reduced
from gdgen.sim.future import FutureConfig, estimate_start, fitted_velocity, net_speed, rollout_future
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
from gdgen.sim.synthetic import lattice_box, smooth_model, synthetic_scene
from scenes.scene import Floor, Segment, make_scene

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

G = np.array([0.0, 0.0, -9.81])
DT = 1 / 30


def _cantilever():
    """A soft bar (0.2 m) clamped at its -x end: (model, fixed mask)."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 3, 3])
    model = smooth_model(X, v, 4, E=(3e4, 0, 0, 0))
    return model, X[:, 0] < X[:, 0].min() + 1e-9


def _box_on_floor():
    """A free box whose bottom layer sits 1 mm into a frictional floor: (model, floor)."""
    X, v = lattice_box([0.1, 0.1, 0.1], [3, 3, 3], centre=(0, 0, 0.049))
    return smooth_model(X, v, 2, E=(1e5, 0, 0, 0)), Floor(z=0.0, friction=0.5)


def _held_scene(model, fixed=None, floor=None, pose=None, n_obs=12, n_future=10, future_gravity=G):
    """A tracked scene that holds ``pose`` (N,3) m (default the rest shape) through its observed
    and future windows: a settled observation the model itself is not in equilibrium at."""
    x = model.rest_points if pose is None else pose
    obs = Segment(time=np.arange(n_obs) * DT, gravity=G, points=np.repeat(x[None], n_obs, 0))
    fut = Segment(time=(n_obs + np.arange(n_future)) * DT, gravity=np.asarray(future_gravity, float),
                  points=np.repeat(x[None], n_future, 0))
    return make_scene("held", "points", model.rest_points, mass=model.mass, volume=model.volume, fixed=fixed,
                      gravity=G, dt=DT, floor=floor, observed=obs, future=fut)


def _solver(model, scene, **cfg):
    return ReducedSolver(model, scene.dt, fixed=scene.fixed, floor=scene.floor, config=SolverConfig(**cfg))


def test_fitted_velocity_is_exact_for_constant_acceleration_and_averages_noise():
    rng = np.random.default_rng(0)
    k, dt = 8, DT
    Z0, V0, A = (rng.standard_normal((3, 400)) for _ in range(3))
    t = (np.arange(k) - (k - 1)) * dt
    Zs = Z0[None] + V0[None] * t[:, None, None] + 0.5 * A[None] * t[:, None, None] ** 2
    # backward Euler's state velocity is the backward difference (Z_T - Z_T-1) / dt; a quadratic
    # through the frames reproduces it exactly (to round-off of |Z| / dt)
    np.testing.assert_allclose(fitted_velocity(Zs, dt), (Zs[-1] - Zs[-2]) / dt, atol=1e-9 * np.abs(Zs).max() / dt)
    np.testing.assert_array_equal(fitted_velocity(Zs[-2:], dt), (Zs[-1] - Zs[-2]) / dt)
    # constant velocity with i.i.d. frame noise sigma: the estimate is linear in the frames,
    # V = w . Z with w the second row of (P^T P)^-1 P^T minus dt x its third (P = [1, t, t^2]),
    # so its error has std sigma |w|; the backward difference's is sigma sqrt(2) / dt
    sigma = 1e-4
    clean = Z0[None] + V0[None] * t[:, None, None]
    noisy = clean + sigma * rng.standard_normal(clean.shape)
    P = np.stack([np.ones(k), t, t * t], 1)
    W = np.linalg.pinv(P)
    w = W[1] - dt * W[2]
    err = fitted_velocity(noisy, dt) - V0
    std_pred = sigma * np.linalg.norm(w)
    # 1200 samples: the RMS of a normal sample is within 10 % of its std with probability > 1 - 1e-8
    assert abs(np.sqrt(np.mean(err**2)) / std_pred - 1) < 0.1
    assert std_pred < 0.5 * sigma * np.sqrt(2) / dt


def test_net_speed_of_a_uniform_translation_is_its_speed_and_blind_to_jitter_about_a_pose():
    X, _ = lattice_box([0.1, 0.1, 0.1], [3, 3, 3])
    m = np.full(len(X), 0.01)
    v = np.array([0.3, -0.4, 0.0])  # |v| = 0.5 m/s
    x = X[None] + np.arange(6)[:, None, None] * DT * v
    assert net_speed(x, m, DT) == pytest.approx(0.5, rel=1e-12)
    jitter = X[None] + 1e-3 * np.array([0, 1, -1, 1, -1, 0])[:, None, None] * np.ones(3)
    assert net_speed(jitter, m, DT) == 0.0


@pytest.mark.parametrize("case", ["cantilever", "floor"])
def test_settled_pose_is_an_exact_equilibrium_under_the_balance_load(case):
    if case == "cantilever":
        model, fixed = _cantilever()
        scene = _held_scene(model, fixed=fixed)
    else:
        model, floor = _box_on_floor()
        scene = _held_scene(model, floor=floor)
    solver = _solver(model, scene)
    control = solver.control(G)
    start = estimate_start(solver, scene, FutureConfig())
    assert start.settled and start.balance is not None
    np.testing.assert_array_equal(start.state.V, 0.0)
    # closed form: with F_bal = grad Pi(Z*), the static potential's gradient at Z* under the load
    # F_ext + F_bal is grad Pi(Z*) - F_bal = 0 in the free directions (to round-off of |F_ext|)
    Z = start.state.Z
    load = control.load + start.balance
    ctx = solver.make_context(Z, np.zeros_like(Z), load)
    _, g, _ = solver.step_energy(Z, ctx, order=1)
    g_free = g @ solver.basis
    weight = np.linalg.norm(control.load @ solver.basis)
    assert np.linalg.norm(g_free) <= 1e-10 * weight
    # and the model alone is not in equilibrium there: the balance is a real correction
    assert np.linalg.norm(start.balance @ solver.basis) > 1e-3 * weight
    res = rollout_future(solver, scene, scene.future.n_frames, control, FutureConfig())
    assert res.diverged is None and res.report["settled"]
    L = scene.bbox_diag
    # each backward-Euler step stops within tol x L (mass-weighted RMS) of its minimiser, which
    # is Z* itself: the held pose may drift by at most that per step
    drift = np.abs(res.points - scene.observed.points[-1][None]).max()
    assert drift <= solver.cfg.tol * L * scene.future.n_frames
    # without the balance the same model sags / settles away from the observed pose
    off = rollout_future(_solver(model, scene), scene, scene.future.n_frames, control,
                         replace(FutureConfig(), equilibrium=False))
    assert np.abs(off.points - scene.observed.points[-1][None]).max() > 100 * solver.cfg.tol * L


def test_future_load_change_acts_on_a_settled_pose():
    """The balance is taken under the future's own loading and cancels only the model's error at
    the settled pose: a stronger gravity in the future still moves the cantilever down."""
    model, fixed = _cantilever()
    scene = _held_scene(model, fixed=fixed, future_gravity=3 * G)
    solver = _solver(model, scene)
    same = rollout_future(solver, scene, 10, solver.control(G), FutureConfig())
    heavier = rollout_future(_solver(model, scene), scene, 10, solver.control(3 * G), FutureConfig())
    x_T = scene.observed.points[-1]
    tip = model.rest_points[:, 0] > model.rest_points[:, 0].max() - 1e-9
    assert np.abs(same.points - x_T[None]).max() <= solver.cfg.tol * scene.bbox_diag * 10
    assert (heavier.points[-1][tip, 2] - x_T[tip, 2]).max() < -1e-3 * scene.bbox_diag


def test_moving_scene_is_not_settled_and_continues_its_motion():
    """A cantilever released from rest, observed by the solver itself: the paper's start (projection
    + backward difference) is its exact state, so the continuation reproduces the future to the
    Newton tolerance; the default start is not taken for settled and stays close."""
    model, fixed = _cantilever()
    scene = synthetic_scene(model, fixed, n_obs=8, n_future=6)
    L = scene.bbox_diag
    x_f = scene.future.points
    hold_err = np.abs(x_f - scene.observed.points[-1][None]).max()
    ctl = lambda s: s.control(G)  # noqa: E731
    s = _solver(model, scene, n_cubature=10**9)
    paper = rollout_future(s, scene, scene.future.n_frames, ctl(s), FutureConfig.paper())
    assert np.abs(paper.points - x_f).max() <= 10 * s.cfg.tol * L * scene.future.n_frames
    s = _solver(model, scene, n_cubature=10**9)
    new = rollout_future(s, scene, scene.future.n_frames, ctl(s), FutureConfig())
    assert not new.report["settled"]
    assert np.abs(new.points - x_f).max() < 0.2 * hold_err


@pytest.mark.parametrize("how", ["diverged", "motion"])
def test_blowup_is_reported_and_held_or_raised_never_returned_silently(how):
    model, fixed = _cantilever()
    scene = _held_scene(model, fixed=None if how == "motion" else fixed, future_gravity=300 * G)
    # "diverged": a state bound the sagging bar leaves at once (the solver raises Diverged every
    # step, also with the retry's substeps); "motion": a free bar under 300 g falls 3 L in 0.06 s
    solver_cfg = SolverConfig(max_extent=1e-3) if how == "diverged" else SolverConfig()
    cfg = FutureConfig(settle_speed=0.0)  # no balance: the loads act
    fitted = Fitted("gdgen", {"model": model, "solver_cfg": solver_cfg, "future_cfg": solver_cfg, "future": cfg},
                    {"skipped": []})
    pts = rollout_reduced(fitted, scene, "future")
    rep = fitted.info["future_start"]
    assert "blowup" in rep
    if how == "diverged":
        assert "retry" in rep
    assert any("blow-up" in s for s in fitted.info["skipped"])
    np.testing.assert_allclose(pts, np.repeat(scene.observed.points[-1][None], scene.future.n_frames, 0),
                               atol=1e-12 * scene.bbox_diag)
    fitted.payload["future"] = replace(cfg, on_blowup="raise")
    with pytest.raises(Diverged, match="future rollout"):
        rollout_reduced(fitted, scene, "future")


@pytest.mark.parametrize("bad", [{"velocity_frames": 1}, {"settle_speed": -1.0}, {"on_blowup": "ignore"},
                                 {"retry_substeps": 0}, {"bogus": 1}])
def test_invalid_future_settings_are_rejected_by_name(bad):
    key = next(iter(bad))
    with pytest.raises(ValueError, match=key):
        ReducedMethodConfig.from_dict({"future": bad})


def test_continuation_calibration_over_several_starts_scores_the_mean_of_their_losses():
    """CalibConfig.future_starts: the continuation calibration starts rollouts at each fraction
    of the observed window and scores a candidate by the mean of their losses."""
    from gdgen.sim.calibrate import CalibConfig, calibrate_continuation, make_solver, observed_loss

    model, fixed = _cantilever()
    scene = synthetic_scene(replace(model, E=model.E * 3.0), fixed, n_obs=20, n_future=2, n_novel=2,
                            damping=0.3 * DT)
    calib = CalibConfig(n_grid=5, n_golden=2, future_starts=(0.5, 0.75))
    cfg = SolverConfig(n_cubature=10**9)
    cal = calibrate_continuation(model, scene, cfg, calib)
    assert cal["start_frame"] == (10, 15)
    solver = make_solver(model, scene, replace(cfg, n_cubature=calib.calib_cubature, max_iter=calib.calib_max_iter))
    solver.set_stiffness_scale(cal["stiffness_scale"])
    solver.set_damping(cal["damping"])
    losses = [observed_loss(solver, scene, start=st) for st in (10, 15)]
    assert np.isfinite(cal["loss"]) and losses[0] != losses[1]
    assert cal["loss"] == pytest.approx(np.mean(losses), rel=1e-9)
