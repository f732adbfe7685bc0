"""Physics verification of the reduced backward-Euler solver against closed forms.

Every case states its closed form and derives its tolerance from the integrator: backward Euler
(h the step) and the Newton tolerance ``tol`` (the returned iterate is within tol x L, L the
bounding-box diagonal, of the step's minimiser in the mass-weighted RMS sense). Only the public
API is used: ``ReducedSolver(model, dt, fixed, floor, config)``, ``control``, ``state``,
``step``, ``simulate``, ``mechanical_energy``, ``elastic_hessian``, ``M``, ``basis``.
"""
import numpy as np
import pytest

from gdgen.sim import ReducedSolver, SolverConfig
from gdgen.sim.synthetic import lattice_box, model_from_weights, rbf_weights, smooth_model
from scenes.scene import Floor

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

g = 9.81
GRAV = np.array([0.0, 0.0, -g])


def _box(n=(4, 4, 4), ext=(0.1, 0.1, 0.1), J=3, E=1e6, seed=0, density=1000.0):
    X, v = lattice_box(list(ext), list(n))
    return smooth_model(X, v, J, seed=seed, E=(E, 0, 0, 0), density=density)


def _com(solver, pts):
    m = solver.mass
    return (m[:, None] * pts).sum(-2) / m.sum()


def test_free_fall_follows_the_backward_euler_recurrence():
    """Uniform gravity on a free body is a rigid translation (in the span: the constant handle;
    no strain). Backward Euler: v_n+1 = v_n - g h, z_n+1 = z_n + h v_n+1, so from rest
    z_n = z_0 - g h^2 n (n+1) / 2, i.e. (n+1)/n of the exact -g t^2 / 2 at t = n h (the O(h)
    bias). Tolerance: each step's iterate is within tol L of its minimiser; an error d in Z_k is
    an error d / h in V_k that moves every later Z by d, so |z_n error| <= n (n+1)/2 tol L."""
    model = _box()
    h, n = 1 / 30, 20
    cfg = SolverConfig(n_cubature=10**9, tol=1e-9)
    s = ReducedSolver(model, h, config=cfg)
    res = s.simulate(n + 1, s.control(GRAV))
    z = _com(s, res.points)[:, 2] - _com(s, res.points)[0, 2]
    k = np.arange(n + 1)
    closed = -g * h**2 * k * (k + 1) / 2
    bound = k * (k + 1) / 2 * cfg.tol * s.scale_len + 1e-12
    assert np.all(np.abs(z - closed) <= bound)
    # the bias relative to the continuous fall at the last frame: exactly (n+1)/n - 1 = 5 %
    assert z[-1] / (-0.5 * g * (n * h) ** 2) == pytest.approx((n + 1) / n, rel=1e-6)
    # no deformation: every point falls alike
    drop = res.points[-1] - res.points[0]
    assert np.abs(drop - drop.mean(0)).max() <= bound[-1]


def test_linear_momentum_is_conserved_without_gravity_or_pins():
    """No load, no pins: the elastic forces are internal (Psi(Z + translation) = Psi(Z)), so the
    backward-Euler optimality condition M (V_n+1 - V_n) = -h grad Psi sums to zero along a
    translation: P = sum_i m_i v_i is constant. Newton tolerance: the centre of mass of each
    iterate is within tol L of the minimiser's, i.e. P off by <= m tol L / h per step."""
    model = _box(E=2e4)
    h, n = 1 / 30, 15
    cfg = SolverConfig(n_cubature=10**9, tol=1e-9)
    s = ReducedSolver(model, h, config=cfg)
    rng = np.random.default_rng(0)
    V0 = 0.5 * rng.standard_normal((3, s.K))          # a large, deforming and spinning start
    res = s.simulate(n + 1, s.control(), s.state(np.zeros((3, s.K)), V0))
    P = np.array([(s.mass[:, None] * (s.system.hbasis @ V.T)).sum(0) for V in res.V])
    m = s.mass.sum()
    per_step = m * cfg.tol * s.scale_len / h
    assert np.abs(P[0]).max() > 1e3 * n * per_step  # the check is not vacuous
    assert np.abs(P - P[0]).max() <= n * per_step + 1e-12 * np.abs(P[0]).max()


