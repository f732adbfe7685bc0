"""Reduced backward-Euler Newton solver: derivatives, closed forms, invariances, robustness."""
import numpy as np
import pytest

from gdcore.methods import Diverged
from gdgen.reduced_model import ReducedModel
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig, handle_index, handle_unindex
from gdgen.sim.synthetic import lattice_box, smooth_model, two_cube_model
from scenes.scene import Floor

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

G = np.array([0.0, 0.0, -9.81])


def _bar(E=(1e5, 0, 0, 0), J=4, n=(8, 3, 3), seed=0):
    X, v = lattice_box([0.2, 0.05, 0.05], list(n))
    return smooth_model(X, v, J, seed=seed, E=E)


def _cantilever(E=(3e4, 1e4, 1e4, 6e4)):
    """A soft anisotropic bar fixed at its -x end (sags visibly at dt = 1/30 s): (model, fixed)."""
    model = _bar(E=E)
    X = model.rest_points
    return model, X[:, 0] < X[:, 0].min() + 1e-9


@pytest.mark.parametrize("aniso", [False, True])
def test_step_energy_gradient_and_hessian_match_finite_differences(aniso):
    model = _bar(E=(2e4, 1e4, 3e4, 5e4) if aniso else (2e4, 0, 0, 0))
    X = model.rest_points
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    cfg = SolverConfig(project=0, damping=0.01)
    s = ReducedSolver(model, 1 / 30, fixed=fixed, floor=Floor(z=X[:, 2].min() + 0.01, friction=0.5), config=cfg)
    rng = np.random.default_rng(1)
    Zn = 0.02 * rng.standard_normal((3, s.K))
    ctx = s.make_context(Zn, 0.1 * rng.standard_normal((3, s.K)), s.external_load(G, 0.1 * rng.standard_normal(X.shape)))
    Z = Zn + 0.05 * rng.standard_normal((3, s.K))
    assert (ctx.lam_n > 0).any()  # some points in contact at the step start: friction is active
    e, g, H = s.step_energy(Z, ctx)
    h = 1e-6
    gfd = np.zeros(g.size)
    Hfd = np.zeros_like(H)
    for k in range(g.size):
        d = np.zeros(g.size)
        d[k] = h
        ep, gp, _ = s.step_energy(Z + d.reshape(Z.shape), ctx, order=1)
        em, gm, _ = s.step_energy(Z - d.reshape(Z.shape), ctx, order=1)
        gfd[k] = (ep - em) / (2 * h)
        Hfd[:, k] = (gp - gm).ravel() / (2 * h)
    # central differences, O(h^2) truncation; the floor penalty is C1 only (kink at contact) and
    # the Huber friction C1 at |u_T| = eps: no point sits within h of either kink for this draw
    np.testing.assert_allclose(g.ravel(), gfd, rtol=1e-5, atol=1e-6 * np.abs(g).max())
    np.testing.assert_allclose(H, Hfd, rtol=1e-5, atol=1e-6 * np.abs(H).max())


def test_handle_layout_matches_reduced_model_positions_and_F():
    model = _bar()
    rng = np.random.default_rng(2)
    z = 0.05 * rng.standard_normal((model.n_handles, 3, 4))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(n_cubature=10**6))
    Z = handle_index(z)
    np.testing.assert_allclose(handle_unindex(Z), z)
    np.testing.assert_allclose(s.positions(Z), model.positions(z), atol=1e-14)
    np.testing.assert_allclose(s.deformation_gradients(Z), model.deformation_gradient(z)[s.system.cub], atol=1e-13)
    # the evaluation's F: one GEMM [Z | I3] [G2; E] into the (3, C, 3) layout the kernels read
    el = s.elastic_term
    el.F_scratch[:] = np.nan
    el.fill_F(Z)
    np.testing.assert_allclose(el.F_scratch.transpose(1, 0, 2), s.deformation_gradients(Z), atol=1e-13)


@pytest.mark.parametrize("shape", [(7,), (3, 1000, 3), (39, 3000), (1, 1)])
def test_aligned_empty_is_cache_line_aligned_c_contiguous(shape):
    from gdgen.sim.system import aligned_empty

    for _ in range(8):  # several allocations: NumPy's own start addresses vary (16-byte aligned)
        a = aligned_empty(shape)
        assert a.shape == shape and a.dtype == np.float64 and a.flags.c_contiguous
        assert a.ctypes.data % 64 == 0


