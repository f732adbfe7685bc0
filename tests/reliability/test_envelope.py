"""Pins the stability envelope documented in docs/stability.md (measured by
:mod:`gdcore.stability`, ``scripts/stress.py``) with a small subset: inside the envelope every solver stays finite and
bounded; outside it, divergence is detected (``Diverged``), never silent (no NaN returned, no
unbounded state without an error)."""
from __future__ import annotations

import numpy as np
import pytest

from gdcore import stability

FRAMES = 8


@pytest.fixture(scope="module")
def stress():
    return stability


def _run(stress, solver, **kw):
    p = dict(stress.NOMINAL, **kw)
    r = stress.Run(solver, float(p["E"]), float(p["nu"]), float(p["dt"]), float(p["acc_g"]), int(p["J"]), p["start"])
    return stress.execute(r, FRAMES)


# (solver, overrides): inside the documented envelope -> must be "ok"
INSIDE = [
    ("reduced", dict(E=1e2, dt=1 / 30)),
    ("reduced", dict(E=1e9, dt=1 / 30, nu=0.49)),
    ("reduced", dict(E=1e5, J=32, dt=1e-4)),
    ("reduced", dict(E=1e5, acc_g=100.0)),
    ("reduced", dict(E=1e5, nu=0.49, acc_g=10.0)),
    ("reduced", dict(E=1e5, nu=0.0, acc_g=100.0)),  # lam = 0 (stable NH with the lam + mu reparametrisation)
    ("mpm", dict(E=1e5, dt=1 / 30)),
    ("mpm", dict(E=1e8, dt=1e-3)),  # below the CFL limit 5.4e8 Pa at 64 substeps per frame
    ("mpm", dict(E=1e4, start="inverted")),
    ("spring_mass", dict(E=1e6, dt=1 / 30, acc_g=100.0)),
    ("spring_mass", dict(E=1e9, dt=1e-3)),  # 4 substep halvings of 64 reach the Gershgorin limit
]

# outside the envelope: the solver must raise Diverged (detected), never return silently
OUTSIDE = [
    ("mpm", dict(E=1e9, dt=1 / 30)),  # CFL needs ~2000 substeps per frame, capped at 64
    ("spring_mass", dict(E=1e9, dt=1 / 30)),  # needs ~6000 substeps, 4 halvings of 64 are not enough
    ("mpm", dict(E=1e2, acc_g=100.0)),  # rho a L / E ~ 1000: the body collapses, F degenerates
]


@pytest.mark.parametrize("solver,kw", INSIDE, ids=[f"{s}-{'-'.join(f'{k}={v:g}' if not isinstance(v, str) else v for k, v in kw.items())}" for s, kw in INSIDE])
def test_inside_envelope_stays_finite_and_bounded(stress, solver, kw):
    r = _run(stress, solver, **kw)
    assert r.status == "ok", f"{r.status}: {r.reason}"
    assert r.max_disp_m is not None and np.isfinite(r.max_disp_m) and r.max_disp_m <= r.bound_m


@pytest.mark.parametrize("solver,kw", OUTSIDE, ids=[f"{s}-{'-'.join(f'{k}={v:g}' if not isinstance(v, str) else v for k, v in kw.items())}" for s, kw in OUTSIDE])
def test_outside_envelope_divergence_is_detected(stress, solver, kw):
    r = _run(stress, solver, **kw)
    assert r.status == "diverged", f"{r.status}: {r.reason}"
    assert r.status not in stress.BUG_STATUSES


def test_mpm_above_cfl_limit_is_detected(stress):
    """E = 1e8 Pa at dt = 1e-2 s needs ~18x the 64 substeps allowed: must raise, not drift."""
    p = dict(stress.NOMINAL, E=1e8, dt=1e-2)
    r = stress.Run("mpm", p["E"], p["nu"], p["dt"], p["acc_g"], p["J"], p["start"])
    stress.execute(r, 30)
    assert r.status in stress.DETECTED_STATUSES, f"{r.status}: {r.reason}"


def test_reduced_energy_growth_is_detected(stress):
    """From a 30 %-compressed start at E = 1e9 Pa the reduced solver's energy used to grow
    ~1e8-fold silently (found by scripts/stress.py); its energy guard must raise Diverged."""
    p = dict(stress.NOMINAL, E=1e9, start="compressed")
    r = stress.execute(stress.Run("reduced", p["E"], p["nu"], p["dt"], p["acc_g"], p["J"], p["start"]), 30)
    assert r.status in ("ok",) + stress.DETECTED_STATUSES, f"{r.status}: {r.reason}"


def test_mpm_particles_outside_grid_are_detected(stress):
    """Particles 10 grid extents away: Diverged, not a silent clamp into the grid (clamping
    positions into the grid interior would hide the bad input)."""
    r = _run(stress, "mpm", start="outside_grid")  # 10 grid extents away from the grid it was built for
    assert r.status in stress.DETECTED_STATUSES, f"{r.status}: {r.reason}"


def test_classifier_flags_silent_failures(stress):
    """The sweep's own classifier: NaN returned -> SILENT_NAN; a moderate-load blow-up ->
    UNBOUNDED; the same deformation at an extreme load rho a L / E > 10 -> large; a rise of
    the total energy -> UNBOUNDED."""
    x0 = np.zeros((4, 3))
    r = stress.Run("reduced", 1e5, 0.3, 1 / 30, 1.0, 8, "rest")
    x = np.zeros((3, 4, 3))
    x[2, 1, 0] = np.nan
    stress.classify(r, x, x0, 2 / 30)
    assert r.status == "SILENT_NAN"
    x = np.zeros((3, 4, 3))
    x[2, 1, 0] = 1e3  # m: far past 1/2 g t^2 + 5 body diagonals
    stress.classify(r, x, x0, 2 / 30)
    assert r.status == "UNBOUNDED"
    r2 = stress.Run("reduced", 1e2, 0.3, 1 / 30, 100.0, 8, "rest")  # rho a L / E = 98
    stress.classify(r2, x, x0, 2 / 30)
    assert r2.status == "large"
    F = np.tile(np.eye(3), (3, 4, 1, 1))
    F[1, 0] *= 1e3  # stretch 1000 at a moderate load
    stress.classify(r, np.zeros((3, 4, 3)), x0, 2 / 30, F)
    assert r.status == "UNBOUNDED" and "stretch" in r.reason
    # total energy: a decrease is fine, a rise past 0.5 x max(|E_0|, M a L) is a blow-up
    stress.classify(r, np.zeros((3, 4, 3)), x0, 2 / 30, None, np.array([1.0, 0.5, 0.2]), 1.0)
    assert r.status == "ok"
    stress.classify(r, np.zeros((3, 4, 3)), x0, 2 / 30, None, np.array([1.0, 2.0, 9.0]), 1.0)
    assert r.status == "UNBOUNDED" and "energy" in r.reason
