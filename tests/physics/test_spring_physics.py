"""Physics verification of the spring-mass solver (baselines/spring_mass/solver.py).

Every case is run through the public API (:class:`SpringSystem`, :class:`Contact`,
:class:`SpringMassSolver.simulate`) against a closed form, with the tolerance taken from the
integrator. The integrator is symplectic (semi-implicit) Euler with step h:

    v_{n+1} = v_n + h a(x_n, v_n),   x_{n+1} = x_n + h v_{n+1}.

Its biases, used below: constant acceleration gives x_n = x0 + n h v0 + h^2 a n(n+1)/2 exactly
(first order in h against the continuum, + a h t / 2); a linear oscillator of frequency w is
rotated by w_h h with cos(w_h h) = 1 - (w h)^2/2, i.e. a period shorter by (w h)^2/24; the
energy error oscillates with an O(w h) amplitude and does not drift; pairwise central forces
(springs and dashpots act along the spring) conserve linear AND angular momentum exactly,
L' = sum m (x + h v') x v' = L + h sum x x f = L.

A spring network has no Young's modulus of its own; :func:`lattice_young_modulus` gives the
continuum modulus of a simple-cubic lattice with equal springs to its first neighbour
shells, which is what the cantilever case compares with Euler-Bernoulli.
"""
import numpy as np
import pytest

from baselines.spring_mass.network import make_springs
from baselines.spring_mass.solver import Contact, SpringMassSolver, SpringSystem, lattice_young_modulus

G = np.array([0.0, 0.0, -9.81])
NO_DAMPING = -80.0  # log dashpot (N s/m): c = 1.8e-35, i.e. none


def lattice(shape, a, origin=(0.0, 0.0, 0.0), rho=1000.0, shells=3, pinned=None):
    """Simple-cubic lattice of nx x ny x nz nodes spaced a (m), each of mass rho a^3 (kg), with
    springs to the first ``shells`` neighbour shells (1: edges, 2: + face diagonals, 3: + body
    diagonals)."""
    axes = [np.arange(n) * a for n in shape]
    rest = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + np.asarray(origin, float)
    radius = {1: 1.01, 2: 1.42, 3: 1.74}[shells] * a
    springs, L0 = make_springs(rest, 26, radius)
    springs, L0 = springs[L0 <= radius], L0[L0 <= radius]
    pinned = np.zeros(len(rest), bool) if pinned is None else pinned(rest)
    return SpringSystem(rest, np.full(len(rest), rho * a**3), pinned, springs, L0)


def uniform(system, k, c=None):
    """Per-node log parameters giving every spring stiffness k (N/m) and dashpot c (N s/m)."""
    A = system.n_nodes
    return np.full(A, np.log(k)), np.full(A, NO_DAMPING if c is None else np.log(c))


def test_free_fall_is_the_discrete_closed_form():
    """Springs at rest length feel no force under uniform gravity: x_n = x0 + n h v0 +
    h^2 g n(n+1)/2 to round-off, and the continuum x0 + v0 t + g t^2/2 within the
    integrator bias g h t / 2."""
    sys_ = lattice((3, 3, 3), 0.05)
    sol = SpringMassSolver(sys_, None)
    tk, tc = uniform(sys_, 100.0, 0.1)
    A = sys_.n_nodes
    v0 = np.tile([0.3, -0.2, 1.0], (A, 1))
    dt, n_sub, T = 1 / 30, 7, 31
    X, V = sol.simulate(tk, tc, sys_.rest, v0, G, np.zeros((A, 3)), T, dt, n_sub=n_sub)
    h = dt / n_sub
    n = np.arange(T)[:, None, None] * n_sub
    # round-off: |x| ~ 1 m summed over 210 steps -> ~1e-13
    np.testing.assert_allclose(X, sys_.rest + n * h * v0 + h * h * G * n * (n + 1) / 2, atol=1e-11)
    np.testing.assert_allclose(V, v0 + n * h * G, atol=1e-11)
    t = n * h
    bias = np.abs(X - (sys_.rest + v0 * t + 0.5 * G * t * t)).max()
    assert bias == pytest.approx(9.81 * h * t.max() / 2, rel=1e-6)