def test_free_fall_single_constant_handle_matches_backward_euler_closed_form():
    X, v = lattice_box([0.1, 0.1, 0.1], 4)
    n = len(X)
    model = ReducedModel(X, np.ones((n, 1)), np.zeros((n, 1, 3)), np.full(n, v), np.full(n, 1000 * v), np.zeros((n, 4)))
    dt, T = 1 / 30, 31
    v0 = np.array([0.3, -0.2, 1.0])
    s = ReducedSolver(model, dt)
    V0 = np.zeros((3, s.K))
    V0[:, 3] = v0  # b_0 velocity = rigid translation velocity
    Zs, _ = s.rollout(T, G, V0=V0)
    x = s.frames_to_points(Zs)
    t = np.arange(T) * dt
    exact = X[None] + v0 * t[:, None, None] + 0.5 * G * t[:, None, None] ** 2
    # backward Euler with constant acceleration: v_n = v0 + n h g, x_n = x0 + n h v0 + h^2 g n(n+1)/2
    # so x_n - x(t_n) = g h t_n / 2 exactly: the error bound |g| h t / 2 is attained, O(h).
    err = x - exact
    np.testing.assert_allclose(err, np.broadcast_to(0.5 * G * dt * t[:, None, None], err.shape), atol=1e-9)
    assert np.abs(err).max() <= 0.5 * np.linalg.norm(G) * dt * t[-1] * (1 + 1e-9)


def test_unloaded_body_at_rest_stays_at_rest():
    model = _bar(E=(1e5, 2e4, 2e4, 2e4))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(damping=0.01))
    Zs, _ = s.rollout(10, np.zeros(3))
    # rest is an exact equilibrium of the stable energy: nothing moves beyond round-off
    assert np.abs(s.frames_to_points(Zs) - model.rest_points).max() < 1e-12


def test_rigid_rotation_of_reduced_body_costs_no_elastic_energy():
    model = _bar(E=(1e5, 3e4, 3e4, 3e4))
    s = ReducedSolver(model, 1 / 30)
    rng = np.random.default_rng(3)
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.diag(r))
    R = R * np.linalg.det(R)
    z = np.zeros((model.n_handles, 3, 4))
    z[0, :, :3] = R - np.eye(3)
    z[0, :, 3] = rng.standard_normal(3)
    e, g, _ = s.elastic(handle_index(z), order=1)
    e_ref, _, _ = s.elastic(handle_index(0.01 * rng.standard_normal(z.shape)), order=0)
    assert abs(e) < 1e-12 * e_ref
    # and the rigid configuration is an equilibrium of the elastic term
    assert np.abs(g).max() < 1e-9 * 1e5 * model.volume.sum()


def test_newton_decreases_energy_every_accepted_iteration():
    model = _bar(E=(3e4, 1e4, 1e4, 6e4))
    X = model.rest_points
    s = ReducedSolver(model, 1 / 30, fixed=X[:, 0] < X[:, 0].min() + 1e-9, config=SolverConfig(damping=0.005))
    state, control = s.rest_state(), s.control(G)
    for _ in range(6):
        s.step(state, state, control, record_energy=True)
    assert len(s.stats.energy_traces) == 6
    for tr in s.stats.energy_traces:
        assert np.all(np.diff(tr) <= 1e-12 * np.abs(tr).max())
    assert s.stats.all_converged


@pytest.mark.parametrize("damping", [0.0, 0.02])
def test_hessian_reuse_solves_the_same_backward_euler_steps(damping):
    """Modified Newton (lagged elastic Hessian) minimises the same incremental potential: a
    rollout matches the fresh-Hessian one to the Newton tolerance, damped or not (the damping
    term is part of the energy, not of the solver's matrices). Each step stops
    once the mass-weighted RMS update is < tol * L = 1e-5 L; over 12 steps and a ~2x safety
    on the last (unmeasured) update the trajectories may differ by ~12 * 2 * 1e-5 L in RMS;
    per point (max) allow 10x that. It must also assemble fewer Hessians."""
    model, fixed = _cantilever()
    X = model.rest_points
    out = {}
    for reuse in (False, True):
        s = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(hessian_reuse=reuse, damping=damping))
        Zs, _ = s.rollout(13, G)
        out[reuse] = (s.frames_to_points(Zs), s.stats.hessian_assemblies, s)
        assert s.stats.all_converged
    (x0, n0, s0), (x1, n1, _) = out[False], out[True]
    L = s0.scale_len
    assert np.abs(x1 - x0).max() < 10 * 12 * 2 * 1e-5 * L
    assert (X[:, 2] - x0[-1, :, 2]).max() > 100 * 12 * 2 * 1e-5 * L  # the bar did sag: the test has teeth
    assert n1 < n0  # how many fewer depends on the motion: scripts/benchmark_sim.py measures it


