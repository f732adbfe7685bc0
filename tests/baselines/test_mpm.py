"""MLS-MPM solver tests (small grids; see baselines/mpm): kernels vs NumPy reference, transfers,
driver, bounds. The closed-form physics cases are in tests/physics/test_mpm_physics.py."""
import math

import numpy as np
import pytest

from baselines.mpm import kernels as K
from baselines.mpm.config import MPMConfig
from baselines.mpm.mls_mpm import (MPMControl, MPMModel, MPMSolver, build_model, run_frames, total_energy)
from gdcore.methods import Diverged


def cube(n=5, side=0.1, lo=(0.0, 0.0, 0.0)):
    a = np.linspace(0, side, n)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3) + np.asarray(lo)


def manual_model(pts, shape=(10, 10, 10), dx=0.05, origin=(0.0, 0.0, 0.0), rho=1000.0, fixed=None,
                 floor_z=None, model="fixed_corotated"):
    N = len(pts)
    vol = np.full(N, (dx / 2) ** 3)
    fixed = np.zeros(N, bool) if fixed is None else fixed
    gf = np.zeros(shape, bool)
    return MPMModel(origin=np.asarray(origin, float), dx=dx, shape=shape, x_rest=pts.copy(), mass=rho * vol,
                    vol=vol, fixed=fixed, floor_z=floor_z, friction=0.5, model=model, bound=3, grid_fixed=gf)


def random_state(rng, N, lo, hi, stretch=0.1):
    x = rng.uniform(lo, hi, size=(N, 3))
    v = rng.normal(size=(N, 3))
    C = rng.normal(size=(N, 3, 3))
    F = np.eye(3) + stretch * rng.normal(size=(N, 3, 3))
    return x, v, C, F


def loaded_solver(m, E, nu, fext, state):
    """MPMSolver on model m with material (E Pa, nu), per-particle forces fext (N,3) N, no
    gravity, and slot 0 set to state = (x, v, C, F)."""
    s = MPMSolver(m)
    s.set_material(E, nu)
    s.set_control(MPMControl(np.zeros(3), fext))
    s.set_state(0, *state)
    return s


# ---------------------------------------------------------------- slow NumPy reference
def polar_R(F):
    U, _, Vt = np.linalg.svd(F)
    return U @ Vt


def ref_p2g(model, x, v, C, F, fext, E, nu, dt):
    """Loop-by-loop MLS-MPM P2G (Hu et al. 2018, eq. 29) with quadratic B-splines."""
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    gm = np.zeros(model.shape)
    gmv = np.zeros(model.shape + (3,))
    Fn = np.zeros_like(F)
    dx = model.dx
    for p in range(len(x)):
        Fp = (np.eye(3) + dt * C[p]) @ F[p]
        Fn[p] = Fp
        J = np.linalg.det(Fp)
        if model.model == "fixed_corotated":
            tau = 2 * mu * (Fp - polar_R(Fp)) @ Fp.T + lam * (J - 1) * J * np.eye(3)
        else:
            tau = mu * (Fp @ Fp.T - np.eye(3)) + lam * np.log(J) * np.eye(3)
        affine = -dt * model.vol[p] * 4 / dx**2 * tau + model.mass[p] * C[p]
        Xp = (x[p] - model.origin) / dx
        base = np.floor(Xp - 0.5).astype(int)
        fx = Xp - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
        for i in range(3):
            for j in range(3):
                for k in range(3):
                    off = np.array([i, j, k])
                    wt = w[i][0] * w[j][1] * w[k][2]
                    dpos = (off - fx) * dx
                    I = tuple(base + off)
                    gmv[I] += wt * (model.mass[p] * v[p] + dt * fext[p] + affine @ dpos)
                    gm[I] += wt * model.mass[p]
    return gm, gmv, Fn


