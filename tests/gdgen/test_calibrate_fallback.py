"""gdgen.sim.calibrate.calibrate when every candidate of its search diverges.

Three ways to make every candidate diverge, each checked first with ``fallback=False``:

* the solver's extent guard (``SolverConfig.max_extent``: a state whose largest point
  displacement exceeds max_extent x the rest bbox diagonal L is a divergence) on a clamped bar
  released from rest under gravity. Its displacement over the window decreases with the
  stiffness scale s and with the damping gamma: the static sag of a linear-elastic clamped body
  under its weight is proportional to 1/E (released from rest it overshoots to about twice that;
  with Kelvin-Voigt damping it creeps towards it with time constant gamma, whatever s). With
  max_extent half the displacement of the stiffest candidate at the strongest damping the robust
  retry tries, (s0 10^decades, 30 dt), every candidate of the search and of the robust retry
  diverges, while candidates a decade stiffer move about 10x less and pass: the extended grid
  has to find them;
* inexact Newton steps (one iteration per step) on a cube dropped onto a floor: they gain
  energy until the guard calls it a divergence; the robust retry solves each step;
* a material field with one infinite modulus: the elastic energy is not finite at any s, so
  nothing completes a step and the last resort keeps a model (and says it diverges).
"""
from dataclasses import replace

import numpy as np
import pytest

from gdcore.methods import Diverged
from gdgen.method import ReducedMethodConfig, fit_reduced, rollout_reduced
from gdgen.sim.calibrate import FALLBACK_DAMPING, CalibConfig, calibrate, make_solver, reference_scale
from gdgen.sim.config import SolverConfig
from gdgen.sim.synthetic import lattice_box, smooth_model, synthetic_scene

DT = 1 / 30  # s
CALIB = CalibConfig(n_grid=5, decades=2.0, n_golden=2, damping_grid=(0.0, 0.1), calib_cubature=10**9,
                    fallback_decades=2.0)
SOLVER = SolverConfig(n_cubature=10**9)


@pytest.fixture(scope="module")
def bar():
    """A 0.2 x 0.04 x 0.04 m bar of 8 x 2 x 2 lattice points (1000 kg/m^3, E_iso 1e5 Pa), 3
    handles, clamped at x = -0.1 m, observed for 8 frames after release; the max_extent (x L)
    that makes every candidate of CALIB and of its robust retry diverge (module docstring); and
    the stiffest default candidate s_hi."""
    pts, v = lattice_box([0.2, 0.04, 0.04], [8, 2, 2])
    model = smooth_model(pts, v, n_handles=3, seed=0, E=(1e5, 0.0, 0.0, 0.0))
    fixed = pts[:, 0] < pts[:, 0].min() + 1e-9
    scene = synthetic_scene(model, fixed, dt=DT, n_obs=8, n_future=4, n_novel=2)
    s_hi = reference_scale(model, scene) * 10.0**CALIB.decades
    # the robust retry's solver at its strongest damping: the least displacement it scores
    robust = replace(SOLVER, substeps=SOLVER.substeps * CALIB.fallback_substeps,
                     damping=FALLBACK_DAMPING[-1] * DT)
    solver = make_solver(model, scene, robust)
    solver.set_stiffness_scale(s_hi)
    res = solver.simulate(scene.observed.n_frames, solver.control(scene.gravity))
    d_hi = float(np.abs(res.points - scene.rest_points[None]).max())
    assert d_hi > 0
    return model, scene, 0.5 * d_hi / scene.bbox_diag, s_hi


def test_every_default_candidate_diverges_without_fallback(bar):
    model, scene, extent, _ = bar
    with pytest.raises(Diverged, match="every stiffness candidate diverged"):
        calibrate(model, scene, replace(SOLVER, max_extent=extent), replace(CALIB, fallback=False))


def test_fallback_finds_a_stiffer_scale_that_completes_the_window(bar):
    model, scene, extent, s_hi = bar
    solver_cfg = replace(SOLVER, max_extent=extent)
    cal = calibrate(model, scene, solver_cfg, CALIB)
    print(cal["fallback"], cal["stiffness_scale"] / s_hi, cal["loss"], cal["evaluations"])
    assert "every candidate diverged" in cal["fallback"] and "grid extended" in cal["fallback"]
    assert np.isfinite(cal["loss"])
    assert cal["stiffness_scale"] > s_hi  # outside the default grid, on the stiff side
    assert cal["solver_overrides"] == {"substeps": SOLVER.substeps * CALIB.fallback_substeps}
    # the fitted (s, gamma) with the rollout settings the fallback names simulates the whole
    # observed window without diverging (simulate raises Diverged otherwise)
    cfg = replace(solver_cfg, stiffness_scale=cal["stiffness_scale"], damping=cal["damping"], **cal["solver_overrides"])
    solver = make_solver(model, scene, cfg)
    res = solver.simulate(scene.observed.n_frames, solver.control(scene.gravity))
    assert res.diverged is None and np.isfinite(res.points).all()
    assert np.abs(res.points - scene.rest_points[None]).max() <= extent * scene.bbox_diag