@pytest.mark.parametrize("quasi_newton", ["bfgs", "lbfgs"])
def test_lbfgs_on_the_lagged_matrix_solves_the_same_steps_with_decreasing_energy(quasi_newton):
    """Secant (quasi-Newton) corrections of the lagged Newton matrix (on by default: the explicit
    BFGS inverse, or L-BFGS with 16 pairs) change only the direction; the damped rollout matches
    the fresh-Hessian one to the Newton tolerance (same bound as the reuse test), every accepted
    iterate lowers the step energy, and fewer Hessians are assembled than with the plain lagged
    matrix."""
    model, fixed = _cantilever()
    X = model.rest_points
    G13 = {}
    for name, cfg in (("fresh", SolverConfig(hessian_reuse=False, lbfgs=0, damping=0.02)),
                      ("lagged", SolverConfig(lbfgs=0, refresh_ratio=0.5, damping=0.02)),
                      ("lbfgs", SolverConfig(quasi_newton=quasi_newton, damping=0.02))):
        s = ReducedSolver(model, 1 / 30, fixed=fixed, config=cfg)
        state, control = s.rest_state(), s.control(G)
        Zs = [state.Z]
        for _ in range(12):
            s.step(state, state, control, record_energy=True)
            Zs.append(state.Z)
        assert s.stats.all_converged
        for tr in s.stats.energy_traces:
            assert all(b <= a + 1e-12 * abs(a) for a, b in zip(tr, tr[1:]))
        G13[name] = (s.frames_to_points(np.array(Zs)), s.stats.hessian_assemblies, s.scale_len)
    x0, _, L = G13["fresh"]
    x2, n2, _ = G13["lbfgs"]
    assert np.abs(x2 - x0).max() < 10 * 12 * 2 * 1e-5 * L
    assert n2 < G13["lagged"][1]


def test_order_one_gradient_path_matches_the_hessian_path():
    """elastic(order=1) (GEMM + stress kernel) and elastic(order=2) (per-point Hessian kernel)
    compute the same energy and gradient."""
    model = _bar(E=(3e4, 1e4, 2e4, 6e4))
    s = ReducedSolver(model, 1 / 30)
    Z = 0.05 * np.random.default_rng(5).standard_normal((3, s.K))
    e1, g1, _ = s.elastic(Z, 1)
    e2, g2, _ = s.elastic(Z, 2)
    assert abs(e1 - e2) <= 1e-12 * abs(e2)
    np.testing.assert_allclose(g1, g2, rtol=1e-11, atol=1e-12 * np.abs(g2).max())


def test_predictor_moves_the_newton_start_not_the_solution():
    """The constant-acceleration predictor only changes where Newton starts: a step continued
    with it equals the same step started from Z_n + h V_n to the Newton tolerance (both stop
    once the mass-weighted RMS update is < tol L, so they differ by <= ~2 tol L RMS; allow 3).
    What it saves in iterations is speed, measured by ``scripts/benchmark_sim.py --no-predictor``
    (J = 8 / 1000 points, 30 steps: 6.2 against 6.6 iterations per step), not asserted here."""
    model, fixed = _cantilever()
    s = ReducedSolver(model, 1 / 30, fixed=fixed)
    state, control = s.rest_state(), s.control(G)
    for _ in range(5):
        s.step(state, state, control)
    assert state.V_prev is not None
    Z, V = state.Z, state.V
    cont, plain = state.copy(), s.state(Z, V)   # plain: same Z, V, no previous velocity
    s.step(cont, cont, control)                 # continues the previous step: predictor used
    s.step(plain, plain, control)               # starts at Z_n + h V_n
    D = cont.Z - plain.Z
    rms = np.sqrt(np.sum((D @ s.M) * D) / s.mass.sum())
    assert rms < 3 * s.cfg.tol * s.scale_len
    assert np.sqrt(np.sum((V @ s.M) * V) / s.mass.sum()) * s.h > 100 * s.cfg.tol * s.scale_len  # it moves