def _free_mode(s, target_wh):
    """Lowest non-rigid generalised eigenpair (omega^2, v) of (K_0, M) in the free directions:
    K_0 the elastic Hessian at rest, M the reduced mass matrix (both public)."""
    Q = np.kron(np.eye(3), s.basis)
    K0 = Q.T @ s.elastic_hessian(np.zeros((3, s.K))) @ Q
    M3 = Q.T @ np.kron(np.eye(3), s.M) @ Q
    Lc = np.linalg.cholesky(M3)
    Li = np.linalg.inv(Lc)
    w2, U = np.linalg.eigh(Li @ K0 @ Li.T)
    wh = np.sqrt(np.maximum(w2, 0)) * s.h
    wh[w2 < 1e-8 * w2.max()] = np.inf  # the rigid motions
    j = int(np.argmin(np.abs(wh - target_wh)))
    return float(w2[j]), Q @ (Li.T @ U[:, j])


def test_linear_oscillation_loses_energy_at_the_backward_euler_rate():
    """A small-amplitude normal mode (omega^2, v) of (K_0, M): backward Euler on x'' = -omega^2 x
    has the amplification matrix [[1, h], [-h w^2, 1]] / (1 + w^2 h^2), a rotation scaled by
    1 / sqrt(1 + (omega h)^2) in (omega x, v): the mode's energy is multiplied by exactly
    1 / (1 + (omega h)^2) per step. Tolerance: the nonlinearity at strain ~1e-5 (relative
    O(1e-5) per step) and the Newton tolerance (tol / amplitude = 1e-6): 1e-3 of the decay."""
    model = _box(E=2e3, J=3)
    h, n = 1 / 60, 6
    s = ReducedSolver(model, h, config=SolverConfig(n_cubature=10**9, tol=1e-11, damping=0.0))
    w2, v = _free_mode(s, target_wh=0.7)
    wh2 = w2 * h * h
    assert 0.1 < wh2 < 5.0  # a mode the step resolves partly: the decay is measurable
    V0 = v.reshape(3, s.K)
    amp = np.abs(s.system.hbasis @ V0.T).max()
    V0 = V0 * (1e-5 * s.scale_len * np.sqrt(w2) / amp)     # displacement amplitude 1e-5 L
    res = s.simulate(n + 1, s.control(), s.state(np.zeros((3, s.K)), V0))
    F0 = s.control().load
    E = np.array([s.mechanical_energy(Z, V, F0) for Z, V in zip(res.Z, res.V)])
    ratio = E[1:] / E[:-1]
    np.testing.assert_allclose(ratio, 1.0 / (1.0 + wh2), rtol=1e-3)


def test_no_energy_gain_beyond_the_newton_tolerance():
    """A large-amplitude free swing (nonlinear; no load, no pins, no damping): backward Euler's
    step minimises its incremental potential with Z_n as a candidate and, where the elastic
    energy is convex along the step, E_n+1 <= E_n - 1/2 |V_n+1 - V_n|_M^2. Tolerance: each step's
    potential is within tol2 / (2 h^2) of its minimum, tol2 = (tol L)^2 m."""
    model = _box(E=5e3, J=3)
    h, n = 1 / 30, 20
    cfg = SolverConfig(n_cubature=10**9, tol=1e-7)
    s = ReducedSolver(model, h, config=cfg)
    rng = np.random.default_rng(3)
    V0 = 0.3 * rng.standard_normal((3, s.K))
    res = s.simulate(n + 1, s.control(), s.state(np.zeros((3, s.K)), V0))
    E = np.array([s.mechanical_energy(Z, V, s.control().load) for Z, V in zip(res.Z, res.V)])
    tol2 = (cfg.tol * s.scale_len) ** 2 * s.mass.sum()
    assert E[0] > 0 and E[-1] < E[0]  # it did move and dissipate
    assert np.all(np.diff(E) <= tol2 / h**2 + 1e-12 * E[0])