def test_linear_and_angular_momentum_are_conserved():
    """No gravity, no floor, no drag, springs and dashpots on, a random initial velocity
    field: total momentum P and angular momentum L = sum m x x v stay at their initial value to
    round-off (see module docstring), while the body deforms and spins."""
    rng = np.random.default_rng(0)
    sys_ = lattice((4, 3, 3), 0.05)
    A = sys_.n_nodes
    sol = SpringMassSolver(sys_, None)
    tk, tc = uniform(sys_, 200.0, 0.05)
    x0 = sys_.rest + 0.005 * rng.normal(size=(A, 3))
    v0 = rng.normal(size=(A, 3)) * 0.3 + np.cross([0.0, 0.0, 4.0], sys_.rest - sys_.rest.mean(0))
    X, V = sol.simulate(tk, tc, x0, v0, np.zeros(3), np.zeros((A, 3)), 61, 1 / 30)
    m = sys_.mass[None, :, None]
    P = (m * V).sum(1)
    L = np.cross(X, m * V).sum(1)
    steps = 60 * sol.last_substeps
    p_scale = float((sys_.mass[:, None] * np.abs(v0)).sum())
    l_scale = p_scale * float(np.abs(X).max())
    # each step adds O(A eps) relative round-off to the sums: bound it by steps * A * 1e-16
    tol = steps * A * 1e-16
    assert np.abs(P - P[0]).max() <= tol * p_scale
    assert np.abs(L - L[0]).max() <= tol * l_scale
    assert np.abs(X[-1] - X[0] - (X[-1] - X[0]).mean(0)).max() > 0.01  # it really moved and turned


def test_energy_bounded_without_damping():
    """Undamped: symplectic Euler's energy error oscillates with an O(w h) amplitude and does
    not drift; so no growth from the first to the last quarter of a long run, the error is
    below w h, and halving h halves it (first order)."""
    rng = np.random.default_rng(1)
    sys_ = lattice((3, 3, 2), 0.05)
    A = sys_.n_nodes
    sol = SpringMassSolver(sys_, None)
    tk = np.log(rng.uniform(20, 60, A))
    tc = np.full(A, NO_DAMPING)
    x0 = sys_.rest + rng.normal(size=(A, 3)) * 0.005
    v0 = rng.normal(size=(A, 3)) * 0.05
    w, _ = sys_.max_rates(tk, tc)  # Gershgorin bound >= the largest mode frequency
    errs = []
    for wh in (0.1, 0.05):
        h = wh / w
        n = int(round(400 / wh))
        X, V = sol.simulate(tk, tc, x0, v0, np.zeros(3), np.zeros((A, 3)), n, h, n_sub=1)
        E = sys_.energy(X, V, tk, np.zeros(3), np.zeros((A, 3)))
        dE = (E - E[0]) / E[0]
        q = len(dE) // 4
        assert np.abs(dE[-q:]).max() <= 1.5 * np.abs(dE[:q]).max() + 1e-12  # no secular drift
        assert dE.max() <= wh  # no gain beyond the O(w h) oscillation
        errs.append(np.abs(dE).max())
    assert 0.35 < errs[1] / errs[0] < 0.65  # O(h)


