"""Physics verification of the MLS-MPM solver (baselines/mpm/mls_mpm.py).

Every case runs through the public API (:func:`build_model`, :class:`MPMSolver`
``set_material / set_control / set_state / step / get_state``, :func:`total_energy`) against
a closed form, with the tolerance taken from the integrator. The MPM substep is symplectic
Euler on the grid: v_i += dt (f_i / m_i + g), then particles move with the interpolated new
velocity, x_p += dt v_p. Its biases, used below: a constant acceleration gives
x_n = x0 + n dt v0 + g dt^2 n(n+1)/2 exactly (the continuum x0 + v0 t + g t^2/2 plus
g t dt / 2); the P2G/G2P transfers conserve mass and linear momentum exactly (partition of
unity of the B-spline weights and sum_i w_ip (x_i - x_p) = 0); APIC transfers dissipate
kinetic energy of sub-cell motion, so an elastic body never gains energy beyond the
integrator's O(w dt) energy oscillation.

Static cases (hanging bar, cantilever) are relaxed with kinetic damping through the public
state API: whenever the kinetic energy passes a maximum the velocities (v, and the APIC
velocity gradient C) are zeroed; that changes the path, not the equilibrium.

What MPM cannot express here: a pendulum (a point mass on an inextensible string has no
continuum counterpart in this solver; the spring-mass file has it).
"""
import numpy as np
import pytest

from baselines.mpm.config import MPMConfig
from baselines.mpm.mls_mpm import MPMControl, MPMSolver, build_model, total_energy
from scenes.scene import Floor

G = np.array([0.0, 0.0, -9.81])
RHO = 1000.0


def block(counts, h, origin=(0.0, 0.0, 0.0)):
    """Particles on a regular grid of spacing h (m), counts (nx, ny, nz); each stands for a
    cube h^3 of material, so the body spans counts * h. Returns (points (N,3), vol (N,))."""
    axes = [(np.arange(n) + 0.5) * h for n in counts]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + np.asarray(origin, float)
    return pts, np.full(len(pts), h**3)


def make(pts, vol, cfg, fixed=None, floor=None, E=1e5, nu=0.3, gravity=G):
    fixed = np.zeros(len(pts), bool) if fixed is None else fixed
    m = build_model(pts, RHO * vol, vol, fixed, cfg, floor=floor)
    s = MPMSolver(m)
    s.set_material(E, nu)
    s.set_control(MPMControl(np.asarray(gravity, float)))
    s.set_state(0, pts)
    return m, s


def stable_dt(model, E, nu, cfl=0.4, v_max=0.0):
    """CFL substep dt = cfl dx / (v_max + c_p) (s)."""
    return cfl * model.dx / (v_max + model.wave_speed(E, nu))


def run(s, n, dt, slot=0):
    for _ in range(n):
        s.step(slot, 1 - slot, None, dt)
        slot = 1 - slot
    return slot


def relax(s, model, dt, n_max, slot=0, tol_v=1e-5):
    """Kinetic damping: step; when the kinetic energy drops after a rise, zero v and C. Stops
    when the peak speed after a reset stays below tol_v (m/s) or after n_max steps."""
    ke_prev = 0.0
    for i in range(n_max):
        s.step(slot, 1 - slot, None, dt)
        slot = 1 - slot
        st = s.get_state(slot)
        ke = 0.5 * float((model.mass * (st["v"] ** 2).sum(1)).sum())
        if ke < ke_prev:
            s.set_state(slot, st["x"], None, None, st["F"])
            if np.abs(st["v"]).max() < tol_v:
                break
            ke = 0.0
        ke_prev = ke
    return s.get_state(slot), i + 1


def test_free_fall_is_the_discrete_closed_form():
    """A rigid translation has C = 0, F = I and no stress, so every particle follows
    z_n = z0 + n dt v0 - g dt^2 n(n+1)/2 to round-off; against the continuum the bias is
    g t dt / 2 (first order in dt, the measured +0.8 % of a frame-rate run)."""
    pts, vol = block((4, 4, 4), 0.025, (0.6, 0.6, 1.2))
    m, s = make(pts, vol, MPMConfig(n_grid=40, margin=4.0))
    v0 = np.array([0.3, -0.2, 1.0])
    s.set_state(0, pts, np.tile(v0, (len(pts), 1)))
    dt, n = 2e-3, 100
    x = s.get_state(run(s, n, dt))["x"]
    t = n * dt
    np.testing.assert_allclose(x, pts + v0 * t + 0.5 * G * dt**2 * n * (n + 1), atol=1e-10)
    bias = np.abs(x - (pts + v0 * t + 0.5 * G * t * t)).max()
    assert bias == pytest.approx(9.81 * t * dt / 2, rel=1e-6)