@pytest.mark.parametrize("model_name", ["fixed_corotated", "neo_hookean"])
def test_p2g_matches_numpy_reference(model_name):
    rng = np.random.default_rng(1)
    N, dx = 12, 0.1
    m = manual_model(np.zeros((N, 3)), shape=(8, 8, 8), dx=dx, model=model_name)
    x, v, C, F = random_state(rng, N, 1.0 * dx, 6.0 * dx)
    fext = rng.normal(size=(N, 3))
    s = loaded_solver(m, 3e4, 0.35, fext, (x, v, C, F))
    dt = 1e-3
    gm, gmv, Fn = ref_p2g(m, x, v, C, F, fext, 3e4, 0.35, dt)
    for binned, diff in ((False, False), (True, False), (False, True)):  # atomic, CPU colour, split kernels
        s.set_state(0, x, v, C, F)
        s.p2g(0, 1, dt, binned=binned, differentiable=diff)
        g = s.grid_arrays()
        # both are the same float64 sums in a different order: agreement to rounding
        np.testing.assert_allclose(g["m"], gm, rtol=1e-12, atol=1e-14 * gm.max())
        np.testing.assert_allclose(g["mv"], gmv, rtol=1e-9, atol=1e-11 * np.abs(gmv).max())
        np.testing.assert_allclose(s.get_state(1)["F"], Fn, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("model_name", ["fixed_corotated", "neo_hookean"])
def test_binned_p2g_matches_atomic_p2g(model_name):
    """The CPU forward path (grid clear + bin sort + colour-scheduled scatter, no atomics) adds
    exactly the terms of the atomic scatter: equal up to float64 summation order. Particles fill
    several 4^3 bins and share nodes across bin borders, so a colouring error would show."""
    rng = np.random.default_rng(4)
    N, dx = 300, 0.05
    m = manual_model(np.zeros((N, 3)), shape=(16, 16, 16), dx=dx, model=model_name)
    state = random_state(rng, N, 3 * dx, 13 * dx)
    fext = rng.normal(size=(N, 3))
    s = loaded_solver(m, 3e4, 0.35, fext, state)
    dt = 1e-3
    s.p2g(0, 1, dt, binned=False)
    g0, F1 = s.grid_arrays(), s.get_state(1)["F"]
    gm, gmv = g0["m"], g0["mv"]
    s.grid_m.fill(np.nan)  # poisoned: the binned path must clear and write every node itself
    s.grid_mv.fill(np.nan)
    s.p2g(0, 1, dt, binned=True)
    g1 = s.grid_arrays()
    np.testing.assert_allclose(g1["m"], gm, rtol=1e-12, atol=1e-14 * gm.max())
    np.testing.assert_allclose(g1["mv"], gmv, rtol=1e-9, atol=1e-11 * np.abs(gmv).max())
    np.testing.assert_array_equal(s.get_state(1)["F"], F1)


def test_polar_rotation_matches_svd():
    """The Newton polar factor equals U V^T of the SVD for det F > 0."""
    ti = K.ti
    rng = np.random.default_rng(2)
    Fs = np.eye(3) + 0.4 * rng.normal(size=(64, 3, 3))
    Fs = Fs[np.linalg.det(Fs) > 0.1]
    arr = ti.ndarray(K.mat3, (len(Fs),))
    out = ti.ndarray(K.mat3, (len(Fs),))
    arr.from_numpy(Fs)

    @ti.kernel
    def run(a: K.CM, o: K.CM):
        for i in range(a.shape[0]):
            o[i] = K.polar_rotation(a[i])

    run(arr, out)
    np.testing.assert_allclose(out.to_numpy(), np.stack([polar_R(F) for F in Fs]), atol=1e-12)


def test_polar_adjoint_matches_central_differences():
    """K.polar_adjoint (the closed-form gradient through R = polar(F)) vs central differences
    of L = <G, polar(F)> computed with the SVD: h = 1e-6 gives truncation h^2 |d3R|/6 ~ 1e-12
    and round-off ~1e-16 / h = 1e-10, so agreement to 1e-8 of the gradient's scale."""
    ti = K.ti
    rng = np.random.default_rng(5)
    Fs = np.eye(3) + 0.4 * rng.normal(size=(32, 3, 3))
    Fs = Fs[np.linalg.det(Fs) > 0.1]
    n = len(Fs)
    G = rng.normal(size=(n, 3, 3))
    F = ti.ndarray(K.mat3, (1, n))
    F.from_numpy(Fs[None])
    R = ti.ndarray(K.mat3, (n,))
    gR = ti.ndarray(K.mat3, (n,))
    gR.from_numpy(G)
    gF = ti.ndarray(K.mat3, (1, n))
    gF.fill(0.0)
    K.polar_factor(0, F, R)
    K.polar_adjoint(0, F, R, gR, gF)
    an = gF.to_numpy()[0]
    h = 1e-6
    fd = np.zeros_like(an)
    for i in range(3):
        for j in range(3):
            E = np.zeros((3, 3))
            E[i, j] = h
            fd[:, i, j] = [((polar_R(Fp + E) - polar_R(Fp - E)) * Gp).sum() / (2 * h) for Fp, Gp in zip(Fs, G)]
    np.testing.assert_allclose(an, fd, atol=1e-8 * np.abs(fd).max())


def _central_difference(loss, arr, base, index, h):
    """(L(base + h e) - L(base - h e)) / 2h for one entry ``index`` of the ndarray ``arr``."""
    vals = []
    for sign in (1.0, -1.0):
        a = base.copy()
        a[index] += sign * h
        arr.from_numpy(a)
        vals.append(loss())
    arr.from_numpy(base)
    return (vals[0] - vals[1]) / (2 * h)


def test_transfer_adjoints_match_central_differences():
    """K.p2g_scatter_adjoint and K.g2p_gather_adjoint (written-out adjoints of the B-spline
    transfers) vs central differences of L = <W, outputs>: the transfers are linear in the
    transferred quantities and quadratic polynomials in the particle position within a cell,
    so with h = 1e-6 the truncation error is ~0 and round-off ~1e-16 |L| / h: rtol 1e-6."""
    ti = K.ti
    rng = np.random.default_rng(6)
    N, n, h = 6, 8, 1e-6
    x = ti.ndarray(K.vec3, (2, N))
    X0 = rng.uniform(0.25, 0.55, (2, N, 3))  # metres, dx = 0.1: every stencil inside the 8^3 grid
    x.from_numpy(X0)
    o, inv_dx = K.vec3(0, 0, 0), 10.0
    # gather: L = <Wv, v_p> + <WC, C_p> as a function of x_p and the grid velocities
    gv = ti.ndarray(K.vec3, (n, n, n))
    GV0 = rng.normal(size=(n, n, n, 3))
    gv.from_numpy(GV0)
    vo, Co = ti.ndarray(K.vec3, (N,)), ti.ndarray(K.mat3, (N,))
    Wv, WC = rng.normal(size=(N, 3)), rng.normal(size=(N, 3, 3))

    def gather_loss():
        K.g2p_gather(0, x, gv, o, inv_dx, vo, Co)
        return float((vo.to_numpy() * Wv).sum() + (Co.to_numpy() * WC).sum())

    gvo, gCo = ti.ndarray(K.vec3, (N,)), ti.ndarray(K.mat3, (N,))
    gvo.from_numpy(Wv)
    gCo.from_numpy(WC)
    gx, ggv = ti.ndarray(K.vec3, (2, N)), ti.ndarray(K.vec3, (n, n, n))
    gx.fill(0.0)
    ggv.fill(0.0)
    K.g2p_gather_adjoint(0, x, gv, o, inv_dx, gvo, gCo, gx, ggv)
    ax, ag = gx.to_numpy(), ggv.to_numpy()
    for idx in [(0, 0, 0), (0, 2, 1), (0, 5, 2)]:
        assert ax[idx] == pytest.approx(_central_difference(gather_loss, x, X0, idx, h), rel=1e-6, abs=1e-9)
    assert np.abs(ax[1]).max() == 0.0  # slot 1 is not read
    for node in map(tuple, np.argwhere(np.abs(ag).sum(-1) > 0)[:4]):
        idx = node + (1,)
        assert ag[idx] == pytest.approx(_central_difference(gather_loss, gv, GV0, idx, h), rel=1e-6, abs=1e-9)
    # scatter: L = <Wg, grid momentum> + <Wm, grid mass> as a function of x_p, mom_p, affine_p
    mass = ti.ndarray(ti.f64, (N,))
    mass.from_numpy(rng.uniform(1, 2, N))
    mom, aff = ti.ndarray(K.vec3, (N,)), ti.ndarray(K.mat3, (N,))
    M0, A0 = rng.normal(size=(N, 3)), rng.normal(size=(N, 3, 3))
    mom.from_numpy(M0)
    aff.from_numpy(A0)
    gmv, gm = ti.ndarray(K.vec3, (n, n, n)), ti.ndarray(ti.f64, (n, n, n))
    Wg, Wm = rng.normal(size=(n, n, n, 3)), rng.normal(size=(n, n, n))

    def scatter_loss():
        gmv.fill(0.0)
        gm.fill(0.0)
        K.p2g_scatter(0, x, mass, mom, aff, o, inv_dx, gmv, gm)
        return float((gmv.to_numpy() * Wg).sum() + (gm.to_numpy() * Wm).sum())

    g_gmv, g_gm = ti.ndarray(K.vec3, (n, n, n)), ti.ndarray(ti.f64, (n, n, n))
    g_gmv.from_numpy(Wg)
    g_gm.from_numpy(Wm)
    gx.fill(0.0)
    g_mom, g_aff = ti.ndarray(K.vec3, (N,)), ti.ndarray(K.mat3, (N,))
    g_mom.fill(0.0)
    g_aff.fill(0.0)
    K.p2g_scatter_adjoint(0, x, mass, mom, aff, o, inv_dx, g_gmv, g_gm, gx, g_mom, g_aff)
    ax, am, aa = gx.to_numpy(), g_mom.to_numpy(), g_aff.to_numpy()
    for idx in [(0, 0, 0), (0, 3, 1), (0, 5, 2)]:
        assert ax[idx] == pytest.approx(_central_difference(scatter_loss, x, X0, idx, h), rel=1e-6, abs=1e-9)
    for idx in [(1, 0), (4, 2)]:
        assert am[idx] == pytest.approx(_central_difference(scatter_loss, mom, M0, idx, h), rel=1e-6, abs=1e-9)
    for idx in [(1, 0, 2), (3, 2, 1)]:
        assert aa[idx] == pytest.approx(_central_difference(scatter_loss, aff, A0, idx, h), rel=1e-6, abs=1e-9)


def test_transfers_conserve_mass_and_momentum():
    """sum_i m_i = sum_p m_p and sum_i m_i v_i = sum_p m_p v_p + dt sum f_p (partition of unity
    and sum_i w_ip (x_i - x_p) = 0 of the quadratic B-spline kill the APIC/stress terms);
    G2P returns the grid momentum to the particles exactly (no gravity, no boundary active)."""
    rng = np.random.default_rng(3)
    N, dx = 40, 0.05
    m = manual_model(np.zeros((N, 3)), shape=(16, 16, 16), dx=dx)
    x, v, C, F = random_state(rng, N, 5 * dx, 11 * dx)
    f = rng.normal(size=(N, 3))
    s = loaded_solver(m, 1e4, 0.3, f, (x, v, C, F))
    dt = 1e-4
    s.step(0, 1, None, dt)
    gm, gp = s.grid_totals()
    P0 = (m.mass[:, None] * v).sum(0)
    scale = np.abs(m.mass[:, None] * v).sum()
    assert gm == pytest.approx(m.mass.sum(), rel=1e-12)
    np.testing.assert_allclose(gp, P0 + dt * f.sum(0), atol=1e-12 * scale)
    v1 = s.get_state(1)["v"]
    np.testing.assert_allclose((m.mass[:, None] * v1).sum(0), gp, atol=1e-12 * scale)


def test_run_frames_free_fall_within_substep_error():
    """The frame driver (CFL substeps) on a floor-less scene follows the closed form within g t dt_sub / 2."""
    pts = cube(4, 0.1, (0.0, 0.0, 0.0))
    cfg = MPMConfig(n_grid=48, margin=3.0)
    m = build_model(pts, np.full(len(pts), 0.04), np.full(len(pts), 4e-5), np.zeros(len(pts), bool), cfg)
    s = MPMSolver(m)
    times = np.arange(6) / 30.0
    X, _, st = run_frames(s, {"x": pts}, times, 0.0, MPMControl(np.array([0, 0, -9.81])), 1e4, 0.3, cfg)
    dt_max = max(np.diff(times)) / (st["substeps"] / (len(times) - 1)) * 1.0
    for k, t in enumerate(times):
        dev = np.abs(X[k] - (pts + 0.5 * np.array([0, 0, -9.81]) * t * t)).max()
        # per-frame substep counts may differ slightly: bound with the largest substep, x2 margin
        assert dev <= 9.81 * t * dt_max + 1e-12


def test_elastic_cube_on_floor_no_energy_gain_and_settles():
    """Drop an elastic cube on a frictional floor: the total energy (kinetic + gravity +
    elastic) never exceeds its initial value by more than 1% of the initial mechanical
    energy above the floor (explicit MPM time discretisation O(dt) error, grid transfers are
    dissipative), and it settles: the mean kinetic energy over the last 0.5 s is below 3% of
    that energy and below a third of the mean over the first 0.5 s (the soft cube still
    jiggles, so an instantaneous value would prove nothing)."""
    pts = cube(6, 0.1, (0.0, 0.0, 0.05))
    cfg = MPMConfig(n_grid=24, margin=0.4, max_substeps=60)

    class Fl:
        z, friction = 0.0, 0.5

    vol = np.full(len(pts), (0.1 / 5) ** 3)
    m = build_model(pts, 1000 * vol, vol, np.zeros(len(pts), bool), cfg, floor=Fl())
    s = MPMSolver(m)
    E, nu, g = 2e4, 0.3, np.array([0, 0, -9.81])
    times = np.arange(46) / 30.0
    s.set_material(E, nu)
    energies, kinetic = [], []
    state = {"x": pts}
    t0 = 0.0
    for k in range(1, len(times)):
        run_frames(s, state, times[k - 1:k + 1], t0, MPMControl(g), E, nu, cfg)
        state = s.get_state(s.last_slot)
        t0 = times[k]
        en = total_energy(m, state, E, nu, g)
        energies.append(en["total"])
        kinetic.append(en["kinetic"])
    e0 = total_energy(m, {"x": pts, "v": np.zeros_like(pts), "F": np.tile(np.eye(3), (len(pts), 1, 1))}, E, nu, g)
    e_rest = -float((m.mass * ((pts - [0, 0, 0.05]) @ g)).sum())  # same cube resting at z = 0
    mech = e0["total"] - e_rest
    assert max(energies) <= e0["total"] + 0.01 * mech
    ke_late, ke_early = np.mean(kinetic[-15:]), np.mean(kinetic[:15])
    assert ke_late <= 0.03 * mech and ke_late < ke_early / 3
    assert state["x"][:, 2].min() > -m.dx  # did not fall through the floor


def test_particles_shot_out_stay_in_bounds_and_finite():
    rng = np.random.default_rng(4)
    pts = cube(4, 0.1, (0.2, 0.2, 0.2))
    m = manual_model(pts, shape=(12, 12, 12), dx=0.05)
    s = MPMSolver(m)
    s.set_material(1e4, 0.3)
    s.set_control(MPMControl(np.array([0, 0, -9.81])))
    s.set_state(0, pts, 200.0 * rng.normal(size=pts.shape))
    slot = 0
    for _ in range(50):
        s.step(slot, 1 - slot, None, 1e-3)
        slot = 1 - slot
    st = s.get_state(slot)
    lo, hi = m.interior()
    assert np.isfinite(st["x"]).all() and np.isfinite(st["v"]).all()
    assert (st["x"] >= lo - 1e-12).all() and (st["x"] <= hi + 1e-12).all()
    # NaN input positions must not write out of bounds either
    bad = pts.copy()
    bad[0] = np.nan
    bad[1] = 1e9
    s.set_state(0, bad)
    s.step(0, 1, None, 1e-3)
    x1 = s.positions(1)
    assert (x1 >= lo - 1e-12).all() and (x1 <= hi + 1e-12).all()


def test_fixed_particles_stay_put():
    a = np.linspace(0, 0.3, 16)
    pts = np.stack([a, np.zeros_like(a), np.zeros_like(a)], 1) + [0.0, 0.0, 0.3]
    pts = np.concatenate([pts, pts + [0, 0.02, 0], pts + [0, 0, 0.02], pts + [0, 0.02, 0.02]])
    fixed = pts[:, 0] < 0.03
    cfg = MPMConfig(n_grid=32, margin=1.0)
    vol = np.full(len(pts), 0.02**3)
    m = build_model(pts, 1000 * vol, vol, fixed, cfg)
    s = MPMSolver(m)
    X, _, _ = run_frames(s, {"x": pts}, np.arange(6) / 30, 0.0, MPMControl(np.array([0, 0, -9.81])), 2e4, 0.3, cfg)
    np.testing.assert_array_equal(X[:, fixed], np.broadcast_to(pts[fixed], X[:, fixed].shape))
    assert (X[-1, ~fixed, 2] < pts[~fixed, 2] - 1e-3).any()  # the free end sags


def test_substeps_follow_cfl():
    pts = cube(4, 0.1)
    cfg = MPMConfig(cfl=0.4, max_substeps=1000)
    m = build_model(pts, np.full(len(pts), 0.04), np.full(len(pts), 4e-5), np.zeros(len(pts), bool), cfg)
    E, nu, vmax, span = 1e5, 0.3, 2.0, 1 / 30
    n = m.substeps(E, nu, vmax, span, cfg)
    c = math.sqrt(E * (1 - nu) / ((1 + nu) * (1 - 2 * nu)) / 1000.0)
    assert span / n <= cfg.cfl * m.dx / (vmax + c) + 1e-15 < span / (n - 1)
    E_cap = m.max_stable_E(nu, vmax, span, MPMConfig(max_substeps=10))
    assert m.substeps(E_cap * 0.999, nu, vmax, span, MPMConfig(max_substeps=10_000)) <= 10


def test_step_above_cfl_bound_raises_unless_allowed():
    """A frame whose CFL count exceeds max_substeps must stop with Diverged (an explicit step
    above the bound drifts without turning non-finite); over_cfl="allow" runs it and counts it."""
    pts = cube(4, 0.1) + [0.0, 0.0, 0.3]
    vol = np.full(len(pts), 4e-5)
    E, nu, span = 1e6, 0.3, 1 / 30
    cfg = MPMConfig(max_substeps=4)
    m = build_model(pts, 1000 * vol, vol, np.zeros(len(pts), bool), cfg)
    need = m.cfl_substeps(E, nu, 0.0, span, cfg)
    assert need > cfg.max_substeps  # the case under test
    times = np.arange(3) * span
    with pytest.raises(Diverged, match=f"needs {need} substeps for the CFL bound"):
        run_frames(MPMSolver(m), {"x": pts}, times, 0.0, MPMControl(np.zeros(3)), E, nu, cfg)
    allow = MPMConfig(max_substeps=4, over_cfl="allow")
    _, _, st = run_frames(MPMSolver(m), {"x": pts}, times, 0.0, MPMControl(np.zeros(3)), E, nu, allow)
    assert st["frames_over_cfl"] == 2 and st["max_per_frame"] == 4


def test_future_deformation_estimate_exact_for_affine_and_bounded_at_a_hinge():
    """The future start F is a kNN least-squares gradient: exact for an affine motion, and
    across a hinge (one block still, the other rotated 90 deg) its principal stretches stay in
    [1/1.5, 1.5] (unclamped they reach ~4.4 here) so MPM does not start from spurious stress."""
    from baselines.mpm.common import estimate_deformation

    rng = np.random.default_rng(0)
    X = rng.uniform(size=(400, 3))
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.0, 0.0, 1.05]])
    np.testing.assert_allclose(estimate_deformation(X, X @ A.T + 0.3, 12), np.broadcast_to(A, (400, 3, 3)), atol=1e-5)
    moving = X[:, 0] > 0.5
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    x = X.copy()
    x[moving] = (X[moving] - [0.5, 0.0, 0.0]) @ R.T + [0.5, 0.0, 0.0]
    s = np.linalg.svd(estimate_deformation(X, x, 12), compute_uv=False)
    assert s.max() <= 1.5 + 1e-9 and s.min() >= 1 / 1.5 - 1e-9