def test_static_deflection_scales_as_one_over_E():
    """Linear elasticity: a free body under self-equilibrated point loads (equal and opposite
    forces on its two end faces, no gravity, no pins) stretches by u ~ f L / (E A): doubling E
    halves the static displacement. Static state: backward Euler with omega h >> 1 (dt = 10 s)
    contracts the dynamics by ~1 / (omega h) per step. Tolerance: the nonlinearity at strain
    1e-5 (relative 1e-5) and the Newton tolerance (1e-11 L against u ~ 1e-5 L): 1e-3."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    ends = np.zeros((len(X), 3))
    lo, hi = X[:, 0] < X[:, 0].min() + 1e-9, X[:, 0] > X[:, 0].max() - 1e-9
    u = {}
    for E in (1e5, 2e5):
        model = smooth_model(X, v, 3, seed=0, E=(E, 0, 0, 0))
        s = ReducedSolver(model, 10.0, config=SolverConfig(n_cubature=10**9, tol=1e-11))
        f = 1e-5 * 1e5 * 0.05 * 0.05 / lo.sum()  # the same load for both: strain ~1e-5 at E = 1e5 Pa
        ends[:] = 0.0
        ends[lo, 0], ends[hi, 0] = -f, f
        res = s.simulate(8, s.control(forces=ends))
        stretch = (res.points[:, hi, 0].mean(1) - res.points[:, lo, 0].mean(1)) - (X[hi, 0].mean() - X[lo, 0].mean())
        u[E] = stretch[-1]
        assert abs(stretch[-1] - stretch[-2]) < 1e-4 * abs(u[E])  # static
    assert u[1e5] > 0
    assert u[1e5] / u[2e5] == pytest.approx(2.0, rel=1e-3)


def test_floor_rest_height_is_the_penalty_penetration():
    """A stiff box resting on a frictionless floor: the penalty per sample point is
    k_i = c_floor m_i / h^2 on its depth d, and the contact layer carries the whole weight:
    sum_contact k_i d = m g, so d = g h^2 / c_floor x m / m_contact (m / m_contact = the number
    of point layers for a uniform lattice). Elastic compression under self-weight,
    rho g H^2 / (2 E) = 5e-7 m, is 0.1 % of d; the box starts at rest touching the floor and is
    settled after 40 steps (omega_floor h ~ 20): tolerance 1 %."""
    model = _box(n=(4, 4, 4), E=1e7)
    X = model.rest_points
    h = 1 / 30
    floor = Floor(z=float(X[:, 2].min()), friction=0.0)
    cfg = SolverConfig(n_cubature=10**9, tol=1e-9)
    s = ReducedSolver(model, h, floor=floor, config=cfg)
    res = s.simulate(41, s.control(GRAV))
    bottom = X[:, 2] < X[:, 2].min() + 1e-9
    d = floor.z - res.points[-1][bottom, 2]
    closed = g * h**2 / cfg.c_floor * s.mass.sum() / s.mass[bottom].sum()
    assert d.mean() == pytest.approx(closed, rel=1e-2)
    assert np.ptp(d) < 1e-2 * closed  # level


def _mixed(model, A):
    """The same displacement span in another parametrisation: weights w -> w A (A invertible,
    (J+1,J+1)); every h_i and G_c mix alike, so {x(Z)} and {F(Z)} are unchanged as sets."""
    return model_from_weights(model.rest_points, model.w @ A, np.einsum("njc,jk->nkc", model.grad_w, A),
                              model.volume[0], density=float(model.mass[0] / model.volume[0]),
                              E=np.asarray(model.E), nu=model.nu)


@pytest.mark.parametrize("pin_enrich", [0.0, 2.0])
def test_trajectory_is_independent_of_the_parametrisation(pin_enrich):
    """Mixing the handles' weights by an invertible A leaves the displacement space (and so the
    backward-Euler trajectory) unchanged: the free directions are chosen by generalised
    eigenvalues (mass fraction on the pins, mass fraction of the H1 norm), invariant under
    Z -> Z A, and so are the eliminated directions that ``pin_enrich`` gates and appends. A
    clamped bar under gravity, 15 steps; tolerance: the Newton tolerance of each run,
    accumulated as in free fall (n (n+1)/2 tol L per run, two runs)."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    model = smooth_model(X, v, 4, seed=0, E=(3e4, 0, 0, 0))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    A = np.eye(5) + 0.6 * np.random.default_rng(7).standard_normal((5, 5))
    assert np.linalg.cond(A) < 1e2
    n = 15
    cfg = SolverConfig(n_cubature=10**9, tol=1e-8, pin_enrich=pin_enrich)
    pts, removed = [], []
    for m in (model, _mixed(model, A)):
        s = ReducedSolver(m, 1 / 30, fixed=fixed, config=cfg)
        pts.append(s.simulate(n + 1, s.control(GRAV)).points)
        removed.append(s.n_removed)
    assert removed[0] == removed[1]
    L = s.scale_len
    sag = np.abs(pts[0][-1] - pts[0][0]).max()
    assert sag > 1e-3 * L
    assert np.abs(pts[0] - pts[1]).max() <= 2 * n * (n + 1) / 2 * cfg.tol * L + 1e-9 * sag