def test_linear_momentum_is_conserved():
    """No gravity, no floor, a spinning and deforming elastic block away from the box walls:
    sum_p m_p v_p is constant to round-off (transfers conserve it exactly and internal
    stress forces sum to zero on the grid); each step adds O(eps) relative error per particle
    sum, bounded by steps * N * 1e-16 of sum m |v|."""
    rng = np.random.default_rng(0)
    pts, vol = block((6, 4, 4), 0.02)
    E, nu = 2e4, 0.3
    m, s = make(pts, vol, MPMConfig(n_grid=32, margin=2.0), E=E, nu=nu, gravity=np.zeros(3))
    c = pts.mean(0)
    v0 = np.array([0.2, -0.1, 0.15]) + np.cross([0.0, 0.0, 3.0], pts - c) + 0.05 * rng.normal(size=pts.shape)
    s.set_state(0, pts, v0)
    dt = stable_dt(m, E, nu, v_max=float(np.abs(v0).max()) * 2)
    P0 = (m.mass[:, None] * v0).sum(0)
    scale = float((m.mass[:, None] * np.abs(v0)).sum())
    n = 200
    st = s.get_state(run(s, n, dt))
    P = (m.mass[:, None] * st["v"]).sum(0)
    assert np.abs(P - P0).max() <= n * len(pts) * 1e-16 * scale
    assert np.abs(st["F"] - np.eye(3)).max() > 1e-3  # it did deform (stress forces were active)


def test_elastic_block_gains_no_energy():
    """No gravity, no floor: an elastic block set vibrating (stretched 2 % along x, at rest).
    Kinetic + elastic energy never exceeds its initial value by more than symplectic Euler's
    energy oscillation, relative amplitude ~ w dt / 2 for a mode of frequency w; the block
    vibrates in its fundamental stretch mode w_1 = pi c_p / L, so the bound is
    E_0 (1 + w_1 dt / 2). APIC transfers only dissipate on top of that."""
    pts, vol = block((8, 4, 4), 0.02)
    E, nu = 2e4, 0.3
    m, s = make(pts, vol, MPMConfig(n_grid=32, margin=1.0), E=E, nu=nu, gravity=np.zeros(3))
    F0 = np.tile(np.diag([1.02, 1.0, 1.0]), (len(pts), 1, 1))
    x0 = m.x_rest.mean(0) + (pts - pts.mean(0)) @ F0[0].T
    s.set_state(0, x0, None, None, F0)
    dt = stable_dt(m, E, nu, cfl=0.1)  # w_1 dt / 2 = 0.04
    L = 8 * 0.02
    w1 = np.pi * m.wave_speed(E, nu) / L
    e0 = total_energy(m, {"x": x0, "v": np.zeros_like(x0), "F": F0}, E, nu, np.zeros(3))["total"]
    slot, energies = 0, []
    for _ in range(40):
        slot = run(s, 20, dt, slot)
        energies.append(total_energy(m, s.get_state(slot), E, nu, np.zeros(3))["total"])
    energies = np.array(energies)
    assert np.isfinite(energies).all()
    assert energies.max() <= e0 * (1 + w1 * dt / 2)
    assert energies[0] > 0.5 * e0  # the bound is checked while most of the energy is still there


def _drop_cube(floor_mode, floor_z=0.0, side=0.1, counts=8, frames=45, drop=0.03, dx_per_spacing=2.0):
    """A cube of side ``side`` (counts^3 particles, E = 1e5 Pa, nu = 0.3) released ``drop`` m above
    the floor and simulated for ``frames`` frames of 1/30 s at the CFL substep (v_max 1 m/s).
    Returns (model, final state, lowest particle centre per frame - floor_z (frames,), the
    substep dt)."""
    h = side / counts
    pts, vol = block((counts,) * 3, h, (0.0, 0.0, floor_z + drop))
    E, nu = 1e5, 0.3
    cfg = MPMConfig(n_grid=24, margin=0.4, floor_mode=floor_mode, dx_per_spacing=dx_per_spacing)
    m, s = make(pts, vol, cfg, floor=Floor(floor_z, 0.5), E=E, nu=nu)
    dt = stable_dt(m, E, nu, v_max=1.0)
    n_frame = int(np.ceil((1 / 30) / dt))
    dt = (1 / 30) / n_frame
    slot, zmin = 0, []
    for _ in range(frames):
        slot = run(s, n_frame, dt, slot)
        zmin.append(s.get_state(slot)["x"][:, 2].min() - floor_z)
    return m, s.get_state(slot), np.array(zmin), dt