@pytest.mark.parametrize("E", [1e2, 1e5, 1e9])
def test_no_nan_across_stiffness_range_at_dt_one_thirtieth(E):
    model = _bar(E=(E, 0.5 * E, 0.5 * E, 0.5 * E))
    X = model.rest_points
    s = ReducedSolver(model, 1 / 30, fixed=X[:, 0] < X[:, 0].min() + 1e-9, config=SolverConfig(max_iter=20))
    try:
        Zs, _ = s.rollout(6, G)
    except Diverged:  # allowed: reported, never silent
        return
    x = s.frames_to_points(Zs)
    assert np.isfinite(x).all()
    # the fixed end stays put; the free end sags at most as far as free fall would take it
    assert np.abs(x[:, s.fixed] - X[s.fixed]).max() < 1e-3 * s.scale_len
    assert (X[:, 2] - x[-1, :, 2]).max() <= 0.5 * 9.81 * (5 / 30) ** 2 + 9.81 * (1 / 30) * (5 / 30)


def test_divergence_is_raised_not_returned():
    model = _bar()
    s = ReducedSolver(model, 1 / 30)
    with pytest.raises(Diverged):
        s.rollout(3, np.array([0.0, 0.0, np.nan]))


def test_floor_stops_a_falling_body():
    X, v = lattice_box([0.1, 0.1, 0.1], 3, centre=(0, 0, 0.1))
    model = smooth_model(X, v, 2, E=(1e5, 0, 0, 0))
    s = ReducedSolver(model, 1 / 60, floor=Floor(z=0.0, friction=0.5))
    Zs, _ = s.rollout(40, G)
    x = s.frames_to_points(Zs)
    # static penetration of the penalty floor is g h^2 / c_floor per point (see solver docs)
    pen = 9.81 * (1 / 60) ** 2 / s.cfg.c_floor
    assert x[-1, :, 2].min() > -20 * pen - 1e-3
    assert x[-1, :, 2].min() < 0.01  # it did reach the floor


def test_two_cube_lateral_gravity_rotates_top_vertical_barely_moves():
    """Appendix two-cube: top cube stiff along z (anisotropic), soft in x-y."""
    model, fixed = two_cube_model(n_per_axis=6, E_iso=1e3, E_aniso=(1e3, 1e3, 1e9))
    top = ~fixed
    out = {}
    for name, g in (("lateral", [9.81, 0, 0]), ("vertical", [0, 0, -9.81])):
        s = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(damping=0.01))
        Zs, _ = s.rollout(15, g)
        x = s.frames_to_points(Zs)
        A = np.eye(3) + handle_unindex(Zs[-1])[1, :, :3]
        U, _, Vt = np.linalg.svd(A)
        Rm = U @ Vt
        out[name] = (np.linalg.norm(x[-1, top].mean(0) - model.rest_points[top].mean(0)),
                     np.degrees(abs(np.arctan2(Rm[1, 0], Rm[0, 0]))))
    d_lat, ang_lat = out["lateral"]
    d_ver, ang_ver = out["vertical"]
    assert ang_lat > 10.0          # the top cube turns about the vertical joint axis
    assert d_ver < 0.05 * d_lat    # vertical gravity barely moves it
    assert ang_ver < 1.0


@pytest.mark.parametrize("E", [1e2, 1e5, 1e9])
def test_compressed_start_is_bounded_or_reported(E):
    """A 30 % compressed start releases elastic energy; backward Euler must not create energy.
    Either the run stays within the mechanical-energy envelope or Diverged is raised."""
    model = _bar(E=(E, 0.5 * E, 0.5 * E, 0.5 * E))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(max_iter=20))
    z = np.zeros((model.n_handles, 3, 4))
    z[0, :, :3] = -0.3 * np.eye(3)
    Z0 = handle_index(z)
    Fext = s.external_load(G)
    e0 = s.mechanical_energy(Z0, np.zeros_like(Z0), Fext)
    try:
        Zs, Vs = s.rollout(8, G, Z0=Z0)
    except Diverged as exc:
        assert "energy" in str(exc) or "non-finite" in str(exc) or "left" in str(exc)
        return
    scale = max(abs(e0), model.mass.sum() * 9.81 * s.scale_len)
    e = [s.mechanical_energy(Z, V, Fext) for Z, V in zip(Zs, Vs)]
    assert np.isfinite(s.frames_to_points(Zs)).all()
    assert max(e) - e0 <= 10 * scale