def _slender_cantilever(J, n=(40, 4, 4), E=1e8):
    L, a = 0.5, 0.05
    X, v = lattice_box([L, a, a], list(n))
    model = smooth_model(X, v, J, seed=0, E=(E, 0, 0, 0), density=1000.0)
    return model, X[:, 0] < X[:, 0].min() + 1e-9


@pytest.mark.slow
def test_slender_cantilever_settles_at_rest_with_its_static_energy():
    """L = 0.5 m, 0.05 m square, E = 1e8 Pa, self-weight, J = 16, all points as cubature,
    dt = 1/100 s, 60 steps from rest. The first bending mode (omega ~ 64 rad/s, omega h ~ 0.64)
    decays by (1 + (omega h)^2)^(-30) ~ 3e-5 in amplitude: at rest. Static equilibrium of a linear
    body under a dead load (Clapeyron): Psi = W / 2, so E_mech = Psi - W = -W / 2 with W =
    <F_ext, Z>; and no frame above the start's energy (the guard would raise)."""
    model, fixed = _slender_cantilever(16)
    s = ReducedSolver(model, 1 / 100, fixed=fixed, config=SolverConfig(n_cubature=10**9))
    c = s.control(GRAV)
    res = s.simulate(61, c)
    E = np.array([s.mechanical_energy(Z, V, c.load) for Z, V in zip(res.Z, res.V)])
    W = float(np.sum(c.load * res.Z[-1]))
    assert W > 0
    assert E[-1] == pytest.approx(-W / 2, rel=1e-2)
    assert E.max() <= E[0] + 1e-9


@pytest.mark.slow
def test_cantilever_tip_approaches_euler_bernoulli_as_J_grows():
    """Euler-Bernoulli tip deflection under self-weight w = q L^4 / (8 E I), q = rho g A,
    I = a^4 / 12 (shear and the clamp's compliance add a few %). The static state: 60 steps of
    dt = 1/100 s (omega h ~ 0.64, decayed to 3e-5). The smooth RBF basis approaches it as J grows
    (measured 0.87, 0.95, 0.97 at J = 8, 16, 32): within 10 % at J = 16, 5 % at J = 32, each J
    no further than the one before (+ 2 % for the clamp's residual compliance)."""
    L, a, E, rho = 0.5, 0.05, 1e8, 1000.0
    w_eb = rho * g * a * a * L**4 / (8 * E * a**4 / 12)
    ratio = {}
    for J in (8, 16, 32):
        model, fixed = _slender_cantilever(J)
        s = ReducedSolver(model, 1 / 100, fixed=fixed, config=SolverConfig(n_cubature=10**9))
        res = s.simulate(61, s.control(GRAV))
        X = s.X
        tip = X[:, 0] > X[:, 0].max() - 1e-9
        ratio[J] = (X[tip, 2].mean() - res.points[-1][tip, 2].mean()) / w_eb
    assert abs(ratio[16] - 1.0) < 0.1 and abs(ratio[32] - 1.0) < 0.05
    assert abs(ratio[16] - 1.0) <= abs(ratio[8] - 1.0) + 0.02
    assert abs(ratio[32] - 1.0) <= abs(ratio[16] - 1.0) + 0.02


