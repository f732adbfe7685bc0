"""gdgen.sim.calibrate.calibrate against a known answer.

The "observation" is simulated by the reduced solver itself from a hand-made model whose
moduli are multiplied by a known stiffness scale s* and damped with a known strain-rate damping
time gamma*; the calibration starts from the unscaled model and must find s* and gamma*.

Tolerances, from how :func:`calibrate` searches (default :class:`CalibConfig`):

* stiffness, sequential search (``joint=False``): a grid of n_grid = 9 values of log10 s,
  evenly spaced over +-3 decades around the reference scale s0 (spacing D = 6/8 = 0.75
  decades), then golden-section search inside the bracket [x_(i-1), x_(i+1)] (width 2D = 1.5
  decades) of the best grid point: the first of n_golden = 5 iterations places two interior
  points, each further one shrinks the bracket by r = (sqrt 5 - 1)/2, so the bracket that holds
  the minimiser (the loss is unimodal there) ends 2D r^(n_golden-1) = 0.219 decades wide, and
  the reported scale is one of its two interior points: |log10(s / s*)| <= 0.219.
* stiffness, joint search (``joint=True``): the reported s minimises the profile at the
  reported gamma by a bounded Brent search with tolerance joint_xtol on log10 s; Brent stops
  once the bracket holding the minimiser lies within 2 (joint_xtol / 3 + sqrt(eps) |log10 s|)
  of the returned point, under joint_xtol for |log10 s| < 1e4: |log10(s / s*)| <= joint_xtol.
* s* is placed between grid points (log10(s*/s0) = 0.4, 1.1, -0.6) so the refinement, not the
  grid, has to find it.
* damping: gamma is picked from the discrete candidates damping_grid x dt = {0, 0.03, 0.1, 0.3,
  1} dt, consecutive ones a factor >= 3 apart; gamma* is one of them, so recovering it means
  returning exactly that candidate.

The sequential search does not recover gamma in two cases (xfail(strict), with the measured
numbers): gamma is chosen after s, at the s of the undamped search, and whenever the
golden-section residual in s costs more loss than the damping term changes, a neighbouring
gamma compensates it. The observation itself is reproduced exactly by the calibration's scorer
at (s*, gamma*) (loss 0), so these are failures of the search, not of the model class; the joint
search recovers all five.
"""
from dataclasses import replace

import numpy as np
import pytest

from gdgen.sim.calibrate import CalibConfig, calibrate, make_solver, observed_loss, reference_scale
from gdgen.sim.reduced_solver import SolverConfig
from gdgen.sim.synthetic import lattice_box, smooth_model, synthetic_scene

DT = 1 / 30  # s, frame step of the observation
N_OBS = 20  # observed frames (0.63 s)
SOLVER = SolverConfig(n_cubature=10**9)  # every sample point is a cubature point (90 < calib_cubature)


def _cantilever():
    """A 0.4 x 0.08 x 0.08 m bar of 10 x 3 x 3 lattice points (1000 kg/m^3, E_iso = 1e5 Pa, nu
    0.3), 4 Gaussian-RBF handles, clamped over its first 0.04 m: it sags and swings under
    gravity (-z)."""
    pts, v = lattice_box([0.4, 0.08, 0.08], [10, 3, 3])
    model = smooth_model(pts, v, n_handles=4, seed=0, E=(1e5, 0.0, 0.0, 0.0))
    fixed = pts[:, 0] < -0.2 + 0.04 + 1e-9
    return model, fixed


def _observed(s_rel: float, gamma_dt: float):
    """(unscaled model, scene observed with s* = s0 10^s_rel and gamma* = gamma_dt x DT, s*, gamma*)."""
    model, fixed = _cantilever()
    # s0 (the centre of the calibration's grid) depends on mass, gravity and size only, the
    # same for every s*: read it off a two-frame scene of the same body
    s0 = reference_scale(model, synthetic_scene(model, fixed, dt=DT, n_obs=2, n_future=1, n_novel=1))
    s_star, gamma_star = s0 * 10.0**s_rel, gamma_dt * DT
    truth = replace(model, E=model.E * s_star)
    scene = synthetic_scene(truth, fixed, dt=DT, n_obs=N_OBS, n_future=1, n_novel=1, damping=gamma_star,
                            n_cubature=SOLVER.n_cubature)
    return model, scene, s_star, gamma_star


