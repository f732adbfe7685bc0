"""Simplicits baseline: geometry-only weights and the shared reduced solver."""
import numpy as np
import pytest

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

import gdgen.fit as fit_mod
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig, handle_index
from gdgen.sim.synthetic import lattice_box
from scenes.scene import make_scene


def _bar_scene(nx=20, n=4, h=0.01):
    # lattice x = 0, h, ..., (nx-1) h; cross-section n x n points of spacing h
    X, v = lattice_box([nx * h, n * h, n * h], [nx, n, n])
    X[:, 0] -= X[:, 0].min()
    return make_scene("bar", "points", X, volume=np.full(len(X), h**3), density=1000.0), h


def _mean_random_energy(model, rng, n_samples=16, sigma=0.05):
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(n_cubature=10**6, stable=False))
    L = float(np.linalg.norm(model.rest_points.max(0) - model.rest_points.min(0)))
    es = []
    for _ in range(n_samples):
        z = np.zeros((model.n_handles, 3, 4))
        z[1:, :, :3] = sigma * rng.standard_normal((model.n_handles - 1, 3, 3))
        z[1:, :, 3] = sigma * L * rng.standard_normal((model.n_handles - 1, 3))
        es.append(s.elastic(handle_index(z), order=0)[0])
    return float(np.mean(es))


def test_trained_weights_reduce_energy_of_random_transforms():
    scene, _ = _bar_scene(nx=12, n=3)
    base = {"preset": "quick", "isotropic": True}
    untrained = fit_mod.fit_eigenmodes_geometry_only(scene, dict(base, steps_notraj=0), seed=0, progress=False)
    trained = fit_mod.fit_eigenmodes_geometry_only(scene, dict(base, steps_notraj=150), seed=0, progress=False)
    e0 = _mean_random_energy(untrained.reduced_model(), np.random.default_rng(0))
    e1 = _mean_random_energy(trained.reduced_model(), np.random.default_rng(0))
    print(f"mean energy of random transforms: untrained {e0:.4g} J, trained {e1:.4g} J")
    assert e1 < 0.8 * e0, (e0, e1)


def test_stretched_bar_static_elongation_matches_closed_form():
    nx, n = 20, 4
    scene, h = _bar_scene(nx, n)
    res = fit_mod.fit_eigenmodes_geometry_only(scene, {"preset": "quick", "isotropic": True}, seed=0,
                                               progress=False)
    model = res.reduced_model()
    E, F_tot = 1e6, 1.6
    model.E = np.tile([E, 0.0, 0.0, 0.0], (scene.n_points, 1))
    model.nu = 0.0  # uniaxial stress without clamped-end Poisson effects
    X = scene.rest_points
    fixed = X[:, 0] < 1e-9
    end = X[:, 0] > X[:, 0].max() - 1e-9
    forces = np.zeros_like(X)
    forces[end, 0] = F_tot / end.sum()
    # one backward-Euler step with h = 1e4 s is the static solve: the kinetic term scales as 1/h^2
    s = ReducedSolver(model, 1e4, fixed=fixed, config=SolverConfig(n_cubature=10**6, tol=1e-9, max_iter=50))
    state = s.rest_state()
    s.step(state, state, s.control(np.zeros(3), forces))
    x = s.positions(state.Z)
    delta = float((x[end, 0] - X[end, 0]).mean())
    A, L = (n * h) ** 2, X[:, 0].max()
    closed = F_tot * L / (E * A)   # delta = F L / (E A), small strain (eps = 1e-3 here)
    # tolerance: the lumped point volumes put 1/nx of the bar's volume on the fixed layer
    # (discrete answer (nx-1)/nx of the closed form for a uniform strain), plus 2 % for the
    # reduced basis and the O(eps) geometric nonlinearity
    print(f"bar elongation {delta:.5g} m vs F L / (E A) = {closed:.5g} m")
    assert abs(delta / closed - 1) < 1.0 / nx + 0.02, (delta, closed)
    assert s.stats.steps[-1].converged