@pytest.mark.parametrize("project,chunk", [(0, 128), (2, 128), (2, 16)])
def test_hessian_block_assembly_matches_a_slow_numpy_reference(project, chunk, monkeypatch):
    """The reduced elastic Hessian (one Taichi launch for the per-point Hessians' block entries,
    their contraction with dF/dZ in batched matmuls over chunks of points, one GEMM per chunk;
    chunk 16 over the 72 points: four full chunks and a partial one) equals
    sum_n vol_n G_n^T H_n G_n formed in NumPy from the per-point 9x9
    Hessians (exact for project 0; eigenvalue-clamped per point for project 2, which the
    analytic projection equals for an isotropic material). The kernel's output buffer is
    NaN-poisoned first, so an unwritten element fails."""
    from gdgen.sim.kernels import eval_points

    import gdgen.sim.elastic as elastic

    monkeypatch.setattr(elastic, "HESSIAN_CHUNK", chunk)
    model = _bar(E=(3e4, 0.0, 0.0, 0.0))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(n_cubature=120))
    sy, el = s.system, s.elastic_term
    assert len(sy.cub) == 72
    Z = 0.15 * np.random.default_rng(9).standard_normal((3, s.K))
    s.elastic_hessian(Z, project)  # allocates the scratch buffers, binds the kernel to them
    assert len(el.hessian_scratch) >= 1
    for buf in el.hessian_scratch:
        buf[:] = np.nan
    Hs = s.elastic_hessian(Z, project)
    F = s.deformation_gradients(Z)
    _, _, H = eval_points(F, el.mu, el.lam, el.alpha, sy.axes, True, 1)
    if project == 2:
        lam_, V = np.linalg.eigh(H)
        assert lam_.min() < -1e-6 * np.abs(lam_).max()  # the clamp matters at this deformation
        H = (V * np.maximum(lam_, 0.0)[:, None, :]) @ np.transpose(V, (0, 2, 1))
    H5 = H.reshape(-1, 3, 3, 3, 3)  # [n, a, b, c, d]
    ref = np.einsum("n,npb,nabcd,nqd->apcq", sy.cvol, sy.G, H5, sy.G).reshape(3 * s.K, 3 * s.K)
    np.testing.assert_allclose(Hs, ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_stiffness_scale_rebinds_the_prepared_kernels():
    """Energy, gradient and Hessian are linear in the moduli: after set_stiffness_scale(s) the
    prepared Taichi launches must see the new material rows (a stale binding would keep s = 1)."""
    model = _bar(E=(3e4, 1e4, 2e4, 6e4))
    s = ReducedSolver(model, 1 / 30)
    Z = 0.05 * np.random.default_rng(3).standard_normal((3, s.K))
    e1, g1, H1 = s.elastic(Z, 2)
    s.set_stiffness_scale(2.5)
    e2, g2, H2 = s.elastic(Z, 2)
    assert abs(e2 - 2.5 * e1) <= 1e-12 * abs(e2)
    np.testing.assert_allclose(g2, 2.5 * g1, rtol=1e-12, atol=1e-12 * np.abs(g2).max())
    np.testing.assert_allclose(H2, 2.5 * H1, rtol=1e-10, atol=1e-12 * np.abs(H2).max())


def _rotate(Z, R):
    """DOFs of x -> R x applied to the configuration Z (handle 0 is the constant handle, w = 1):
    R (X + Z h) = X + Z' h with Z' = R Z, plus R - I on the constant handle's linear part."""
    Zr = R @ Z
    Zr[:, :3] += R - np.eye(3)
    return Zr


def _damping_energy(s, Z, Zn, gamma):
    """gamma/(2h) sum_c D'_c at Z for a step from Zn: the damped minus the undamped step energy."""
    zeros = np.zeros_like(Zn)
    s.set_damping(0.0)
    e0 = s.step_energy(Z, s.make_context(Zn, zeros, zeros), order=0)[0]
    s.set_damping(gamma)
    e1 = s.step_energy(Z, s.make_context(Zn, zeros, zeros), order=0)[0]
    return e1 - e0


def test_damping_is_rayleigh_k0_near_rest_and_dissipates_nothing_under_rigid_motion():
    """Strain-rate damping: (a) for a small step from rest it is Rayleigh stiffness damping
    gamma/(2h) dZ^T K_0 dZ (K_0 the exact elastic Hessian at rest, stable Neo-Hookean +
    anisotropic) up to O(|dZ|) relative (S = sym dF + dF^T dF / 2); (b) a finite rigid rotation of
    a deformed, rotated configuration dissipates nothing (the Green strain does not change),
    where a lagged-stiffness damping dZ^T K dZ would not vanish."""
    model = _bar(E=(1e5, 2e4, 3e4, 5e4))
    gamma = 0.05
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(damping=gamma))
    rng = np.random.default_rng(12)
    K0 = s.elastic_hessian(np.zeros((3, s.K)), project=0)
    for eps in (1e-3, 1e-4):
        dZ = eps * rng.standard_normal((3, s.K))
        ref = 0.5 * (gamma / s.h) * float(dZ.ravel() @ K0 @ dZ.ravel())
        assert abs(_damping_energy(s, dZ, np.zeros_like(dZ), gamma) / ref - 1) < 30 * eps
    Zn = _rotate(0.05 * rng.standard_normal((3, s.K)), _rot_z(0.4))
    Zr = _rotate(Zn, _rot_xyz(rng))
    d_rigid = _damping_energy(s, Zr, Zn, gamma)
    d_strain = _damping_energy(s, Zn + 0.01 * rng.standard_normal(Zn.shape), Zn, gamma)
    assert d_strain > 0
    assert abs(d_rigid) < 1e-10 * d_strain