def _stiffness_tolerance(c: CalibConfig) -> float:
    """Width (decades) of the golden-section bracket after the search (module docstring)."""
    r = (np.sqrt(5.0) - 1.0) / 2.0
    spacing = 2.0 * c.decades / (c.n_grid - 1)
    return 2.0 * spacing * r ** (c.n_golden - 1)


def _sequential_xfail(reason):
    return pytest.mark.xfail(strict=True, reason="sequential search: " + reason)


CASES = [(0.4, 1.0), (1.1, 0.3), (1.1, 0.0), (0.4, 0.3), (-0.6, 0.0)]
SEQUENTIAL_FAILS = {
    (0.4, 0.3): ("damping not recovered: s is found at gamma = 0 with log10 error +0.038 (within the "
                 "0.219 bound), and at that s gamma = 0.1 dt scores 3.5e-3 < 0.3 dt (the truth scores 0 "
                 "at s*)"),
    (-0.6, 0.0): ("spurious damping: an undamped observation calibrates to gamma = 0.3 dt (loss 6.5e-3) "
                  "because s is off by -0.025 decades after the golden section"),
}


def _params():
    out = []
    for joint in (True, False):
        for s_rel, g in CASES:
            fails = not joint and (s_rel, g) in SEQUENTIAL_FAILS
            marks = [_sequential_xfail(SEQUENTIAL_FAILS[(s_rel, g)])] if fails else []
            out.append(pytest.param(s_rel, g, joint, marks=marks,
                                    id=f"{'joint' if joint else 'sequential'}-s0x10^{s_rel}-gamma{g}dt"))
    return out


@pytest.mark.parametrize("s_rel,gamma_dt,joint", _params())
def test_calibration_recovers_known_stiffness_and_damping(s_rel, gamma_dt, joint):
    model, scene, s_star, gamma_star = _observed(s_rel, gamma_dt)
    # the answer is in the model class: the calibration's own scorer reproduces the observation
    # at (s*, gamma*) (same solver, same inputs: the rollout is deterministic)
    solver = make_solver(model, scene, SOLVER)
    solver.set_stiffness_scale(s_star)
    solver.set_damping(gamma_star)
    assert observed_loss(solver, scene) <= 1e-12
    calib = CalibConfig(joint=joint)
    cal = calibrate(model, scene, SOLVER, calib)
    err = abs(np.log10(cal["stiffness_scale"] / s_star))
    bound = calib.joint_xtol if joint else _stiffness_tolerance(calib)
    print(f"s*/s0 = 10^{s_rel}, gamma* = {gamma_dt} dt, joint={joint}: log10 error {err:.5f} (bound {bound:.3g}), "
          f"gamma = {cal['damping'] / DT:.2f} dt, loss {cal['loss']:.2e}, {cal['evaluations']} rollouts")
    assert cal["fallback"] is None and cal["solver_overrides"] == {}
    assert np.isfinite(cal["loss"])
    assert err <= bound
    assert cal["damping"] == pytest.approx(gamma_star, abs=1e-12 * DT)


@pytest.mark.parametrize("joint_future", [False, True])
def test_continuation_refines_jointly_only_when_asked(joint_future):
    """calibrate_continuation runs the joint (s, gamma) profiles only with joint_future (its
    eight damping candidates make them costly); with it off the sequential search runs alone."""
    from gdgen.sim.calibrate import calibrate_continuation

    model, scene, s_star, gamma_star = _observed(0.4, 0.3)
    calib = CalibConfig(n_grid=5, n_golden=2, joint_future=joint_future)
    cal = calibrate_continuation(model, scene, SOLVER, calib)
    assert np.isfinite(cal["loss"])
    assert (cal["profiles"] > 0) is joint_future