@pytest.mark.slow
def test_tight_tolerance_with_fresh_hessians_settles_without_a_numerical_failure():
    """The slender J = 16 cantilever with tol = 1e-8 and a fresh Hessian every iteration: the
    Newton loop's update norms (square roots of quadratic forms) stay positive on the
    M-orthonormal free directions (a negative one raises Diverged), and the run settles at the
    Clapeyron energy -W / 2 like the default."""
    model, fixed = _slender_cantilever(16)
    s = ReducedSolver(model, 1 / 100, fixed=fixed,
                      config=SolverConfig(n_cubature=10**9, tol=1e-8, hessian_reuse=False))
    c = s.control(GRAV)
    res = s.simulate(61, c)
    W = float(np.sum(c.load * res.Z[-1]))
    assert s.mechanical_energy(res.Z[-1], res.V[-1], c.load) == pytest.approx(-W / 2, rel=1e-2)


def test_non_positive_masses_are_rejected_by_name():
    X, v = lattice_box([0.1, 0.1, 0.1], [3, 3, 3])
    model = smooth_model(X, v, 2, seed=0)
    model.mass = model.mass.copy()
    model.mass[0] = 0.0
    with pytest.raises(ValueError, match="ReducedModel.mass"):
        ReducedSolver(model, 1 / 30)


def test_gated_weights_have_their_exact_gradient_and_vanish_on_the_fixed_points():
    """gate_weights: (g w_j) with g = S(d / ramp); central differences of the gated weights at
    points away from the nearest-fixed-point switch match grad (g w_j) = g grad w_j + w_j grad g
    to O(step^2); every gated column is 0 on the fixed points."""
    from gdgen.sim.synthetic import gate_weights

    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    centres = X[[5, 20, 31]]
    P = np.array([[-0.06, 0.004, -0.003], [-0.035, -0.01, 0.007], [0.02, 0.0, 0.0]])  # in and past the ramp
    allp = np.concatenate([X, P])
    fx = np.r_[fixed, np.zeros(len(P), bool)]
    W, GW = rbf_weights(allp, centres, 0.05)
    wg, gwg = gate_weights(allp, W, GW, fx, ramp=0.05)
    assert np.abs(wg[fx, 1:]).max() == 0.0 and np.allclose(wg[:, 0], 1.0)
    eps = 1e-6
    for i in range(len(X), len(allp)):
        for c in range(3):
            d = np.zeros(3)
            d[c] = eps
            pts = np.stack([allp[i] + d, allp[i] - d])
            Wp, GWp = rbf_weights(pts, centres, 0.05)
            # the gate of a displaced point: its distance to the same fixed set
            wp, _ = gate_weights(np.concatenate([X[fixed], pts]), np.concatenate([rbf_weights(X[fixed], centres, 0.05)[0], Wp]),
                                 np.concatenate([rbf_weights(X[fixed], centres, 0.05)[1], GWp]),
                                 np.r_[np.ones(fixed.sum(), bool), False, False], ramp=0.05)
            fd = (wp[-2] - wp[-1]) / (2 * eps)
            np.testing.assert_allclose(gwg[i, :, c], fd, rtol=1e-6, atol=1e-6 * np.abs(gwg[i]).max())