def test_last_resort_keeps_a_model_when_nothing_completes(bar):
    model, scene, _, _ = bar
    E = np.array(model.E, float)
    E[len(E) // 2] = np.inf  # one infinite modulus: W(F) is inf (NaN at rest: inf x 0) for every s
    broken = replace(model, E=E)
    with pytest.raises(Diverged):
        calibrate(broken, scene, SOLVER, replace(CALIB, fallback=False))
    cal = calibrate(broken, scene, SOLVER, CALIB)
    print(cal["fallback"])
    assert "no candidate completed the observed window" in cal["fallback"]
    assert not np.isfinite(cal["loss"])  # the kept model does not reproduce the window: said so
    assert cal["frames_finite"] == 1  # frame 0 (rest) only: every candidate fails its first step
    # every candidate equally bad: the tie goes to the grid centre s0
    assert cal["stiffness_scale"] == pytest.approx(cal["reference_scale"], rel=1e-8)


def test_fitted_model_reports_the_fallback_and_rolls_out(bar):
    model, scene, extent, s_hi = bar
    cfg = ReducedMethodConfig.from_dict({
        "solver": {"n_cubature": 10**9, "max_extent": extent},
        "calib": {"n_grid": CALIB.n_grid, "decades": CALIB.decades, "n_golden": CALIB.n_golden,
                  "damping_grid": CALIB.damping_grid, "calib_cubature": 10**9, "fallback_decades": 2.0}})
    fitted = fit_reduced("gdgen", scene, model, cfg, {}, seed=0)
    info = fitted.info
    assert "every candidate diverged" in info["calibration"]["fallback"]
    assert fitted.payload["solver_cfg"].substeps == CALIB.fallback_substeps
    assert info["stiffness_scale"] > s_hi
    pred = rollout_reduced(fitted, scene, "observed")
    assert pred.shape == scene.observed.points.shape and np.isfinite(pred).all()


@pytest.fixture(scope="module")
def drop():
    """A 0.1 m cube of 4^3 lattice points (1000 kg/m^3, E_iso 1e5 Pa, 4 handles) dropped 5 cm
    onto a floor (friction 0.5), observed for 12 frames of 1/15 s."""
    from scenes.scene import Floor

    pts, v = lattice_box([0.1, 0.1, 0.1], [4, 4, 4])
    model = smooth_model(pts, v, n_handles=4, seed=0, E=(1e5, 0.0, 0.0, 0.0))
    scene = synthetic_scene(model, None, dt=1 / 15, n_obs=12, n_future=2, n_novel=2,
                            floor=Floor(z=-0.05 - 0.05, friction=0.5))
    return model, scene


def test_robust_solver_fallback_on_inexact_newton_steps(drop):
    """One Newton iteration per step (calib_max_iter = 1) is not a backward-Euler solve: on the
    soft candidates (s0 10^-3 .. 10^-1), the floor contact makes it gain energy until the guard
    calls it a divergence. The robust retry solves each step (the solver's 30 iterations, 4
    substeps) and completes the window at the same stiffness grid."""
    model, scene = drop
    calib = CalibConfig(n_grid=3, decades=1.0, n_golden=1, damping_grid=(0.0,), calib_cubature=10**9,
                        calib_max_iter=1, joint=False)
    s_centre = reference_scale(model, scene) / 100.0
    with pytest.raises(Diverged):
        calibrate(model, scene, SOLVER, replace(calib, fallback=False), center_scale=s_centre)
    cal = calibrate(model, scene, SOLVER, calib, center_scale=s_centre)
    print(cal["fallback"], cal["grid_loss"], cal["loss"])
    assert "robust solver" in cal["fallback"] and "grid extended" not in cal["fallback"]
    assert np.isfinite(cal["loss"])
    assert s_centre / 10.0 ** 1.0001 <= cal["stiffness_scale"] <= s_centre * 10.0 ** 1.0001  # the default grid's range
    cfg = replace(SOLVER, stiffness_scale=cal["stiffness_scale"], damping=cal["damping"], **cal["solver_overrides"])
    solver = make_solver(model, scene, cfg)
    res = solver.simulate(scene.observed.n_frames, solver.control(scene.gravity))
    assert np.isfinite(res.points).all()


def test_calibrated_solver_config_applies_scale_damping_and_the_overrides():
    """The one place a calibration becomes rollout settings (fit_reduced and `gdgen simulate`):
    (s, gamma) from the calibration, its solver_overrides on top, those of the calibrations it
    ran on (``under``) first, so the later calibration's win; no overrides, no change."""
    from gdgen.method import calibrated_solver_config

    main = {"stiffness_scale": 2.0, "damping": 0.01, "solver_overrides": {"substeps": 4, "max_iter": 12}}
    cont = {"stiffness_scale": 3.0, "damping": 0.02, "solver_overrides": {"substeps": 8}}
    c = calibrated_solver_config(SOLVER, main)
    assert (c.stiffness_scale, c.damping, c.substeps, c.max_iter) == (2.0, 0.01, 4, 12)
    c = calibrated_solver_config(SOLVER, cont, main)
    assert (c.stiffness_scale, c.damping, c.substeps, c.max_iter) == (3.0, 0.02, 8, 12)
    c = calibrated_solver_config(SOLVER, {"stiffness_scale": 1.5, "damping": 0.0, "loss": float("nan")})
    assert c == replace(SOLVER, stiffness_scale=1.5, damping=0.0)