def _rot_z(t):
    c, s_ = np.cos(t), np.sin(t)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_xyz(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


def test_damping_slows_vibration_but_not_free_rotation():
    """Dynamics of the strain-rate damping. A stretched free bar released at dt = 1 ms vibrates
    axially (fundamental omega = pi sqrt(E/rho)/L ~ 160 rad/s): with gamma = 0.01 s the damping
    ratio is gamma omega / 2 ~ 0.8, so after 20 ms (~half a period) most of the energy the undamped
    run keeps (backward Euler alone: ~(1 + (omega dt)^2)^-20 ~ 0.6 of it for that mode) is gone:
    < 0.5 x (exp(-2 zeta omega t) ~ 0.01 for the fundamental alone; the bar's slower lateral
    content decays less; a damping that does nothing gives 1). A
    slowly spinning bar (1 rad/s, 1 s at dt = 1/30 s) keeps its kinetic energy: the only strain
    rate is the centrifugal stretch (rho omega^2 L^2 / E ~ 4e-4), whose elastic energy is ~5e-3
    of the kinetic energy, so damped and undamped runs differ by < 1e-2 relative. Newton
    tolerance 1e-8 L for the spin: at the default 1e-5 L, per-step errors (~tol / h in velocity)
    accumulate to ~1e-2 of the kinetic energy over 30 steps, the size of the effect tested."""
    model = _bar(E=(1e5, 0.0, 0.0, 0.0))
    X = model.rest_points
    c = X.mean(0)
    res = {}
    for gamma in (0.0, 0.01):
        s = ReducedSolver(model, 1e-3, config=SolverConfig(damping=gamma))
        Z0 = np.zeros((3, s.K))
        Z0[0, 0] = 0.02  # 2 % axial stretch of the constant handle (x-axis is the long axis)
        Z0[0, 3] = -0.02 * c[0]
        Zs, Vs = s.rollout(21, np.zeros(3), Z0=Z0)
        res[("vib", gamma)] = s.mechanical_energy(Zs[-1], Vs[-1], np.zeros_like(Z0))
        res[("vib0", gamma)] = s.mechanical_energy(Z0, np.zeros_like(Z0), np.zeros_like(Z0))
        s = ReducedSolver(model, 1 / 30, config=SolverConfig(damping=gamma, tol=1e-8))
        V0 = np.zeros((3, s.K))
        W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # 1 rad/s about z
        V0[:, :3] = W
        V0[:, 3] = -W @ c
        Zs, Vs = s.rollout(31, np.zeros(3), V0=V0)
        res[("spin", gamma)] = 0.5 * float(np.sum((Vs[-1] @ s.M) * Vs[-1]))
        res[("spin0", gamma)] = 0.5 * float(np.sum((V0 @ s.M) * V0))
    assert res[("vib", 0.01)] < 0.5 * res[("vib", 0.0)]
    assert res[("vib", 0.0)] > 0.3 * res[("vib0", 0.0)]  # undamped: only backward Euler's own loss (~0.6)
    assert abs(res[("spin", 0.01)] / res[("spin", 0.0)] - 1) < 1e-2
    assert res[("spin", 0.0)] > 0.9 * res[("spin0", 0.0)]  # the body did keep spinning


def test_lagged_matrix_does_not_stop_early_on_a_rotating_body():
    """A free bar spinning at 1 rad/s for 1 s (~57 deg) keeps the Newton matrix of its start for
    many steps (the default refreshes it only when an iteration doubles the gradient norm); the
    stop must still bound the distance to each step's minimiser (the iterates then converge
    linearly at rate rho, so the rest of the path is ~|d| / (1 - rho), not |d|): the rollout
    matches the fresh-Hessian Newton one within the reuse test's bound, 10 x 30 steps x 2 tol L
    per point (stopping at |d| < tol here drifted to ~15 % of the kinetic energy, ~3 mm)."""
    model = _bar(E=(1e5, 0.0, 0.0, 0.0))
    c = model.rest_points.mean(0)
    out = {}
    for reuse in (False, True):
        s = ReducedSolver(model, 1 / 30, config=SolverConfig(hessian_reuse=reuse))
        V0 = np.zeros((3, s.K))
        W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
        V0[:, :3] = W
        V0[:, 3] = -W @ c
        Zs, _ = s.rollout(31, np.zeros(3), V0=V0)
        out[reuse] = (s.frames_to_points(Zs), s.stats.hessian_assemblies)
        assert s.stats.all_converged
    L = s.scale_len
    assert np.abs(out[True][0] - out[False][0]).max() < 10 * 30 * 2 * 1e-5 * L
    assert out[True][1] < 10  # it did run on lagged matrices (the fresh run assembles ~60)


def test_cached_newton_inverse_follows_a_changed_damping():
    """Calibration changes ``cfg.damping`` between rollouts of one solver: the cached inverse of
    the Newton matrix A + H_el + gamma/h H_gn (free directions; H_el the lagged elastic Hessian,
    H_gn the Gauss-Newton Hessian of the strain-rate dissipation, both at the assembly state)
    must follow it, not keep the previous gamma's (a stale one is off by O(gamma/h) = O(1))."""
    from gdgen.sim.kernels import damping_gn_numpy

    model, fixed = _cantilever()
    s = ReducedSolver(model, 1 / 30, fixed=fixed)
    sy = s.system
    Fext = s.external_load(G)
    state = s.rest_state()
    s.step(state, state, s.control(G))
    Z, V = state.Z, state.V
    Q = np.kron(np.eye(3), s.basis)
    for gamma in (0.0, 0.3, 0.0):
        s.set_damping(gamma)
        ctx = s.make_context(Z, V, Fext)
        inv = np.tril(s.newton.inverse(ctx))
        inv = inv + np.tril(inv, -1).T
        ZH = s.newton.H_Z
        F = s.deformation_gradients(ZH)
        M = damping_gn_numpy(F, s.elastic_term.visc, sy.axes).reshape(-1, 3, 3, 3, 3)
        H_gn = np.einsum("n,npb,nabcd,nqd->apcq", sy.cvol, sy.G, M, sy.G).reshape(3 * s.K, 3 * s.K)
        Afull = ctx.A + s.elastic_hessian(ZH) + gamma / s.h * H_gn
        Ar = Q.T @ Afull @ Q
        n = len(Ar)
        Ar += 1e-12 * np.trace(Ar) / n * np.eye(n)  # the solver's regularising shift
        ref = np.linalg.inv(Ar)
        # two inverses of an SPD matrix: relative difference ~ n cond(Ar) eps, with the round-off of
        # forming Q^T A Q (the free basis need not be orthonormal) amplified by |Q|^2 |A| / |Ar|
        amp = max(1.0, np.linalg.norm(Q, 2) ** 2 * np.abs(Afull).max() / np.abs(Ar).max())
        err = np.abs(inv - ref).max() / np.abs(ref).max()
        assert err < n * np.linalg.cond(Ar) * np.finfo(float).eps * amp


def test_damping_gauss_newton_hessian_matches_the_exact_one_at_the_step_start_and_is_psd():
    """The Newton matrix's damping part: the Gauss-Newton Hessian of Q(S), S = (F^T F - C_n)/2,
    equals the exact Hessian of the dissipation (``damping_numpy``, itself FD-checked) where
    S = 0 (F = F_n: the S : d2S term vanishes), is PSD for any F, and the Taichi kernel adds
    gamma/h x it to the per-point blocks (assembly against the NumPy reference contraction)."""
    from gdgen.sim.kernels import damping_gn_numpy, damping_numpy, eval_points

    rng = np.random.default_rng(21)
    n = 12
    F = np.eye(3)[None] + 0.3 * rng.standard_normal((n, 3, 3))
    visc = np.abs(rng.standard_normal((n, 5))) * 1e4
    axes = _rot_xyz(rng)
    M = damping_gn_numpy(F, visc, axes)
    _, _, H_exact = damping_numpy(F, F, visc, axes)
    # damping_numpy's H is of sum_c D'_c (the dissipation without the 1/2): twice M
    np.testing.assert_allclose(H_exact, 2 * M, rtol=1e-10, atol=1e-10 * np.abs(M).max())
    assert np.linalg.eigvalsh(M).min() > -1e-9 * np.abs(M).max()
    model = _bar(E=(3e4, 1e4, 2e4, 5e4))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(n_cubature=120, warp_clusters=0))
    Z = 0.1 * rng.standard_normal((3, s.K))
    gh = 4.0
    sy, el = s.system, s.elastic_term
    el.fill_F(Z)
    Hs = el.hessian_at_F(project=0, gh=gh)
    Fz = s.deformation_gradients(Z)
    _, _, He = eval_points(Fz, el.mu, el.lam, el.alpha, sy.axes, True, 1)
    H5 = (He + gh * damping_gn_numpy(Fz, el.visc, sy.axes)).reshape(-1, 3, 3, 3, 3)
    ref = np.einsum("n,npb,nabcd,nqd->apcq", sy.cvol, sy.G, H5, sy.G).reshape(3 * s.K, 3 * s.K)
    np.testing.assert_allclose(Hs, ref, rtol=0, atol=1e-10 * np.abs(ref).max())
    assert np.abs(Hs - el.hessian_at_F(project=0)).max() > 1e-2 * np.abs(ref).max()  # the damping part matters