@pytest.mark.slow
def test_exact_clamp_bends_like_euler_bernoulli_with_a_basis_that_knows_the_boundary():
    """Exact clamp (fix_fraction = 1e-12: every direction with more than 1e-12 of its mass norm
    on the clamped layer is eliminated; the clamped points move < 1e-9 m). The smooth J = 16
    basis gives 0.93 of q L^4 / (8 E I); weights gated to vanish on the clamp (ramp 2 sample
    spacings) leave every gated column free, and the tip comes within 5 %."""
    from gdgen.sim.synthetic import gate_weights

    L, a, E, rho = 0.5, 0.05, 1e8, 1000.0
    w_eb = rho * g * a * a * L**4 / (8 * E * a**4 / 12)
    model, fixed = _slender_cantilever(16)
    X = model.rest_points
    tip = X[:, 0] > X[:, 0].max() - 1e-9
    wg, gwg = gate_weights(X, model.w, model.grad_w, fixed, ramp=2 * L / 40)
    ratio = {}
    for name, m in (("smooth", model), ("gated", model_from_weights(X, wg, gwg, model.volume[0], rho, (E, 0, 0, 0)))):
        s = ReducedSolver(m, 1 / 100, fixed=fixed, config=SolverConfig(n_cubature=10**9, fix_fraction=1e-12))
        res = s.simulate(61, s.control(GRAV))
        assert np.abs(res.points[-1][fixed] - X[fixed]).max() < 1e-9
        ratio[name] = (X[tip, 2].mean() - res.points[-1][tip, 2].mean()) / w_eb
    assert abs(ratio["smooth"] - 1) < 0.1
    assert abs(ratio["gated"] - 1) < 0.05


def test_a_body_pinned_everywhere_stays_at_rest():
    """Every sample point fixed: no free direction is left (r = 0), and a step keeps the body at
    its rest state under gravity (x = X exactly) instead of failing on an empty Newton system."""
    model = _box(n=(3, 3, 3), J=2)
    s = ReducedSolver(model, 1 / 30, fixed=np.ones(len(model.rest_points), bool))
    assert s.basis.shape[1] == 0
    res = s.simulate(4, s.control(GRAV))
    np.testing.assert_array_equal(res.points, np.broadcast_to(model.rest_points, res.points.shape))



@pytest.mark.slow
def test_exact_clamp_with_pin_enrichment_is_within_ten_percent_of_euler_bernoulli():
    """Exact clamp (fix_fraction = 1e-12) on the slender cantilever, q L^4 / (8 E I) as above.
    Without enrichment the J = 8 smooth basis locks (measured 0.79): the eliminated directions
    take the bending next to the clamp with them. ``SolverConfig.pin_enrich = 2`` adds each
    eliminated direction's field gated to vanish on the clamp over 2 sample spacings, and the
    tip comes within 10 % at every J >= 8 (measured 0.950, 0.946, 0.976 at J = 8, 16, 32). The
    clamp stays exact (< 1e-9 m) and the run settles at the Clapeyron energy -W / 2 (1 %)."""
    L, a, E, rho = 0.5, 0.05, 1e8, 1000.0
    w_eb = rho * g * a * a * L**4 / (8 * E * a**4 / 12)
    ratio = {}
    for J, enrich in ((8, 0.0), (8, 2.0), (16, 2.0), (32, 2.0)):
        model, fixed = _slender_cantilever(J)
        X = model.rest_points
        tip = X[:, 0] > X[:, 0].max() - 1e-9
        s = ReducedSolver(model, 1 / 100, fixed=fixed,
                          config=SolverConfig(n_cubature=10**9, fix_fraction=1e-12, pin_enrich=enrich))
        c = s.control(GRAV)
        res = s.simulate(61, c)
        assert np.abs(res.points[-1][fixed] - X[fixed]).max() < 1e-9
        W = float(np.sum(c.load * res.Z[-1]))
        assert s.mechanical_energy(res.Z[-1], res.V[-1], c.load) == pytest.approx(-W / 2, rel=1e-2)
        ratio[J, enrich] = (X[tip, 2].mean() - res.points[-1][tip, 2].mean()) / w_eb
    assert abs(ratio[8, 0.0] - 1) > 0.1  # the locking the enrichment removes
    assert all(abs(ratio[J, 2.0] - 1) < 0.1 for J in (8, 16, 32))