@pytest.mark.parametrize("floor_z, dx_per_spacing", [(0.0, 2.0), pytest.param(-0.37, 1.0, marks=pytest.mark.slow)])
def test_floor_rest_height_and_penetration(floor_z, dx_per_spacing):
    """A 10 cm elastic cube (E = 1e5 Pa, nu = 0.3, rho = 1000 kg/m^3, 8^3 particles of spacing
    h = 1.25 cm; grid dx = 2 h, and a refined dx = 1.04 h, here with the floor off the origin)
    dropped from 3 cm comes to rest on the
    floor (floor_mode "contact", the default). Each particle's material reaches r = h / 2 below
    its centre; the floor is a spring k = kappa m / dt^2 per particle on the depth d of that
    material (kernels.floor_contact). Closed forms at rest:

    - contact depth: the contact forces carry the weight, sum_bottom k d_i = M g, so the bottom
      layer's mean depth is d = n g dt^2 / kappa (n = 8 particles per column): 0.19 mm here;
      tolerance 2 % of d (what the residual motion of a settling soft cube leaves, vmax < 5 mm/s);
    - rest height: the centre of mass at H/2 - d - rho g H^2 / (3 E) (a column under its own
      weight, strain rho g (H - z) / E); tolerance: the compression term itself (0.33 % of H),
      which covers its Poisson / friction / discretisation errors; both within the 2 % target;
    - penetration: no particle centre ever below the plane (the projection guard), and the
      material never deeper than the impact of one particle on its critically damped spring,
      v / omega = v dt / sqrt(kappa) with v = sqrt(2 g drop), plus d."""
    m, st, zmin, dt = _drop_cube("contact", floor_z, dx_per_spacing=dx_per_spacing)
    side, n, h = 0.1, 8, 0.1 / 8
    kappa = MPMConfig().contact_stiffness
    z = st["x"][:, 2] - floor_z
    bottom = np.argsort(z)[: n * n]
    d = float(np.mean(h / 2 - z[bottom]))
    d_closed = n * 9.81 * dt**2 / kappa
    assert d == pytest.approx(d_closed, rel=0.02)
    com = float((m.mass * z).sum() / m.mass.sum())
    squash = RHO * 9.81 * side**2 / (3 * 1e5)
    assert abs(com - (side / 2 - d_closed - squash)) <= squash
    assert abs(com - side / 2) <= 0.02 * side  # the rest-height target
    assert zmin.min() >= 0.0
    v_impact = np.sqrt(2 * 9.81 * 0.03)
    assert h / 2 - zmin.min() <= v_impact * dt / np.sqrt(kappa) + d_closed
    assert np.abs(st["v"]).max() < 5e-3  # at rest


def test_particle_floor_mode_sinks_into_its_grid_support():
    """floor_mode="particle" (positions projected onto the plane, the grid floor one cell
    down): the grid node holds the lowest particles only through the tail of their B-spline
    stencil, so the bottom layer is crushed until its stress times that small weight gradient
    carries the weight. Its centre of mass rests lower than the closed form by more than the
    contact floor's depth (measured 4.8 % of the size against 0.19 %), its bottom layer
    compressed well beyond the physical strain rho g H / E = 1 %."""
    m, st, _, dt = _drop_cube("particle")
    z = st["x"][:, 2]
    com = float((m.mass * z).sum() / m.mass.sum())
    closed = 0.05 - RHO * 9.81 * 0.1**2 / (3 * 1e5)
    assert closed - com > 0.02 * 0.1  # the defect the contact floor removes
    bottom = np.argsort(z)[:64]
    assert np.mean(st["F"][bottom, 2, 2]) < 1 - 3 * RHO * 9.81 * 0.1 / 1e5