def test_pendulum_small_amplitude_period():
    """A bob (m) on a stiff spring from a pinned node, released at theta0 = 0.05 rad: period
    T = 2 pi sqrt(l/g) (1 + theta0^2/16) with l = L0 + m g / k the statically stretched
    length. Left over: the spring-pendulum coupling (stretch changes with the swing, relative
    size (w_p / w_s)^2 = m g / (k l) ~ 1e-4 here), the integrator's period bias (w_s h)^2/24 on
    the axial mode and (w_p h)^2/24 on the swing, and the zero-crossing interpolation of a
    sampled sine (~ (w_p dt)^2 / 8 relative per crossing). Tolerance 1e-3 bounds their sum
    with margin; theta0^2/16 = 1.6e-4 is below it, so the test does not hinge on it."""
    L0, m, k = 0.5, 0.2, 2e4
    rest = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0 - L0]])
    sys_ = SpringSystem(rest, np.array([1.0, m]), np.array([True, False]), np.array([[0, 1]]), np.array([L0]))
    sol = SpringMassSolver(sys_, None)
    tk, tc = uniform(sys_, k)
    l = L0 + m * 9.81 / k
    th0 = 0.05
    x0 = rest.copy()
    x0[1] = rest[0] + l * np.array([np.sin(th0), 0.0, -np.cos(th0)])
    T0 = 2 * np.pi * np.sqrt(l / 9.81)
    dt = T0 / 200
    n = int(8 * T0 / dt)
    X, _ = sol.simulate(tk, tc, x0, np.zeros_like(x0), G, np.zeros((2, 3)), n, dt, n_sub=20)
    ws = np.sqrt(k / m)
    assert ws * dt / 20 < 0.2  # the axial mode is resolved
    e = X[:, 1, 0]
    t = np.arange(n) * dt
    i = np.nonzero((e[:-1] < 0) & (e[1:] >= 0))[0]
    tc_ = t[i] - e[i] * dt / (e[i + 1] - e[i])
    T = float(np.mean(np.diff(tc_)))
    assert len(tc_) >= 7
    assert T / (T0 * (1 + th0**2 / 16)) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("floor_z", [0.0, -0.3])
def test_floor_rest_height_and_no_penetration(floor_z):
    """A damped 10 cm lattice cube dropped from 5 cm above the plane comes to rest on it: no
    node is ever below the plane (the contact clamps z), and at rest the lowest nodes are
    on it within 2 % of the size, the top at the static height H - (compression under its
    own weight) within 2 % of H. Compression of a column under its own weight:
    rho g H^2 / (2 E) with the lattice modulus E = 2.7 k / a (3 shells), 0.2 % of H here."""
    a, n = 0.025, 5
    H = a * (n - 1)
    sys_ = lattice((n, n, n), a, origin=(0.0, 0.0, floor_z + 0.05))
    A = sys_.n_nodes
    k = 2000.0
    tk, tc = uniform(sys_, k, 0.5)
    sol = SpringMassSolver(sys_, Contact(z=floor_z, friction=0.5, restitution=0.0))
    X, V = sol.simulate(tk, tc, sys_.rest, np.zeros((A, 3)), G, np.zeros((A, 3)), 61, 1 / 30)
    assert X[..., 2].min() >= floor_z  # never below the plane
    assert np.abs(V[-1]).max() < 1e-3  # at rest
    E = lattice_young_modulus(k, a, shells=3)
    sag = 1000.0 * 9.81 * H**2 / (2 * E)
    assert sag < 0.005 * H
    assert X[-1, :, 2].min() - floor_z <= 0.02 * H
    assert X[-1, :, 2].max() - floor_z == pytest.approx(H - sag, abs=0.02 * H)


def _hang(k, n=6, m=0.05, a=0.05, c=20.0):
    """A chain of n free masses m (kg) below a pinned node, springs k (N/m) and dashpots c
    (N s/m), released at rest length under gravity for T = 4 s. Returns (tip drop below its
    rest position, closed form, T, slowest decay rate): spring j (counted from the tip) carries
    j m g, so it stretches j m g / k and the tip drops delta = m g n (n + 1) / (2 k) (exact:
    collinear linear springs). Mode j of the fixed-free chain has w_j^2 = 4 k/m
    sin^2((2j - 1) pi / (2 (2n + 1))); the dashpots add c w_j^2 / k to the damping, so an
    underdamped mode decays at c w_j^2 / (2 k), an overdamped one at about k / c: the slowest
    rate is min(2 c/m sin^2(pi / (2 (2n + 1))), k / c)."""
    rest = np.stack([np.zeros(n + 1), np.zeros(n + 1), -a * np.arange(n + 1)], 1)
    springs = np.stack([np.arange(n), np.arange(1, n + 1)], 1)
    mass = np.full(n + 1, m)
    sys_ = SpringSystem(rest, mass, np.arange(n + 1) == 0, springs, np.full(n, a))
    sol = SpringMassSolver(sys_, None)
    tk, tc = uniform(sys_, k, c)
    X, _ = sol.simulate(tk, tc, rest, np.zeros_like(rest), G, np.zeros((n + 1, 3)), 121, 1 / 30)
    rate = min(2 * c / m * np.sin(np.pi / (2 * (2 * n + 1))) ** 2, k / c)
    return rest[-1, 2] - X[-1, -1, 2], m * 9.81 * n * (n + 1) / (2 * k), 4.0, rate