def test_pin_enrichment_columns_vanish_on_the_pins_and_have_their_exact_gradient():
    """The enrichment's point columns g u_v are 0 on the pinned points (g = 0 there) and equal to
    u_v beyond the ramp; their dF/dZ rows are grad (g u_v) = g grad u_v + u_v grad g: central
    differences of the point columns at points inside the ramp match to O(step^2) (rtol 1e-6 at
    step 1e-6 m). Sample points mapped through the model's weights (frames_to_points with
    points and w) give the solver's own positions."""
    from gdgen.sim.system import PinEnrichment, gradient_basis, point_basis

    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    centres, radius = X[[5, 20, 31]], 0.05
    w, gw = rbf_weights(X, centres, radius)
    model = model_from_weights(X, w, gw, v, E=(3e4, 0, 0, 0))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    s = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(n_cubature=10**9, pin_enrich=2.0))
    enr = s.system.enrichment
    n_model = 4 * model.n_handles
    assert isinstance(enr, PinEnrichment) and s.K == n_model + enr.V.shape[1] > n_model
    extra = s.system.hbasis[:, n_model:]
    assert np.abs(extra[fixed]).max() == 0.0
    far = np.linalg.norm(X[:, None] - X[fixed][None], axis=-1).min(1) > enr.ramp
    np.testing.assert_allclose(extra[far], (s.system.hbasis[:, :n_model] @ enr.V)[far], rtol=1e-12, atol=1e-15)
    P = np.array([[-0.07, 0.004, -0.003], [-0.06, -0.01, 0.007]])  # inside the ramp (2 spacings = 0.05 m)
    wp, gwp = rbf_weights(P, centres, radius)
    grad = enr.gradient_columns(P, point_basis(P, wp), gradient_basis(P, wp, gwp))   # (2,n,3)
    eps = 1e-6
    for c in range(3):
        d = np.zeros(3)
        d[c] = eps
        cols = [enr.point_columns(P + sgn * d, point_basis(P + sgn * d, rbf_weights(P + sgn * d, centres, radius)[0]))
                for sgn in (1, -1)]
        np.testing.assert_allclose(grad[:, :, c], (cols[0] - cols[1]) / (2 * eps), rtol=1e-6,
                                   atol=1e-6 * np.abs(grad).max())
    Zs = 1e-3 * np.random.default_rng(0).standard_normal((2, 3, s.K))
    np.testing.assert_allclose(s.frames_to_points(Zs, X, model.w), s.frames_to_points(Zs), atol=1e-15)


def test_pin_enrichment_keeps_joint_anchors_pinned():
    """Joint anchors are pinned points with their own weights (a hinge of three points); the
    enrichment's gate counts them as pins, so its columns vanish there and the anchors stay at
    rest (within the residual fixed penalty's compliance) while the body swings under gravity."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    model = smooth_model(X, v, 4, seed=0, E=(3e4, 0, 0, 0))
    hinge = np.array([[X[:, 0].min(), y, 0.0] for y in (-0.02, 0.0, 0.02)])
    d = np.linalg.norm(X[:, None] - hinge[None], axis=-1)
    model.joint_anchors = {"points": hinge, "w": model.w[np.argmin(d, 0)]}
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(n_cubature=10**9, pin_enrich=2.0))
    assert s.system.enrichment is not None and s.n_anchors == 3
    res = s.simulate(11, s.control(GRAV))
    moved = s.frames_to_points(res.Z[-1:], hinge, model.joint_anchors["w"])[0]
    swing = np.abs(res.points[-1] - X).max()
    assert swing > 1e-2 * s.scale_len
    assert np.abs(moved - hinge).max() < 1e-3 * swing


def test_deformation_gradients_at_points_include_the_pin_enrichment():
    """F at the sample points from the model's weights plus the system's enrichment
    (``gdgen.sim.outputs.deformation_gradients``, what splat covariances use) is the solver's
    own F at its cubature points (all points here), for a state that uses the added columns."""
    from gdgen.sim.outputs import deformation_gradients

    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    model = smooth_model(X, v, 4, seed=0, E=(3e4, 0, 0, 0))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    s = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(n_cubature=10**9, pin_enrich=2.0))
    Z = 1e-2 * np.random.default_rng(1).standard_normal((3, s.K))
    F = deformation_gradients(Z[None], X, model.w, model.grad_w, s.system.enrichment)[0]
    np.testing.assert_allclose(F[s.system.cub], s.deformation_gradients(Z), atol=1e-13)
    with pytest.raises(ValueError, match="pin_enrich"):
        deformation_gradients(Z[None], X, model.w, model.grad_w)