def test_grid_floor_mode_keeps_the_stencil_gap():
    """floor_mode="grid" (the floor acts only on grid nodes at or below the plane) holds the
    particles off the floor by about the B-spline stencil reach (~1-1.5 cells): the
    behaviour the contact floor replaces, still reachable for reproducing older runs."""
    m, st, _, _ = _drop_cube("grid")
    gap = st["x"][:, 2].min()
    assert 0.9 * m.dx < gap < 1.5 * m.dx  # measured 1.09 cells


def _hanging_bar_drop(E, h=0.01, n_len=16, n_w=2):
    """Bar n_w x n_w x n_len particles (spacing h) hung from its top two layers (fixed),
    nu = 0, relaxed under gravity: returns (tip drop of the bottom layer, free length)."""
    pts, vol = block((n_w, n_w, n_len), h)
    fixed = pts[:, 2] > (n_len - 2) * h
    m, s = make(pts, vol, MPMConfig(n_grid=40, margin=0.3, dx_per_spacing=2.0), fixed=fixed, E=E, nu=0.0)
    dt = stable_dt(m, E, 0.0)
    st, _ = relax(s, m, dt, 6000)
    bottom = pts[:, 2] < h
    drop = float((pts[bottom, 2] - st["x"][bottom, 2]).mean())
    return drop, m


def test_static_deflection_scales_as_one_over_E():
    """A bar hanging under its own weight (nu = 0) stretches by delta = rho g L^2 / (2 E)
    (strain rho g (L - z) / E, linear elasticity). Doubling E halves the drop to the
    material nonlinearity, O(max strain) = rho g L / E = 1.4e-3 relative here, plus the
    relaxation residual; the absolute value matches rho g L^2 / (2 E) within the uncertain
    clamp: the fixed particles hold grid nodes up to one cell below them, so the free length
    is L to L - 2 dx."""
    E1 = 1e6
    d1, m = _hanging_bar_drop(E1)
    d2, _ = _hanging_bar_drop(2 * E1)
    assert d1 / d2 == pytest.approx(2.0, rel=0.01)
    L = 14 * 0.01  # 16 layers, the top two fixed
    exact_hi = RHO * 9.81 * L**2 / (2 * E1)
    exact_lo = RHO * 9.81 * (L - 2 * m.dx) ** 2 / (2 * E1)
    assert 0.9 * exact_lo <= d1 <= 1.1 * exact_hi


def _cantilever_tip(cells_across, L_over_b=6, b=0.04, E=2.5e7):
    """MPM cantilever (square b x b, length L, nu = 0) clamped by fixed particles over its
    first grid cell, relaxed under gravity; returns (tip deflection, Euler-Bernoulli
    w = rho g A L^4 / (8 E I) = 3 rho g L^4 / (2 E b^2))."""
    dx = b / cells_across
    h = dx / 2
    n_b = int(round(b / h))
    n_l = int(round(L_over_b * b / h))
    pts, vol = block((n_l + 2 * 2, n_b, n_b), h, (-4 * h, 0.0, 0.0))
    fixed = pts[:, 0] < 0.0  # clamp: the particles behind x = 0
    cfg = MPMConfig(n_grid=200, margin=0.15, dx_per_spacing=2.0, fixed_radius=0.5)
    m, s = make(pts, vol, cfg, fixed=fixed, E=E, nu=0.0)
    st, _ = relax(s, m, stable_dt(m, E, 0.0), 40000, tol_v=1e-6)
    L = L_over_b * b
    tip = pts[:, 0] > L - h
    w = float((pts[tip, 2] - st["x"][tip, 2]).mean())
    return w, 3 * RHO * 9.81 * L**4 / (2 * E * b**2)


@pytest.mark.slow
def test_cantilever_tip_converges_to_euler_bernoulli():
    """Static cantilever under its own weight (L/b = 6, deflection 0.5 % of L) against
    Euler-Bernoulli w = rho g A L^4 / (8 E I): 2 cells across is too coarse (measured -26 %,
    the beam locks), 3 and 4 cells across are within a few % (measured +0.3 %, -1.1 %).
    The error is not monotone past that: Timoshenko shear (+ ~ (b/L)^2 = 3 %) and the clamp, a
    band of held grid nodes whose edge moves with the grid, are of the same size; the bound
    is their sum."""
    errs = []
    for n in (2, 3, 4):
        w, w_eb = _cantilever_tip(n)
        errs.append(abs(w / w_eb - 1))
    assert errs[0] > max(errs[1], errs[2])
    assert max(errs[1], errs[2]) < 0.05