@pytest.mark.parametrize("bad", [{"quasi_newton": "newton"}, {"refresh_iter": 0}, {"refresh_ratio": 0.0},
                                 {"warp_clusters": -1}, {"warp_angle": -0.1}])
def test_invalid_solver_settings_are_rejected_by_name(bad):
    model = _bar()
    with pytest.raises(ValueError, match=next(iter(bad))):
        ReducedSolver(model, 1 / 30, config=SolverConfig(**bad))


def test_state_control_stepping_reproduces_the_rollout_and_its_stats():
    """The newton-style API (State, Control, step(state_in, state_out, control)) and simulate()
    run the same steps: stepping by hand from rest gives the rollout's DOFs bit for bit (both
    carry the previous velocity for the predictor), and the rollout's result carries its own
    statistics (steps, assemblies) separately from the solver's running totals."""
    model, fixed = _cantilever()
    forces = np.zeros_like(model.rest_points)
    forces[:, 1] = 1e-3
    a = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(damping=0.01))
    res = a.simulate(7, a.control(G, forces))
    assert res.diverged is None and res.Z.shape == (7, 3, a.K) and res.points.shape == (7, len(a.X), 3)
    np.testing.assert_array_equal(res.points, a.frames_to_points(res.Z))
    assert res.stats.n_steps == 6 and res.stats.summary() == a.newton_summary()
    b = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(damping=0.01))
    state, control = b.rest_state(), b.control(G, forces)
    Zs = [state.Z]
    for _ in range(6):
        rec = b.step(state, state, control)
        assert rec is b.stats.steps[-1]
        Zs.append(state.Z)
    np.testing.assert_array_equal(np.array(Zs), res.Z)
    np.testing.assert_array_equal(b.stats.iterations, res.stats.iterations)
    again = a.simulate(3, a.control(G, forces))
    assert again.stats.n_steps == 2 and a.stats.n_steps == 8


def test_diverged_rollout_can_report_instead_of_raising():
    model = _bar()
    s = ReducedSolver(model, 1 / 30)
    res = s.simulate(3, s.control(np.array([0.0, 0.0, np.nan])), raise_diverged=False)
    assert res.diverged is not None and "non-finite" in res.diverged
    assert len(res.Z) == 1  # only the start frame was completed