def test_static_deflection_scales_as_one_over_stiffness():
    """Hanging chain: the static tip drop equals m g n(n+1)/(2k) and halves when k doubles.
    What is left of the release transient after T is at most delta exp(-rate T) (rate the
    slowest modal decay, see _hang; exp(-46) here), so the tolerance is that plus round-off."""
    drops = []
    for k in (400.0, 800.0):
        drop, exact, T, rate = _hang(k)
        assert drop == pytest.approx(exact, rel=np.exp(-rate * T) + 1e-9)
        drops.append(drop)
    assert drops[0] / drops[1] == pytest.approx(2.0, rel=1e-8)


def _cantilever_tip(n_thick, L_over_b=8, b=0.04, E=3e6, rho=100.0, shells=3):
    """Static tip deflection (m) of a lattice cantilever under gravity and its Euler-Bernoulli
    value w = rho g A L^4 / (8 E I) = 3 rho g L^4 / (2 E b^2), E the lattice modulus.

    n_thick nodes across, spacing a = b / n_thick: each node stands for a cube a^3, so the
    cross-section is b x b and the mass rho b^2 per length; the root layer is pinned and the
    free length L = L_over_b b runs from it to the tip layer. Relaxed with velocity drag at
    1.5 x the fundamental bending frequency (no effect on the equilibrium)."""
    a = b / n_thick
    nx = L_over_b * n_thick + 1
    sys_ = lattice((nx, n_thick, n_thick), a, rho=rho, shells=shells, pinned=lambda r: r[:, 0] < 0.5 * a)
    A = sys_.n_nodes
    k = E * a / lattice_young_modulus(1.0, 1.0, shells)
    L = a * (nx - 1)
    I = b**4 / 12
    w_eb = rho * b * b * 9.81 * L**4 / (8 * E * I)
    w1 = 1.875**2 * np.sqrt(E * I / (rho * b * b)) / L**2  # fundamental bending frequency (rad/s)
    sol = SpringMassSolver(sys_, None, drag=1.5 * w1, cfl=0.9, max_substeps=100000)
    tk, tc = uniform(sys_, k)
    X, _ = sol.simulate(tk, tc, sys_.rest, np.zeros((A, 3)), G, np.zeros((A, 3)), 2, 12.0 / w1)
    tip = sys_.rest[:, 0] > L - 0.5 * a
    return float(sys_.rest[tip, 2].mean() - X[-1, tip, 2].mean()), w_eb, L


@pytest.mark.slow
def test_cantilever_tip_converges_to_euler_bernoulli():
    """Lattice cantilever (L/b = 8, tip deflection ~1 % of L) against Euler-Bernoulli
    w = rho g A L^4 / (8 E I) with the lattice modulus: the error shrinks at first order as the
    lattice is refined (3, 5, 8 nodes across: measured +98 %, +47 %, +26 %, i.e. about
    2.5 a / b). The lattice beam is softer: its surface nodes miss the bonds of the bulk
    (and bending is carried by the outer fibres), an O(a / b) defect of any finite spring
    lattice; Timoshenko shear adds ~ (b / L)^2 = 1.6 %."""
    ns = (3, 5, 8)
    errs = []
    for n in ns:
        w, w_eb, L = _cantilever_tip(n)
        assert 0.001 < w_eb / L < 0.03  # small deflection: linear regime
        errs.append(w / w_eb - 1)
    assert 0 < errs[2] < errs[1] < errs[0]
    assert errs[2] / errs[0] <= ns[0] / ns[2]  # at least first-order convergence
    assert errs[2] < 0.3
