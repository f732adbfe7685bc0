"""Taichi per-point kernels: energy vs NumPy/Torch references, stress/Hessian vs finite
differences, PSD projection, rigid-motion invariance."""
import numpy as np
import pytest

from gdgen.sim.kernels import energy_density_numpy, eval_points

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")


def _random_inputs(n=40, seed=0, scale=0.3):
    rng = np.random.default_rng(seed)
    F = np.eye(3) + scale * rng.standard_normal((n, 3, 3))
    mu = rng.uniform(1e3, 1e5, n)
    lam = rng.uniform(1e3, 1e5, n)
    alpha = rng.uniform(0, 1e5, (n, 3))
    axes, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return F, mu, lam, alpha, axes


def _rot(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


@pytest.mark.parametrize("stable", [True, False])
def test_energy_matches_numpy_reference(stable):
    F, mu, lam, alpha, axes = _random_inputs()
    psi, _, _ = eval_points(F, mu, lam, alpha, axes, stable, 0)
    ref = energy_density_numpy(F, mu, lam, alpha, axes, stable)
    # both are the same closed form in f64: agreement to round-off
    np.testing.assert_allclose(psi, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_energy_matches_torch_training_energy():
    torch = pytest.importorskip("torch")
    energy = pytest.importorskip("gdgen.fit.energy")
    rng = np.random.default_rng(3)
    n, nu = 50, 0.3
    F = np.eye(3) + 0.3 * rng.standard_normal((n, 3, 3))
    E = rng.uniform(1e3, 1e6, (n, 4))
    axes = np.eye(3)
    from gdgen.sim.kernels import lame

    mu, lam, alpha = lame(E[:, 0], E[:, 1:], nu)
    # stable=False is exactly the paper's W_total used in training
    psi, P, _ = eval_points(F, mu, lam, alpha, axes, False, 0)
    Ft = torch.tensor(F, dtype=torch.float64)
    W = energy.energy_density(Ft, torch.tensor(E), nu, torch.tensor(axes)).numpy()
    np.testing.assert_allclose(psi, W, rtol=1e-10, atol=1e-10 * np.abs(W).max())
    if hasattr(energy, "piola"):
        Pt = energy.piola(Ft, torch.tensor(E), nu, torch.tensor(axes)).numpy()
        np.testing.assert_allclose(P, Pt, rtol=1e-9, atol=1e-9 * np.abs(Pt).max())


@pytest.mark.parametrize("stable", [True, False])
@pytest.mark.parametrize("aniso", [False, True])
def test_stress_and_hessian_match_finite_differences(stable, aniso):
    F, mu, lam, alpha, axes = _random_inputs(n=20, seed=1)
    if not aniso:
        alpha = np.zeros_like(alpha)
    psi, P, H = eval_points(F, mu, lam, alpha, axes, stable, 1)
    h = 1e-6
    Pfd = np.zeros_like(P)
    Hfd = np.zeros_like(H)
    for a in range(3):
        for b in range(3):
            d = np.zeros((3, 3))
            d[a, b] = h
            ep, Pp, _ = eval_points(F + d, mu, lam, alpha, axes, stable, 0)
            em, Pm, _ = eval_points(F - d, mu, lam, alpha, axes, stable, 0)
            Pfd[:, a, b] = (ep - em) / (2 * h)
            Hfd[:, :, 3 * a + b] = ((Pp - Pm) / (2 * h)).reshape(-1, 9)
    # central differences: truncation O(h^2 |W'''|) plus round-off O(eps |W| / h) ~ 1e-8 relative
    np.testing.assert_allclose(P, Pfd, rtol=1e-6, atol=1e-6 * np.abs(P).max())
    np.testing.assert_allclose(H, Hfd, rtol=1e-6, atol=1e-6 * np.abs(H).max())
    np.testing.assert_allclose(H, np.transpose(H, (0, 2, 1)), atol=1e-12 * np.abs(H).max())


def test_projected_hessian_is_psd():
    F, mu, lam, alpha, axes = _random_inputs(n=200, seed=2, scale=0.6)
    _, _, H = eval_points(F, mu, lam, alpha, axes, True, 1)
    assert np.linalg.eigvalsh(H).min() < 0  # the exact Hessian is indefinite somewhere
    _, _, H2 = eval_points(F, mu, lam, alpha, axes, True, 2)
    ev = np.linalg.eigvalsh(H2)
    assert ev.min() >= -1e-9 * np.abs(ev).max()


def test_analytic_projection_equals_eigen_clamp_for_isotropic_part():
    F, mu, lam, _, axes = _random_inputs(n=200, seed=6, scale=0.6)
    alpha = np.zeros((len(F), 3))
    _, _, H = eval_points(F, mu, lam + mu, alpha, axes, True, 1)
    w, V = np.linalg.eigh(H)
    Hc = (V * np.maximum(w, 0)[:, None, :]) @ np.transpose(V, (0, 2, 1))
    _, _, H2 = eval_points(F, mu, lam + mu, alpha, axes, True, 2)
    # same matrix up to the f64 accuracy of the per-point eigen-solves (~1e-12 relative)
    np.testing.assert_allclose(H2, Hc, atol=1e-9 * np.abs(Hc).max())


def test_rigid_rotation_costs_no_energy_and_rest_is_stress_free():
    rng = np.random.default_rng(4)
    n = 30
    R = np.stack([_rot(rng) for _ in range(n)])
    _, mu, lam, alpha, axes = _random_inputs(n=n, seed=5)
    for stable in (True, False):
        psi, _, _ = eval_points(R, mu, lam, alpha, axes, stable, 0)
        assert np.abs(psi).max() < 1e-9 * mu.max()
    # stable form: F = I is an equilibrium (P = 0); the paper's form has P = mu I there
    _, P, _ = eval_points(np.tile(np.eye(3), (n, 1, 1)), mu, lam, alpha, axes, True, 0)
    assert np.abs(P).max() < 1e-9 * mu.max()
    _, P0, _ = eval_points(np.tile(np.eye(3), (n, 1, 1)), mu, lam, alpha, axes, False, 0)
    np.testing.assert_allclose(P0, mu[:, None, None] * np.eye(3)[None], rtol=1e-12, atol=1e-12 * mu.max())


@pytest.mark.parametrize("stable", [True, False])
def test_stress_eval_gemm_layout_matches_point_eval(stable):
    """The solver's order-1 kernel (F in [a, n, b] layout, volume-weighted stress out) equals
    the per-point kernel on random inputs; outputs are NaN-poisoned first so an unwritten
    element fails."""
    from gdgen.sim.kernels import stress_eval

    F, mu, lam, alpha, axes = _random_inputs(n=57, seed=3)
    vol = np.random.default_rng(4).uniform(1e-6, 1e-4, len(F))
    psi, P, _ = eval_points(F, mu, lam, alpha, axes, stable, 0)
    mat = np.ascontiguousarray(np.column_stack([vol, mu, lam, alpha]))
    F3 = np.ascontiguousarray(F.transpose(1, 0, 2))
    Pv = np.full((3, len(F), 3), np.nan)
    out = np.full(1, np.nan)
    stress_eval(F3, mat, np.ascontiguousarray(axes), float(stable), Pv, out)
    # same formulas, different summation order: agreement to a few ulps of the largest term
    np.testing.assert_allclose(out[0], vol @ psi, rtol=1e-12, atol=1e-12 * float(np.abs(vol * psi).sum()))
    np.testing.assert_allclose(Pv.transpose(1, 0, 2), vol[:, None, None] * P, rtol=1e-13,
                               atol=1e-13 * float(np.abs(vol[:, None, None] * P).max()))


def _viscous_inputs(n, seed):
    rng = np.random.default_rng(seed)
    F = np.eye(3) + 0.3 * rng.standard_normal((n, 3, 3))
    Fn = np.eye(3) + 0.3 * rng.standard_normal((n, 3, 3))
    visc = rng.uniform(1e-2, 1.0, (n, 5))
    axes, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    return F, Fn, visc, np.ascontiguousarray(axes.T)


def test_damping_reference_derivatives_match_finite_differences():
    """damping_numpy's gradient and Hessian of D'(F; F_n) against central differences
    (O(h^2) truncation on a quartic polynomial: h = 1e-6 leaves ~1e-9 relative)."""
    from gdgen.sim.kernels import damping_numpy

    F, Fn, visc, axes = _viscous_inputs(6, 11)
    D, P, H = damping_numpy(F, Fn, visc, axes)
    h = 1e-6
    for k in range(9):
        d = np.zeros(9)
        d[k] = h
        Dp, Pp, _ = damping_numpy(F + d.reshape(3, 3), Fn, visc, axes)
        Dm, Pm, _ = damping_numpy(F - d.reshape(3, 3), Fn, visc, axes)
        np.testing.assert_allclose(P.reshape(-1, 9)[:, k], (Dp - Dm) / (2 * h), rtol=1e-6, atol=1e-8 * np.abs(P).max())
        np.testing.assert_allclose(H[:, :, k], (Pp - Pm).reshape(-1, 9) / (2 * h), rtol=1e-6,
                                   atol=1e-8 * np.abs(H).max())


def test_stress_eval_damped_matches_numpy_reference_and_ignores_rigid_motion():
    """The damped order-1 kernel = the elastic kernel + gamma/(2h) sum vol D' with gradient
    gamma/(2h) vol dD'/dF (NumPy reference, random F, F_n; NaN-poisoned outputs); and D' is exactly
    zero (round-off) when F = R F_n for a finite rotation R: the Green-strain increment of a
    rigid motion vanishes."""
    from gdgen.sim.kernels import (damping_numpy, damping_reference, damping_reference_eval, stress_eval,
                                   stress_eval_damped)

    F, mu, lam, alpha, axes = _random_inputs(n=41, seed=5)
    _, Fn, visc, _ = _viscous_inputs(41, 6)
    vol = np.random.default_rng(7).uniform(1e-6, 1e-4, len(F))
    mat = np.ascontiguousarray(np.column_stack([vol, mu, lam, alpha]))
    axes = np.ascontiguousarray(axes)
    g = 0.37  # gamma / h, 1/s x s
    F3 = np.ascontiguousarray(F.transpose(1, 0, 2))
    Fn3 = np.ascontiguousarray(Fn.transpose(1, 0, 2))
    Pv0, out0 = np.full((3, len(F), 3), np.nan), np.full(1, np.nan)
    stress_eval(F3, mat, axes, 1.0, Pv0, out0)
    Pv, out = np.full((3, len(F), 3), np.nan), np.full(1, np.nan)
    ref = np.full((len(F), 9), np.nan)
    damping_reference_eval(Fn3, axes, ref)  # the Taichi per-step input, against its NumPy reference
    np.testing.assert_allclose(ref, damping_reference(Fn3, axes), rtol=1e-13, atol=1e-14)
    stress_eval_damped(F3, mat, axes, 1.0, ref, visc, np.array([g]), Pv, out)
    D, P, _ = damping_numpy(F, Fn, vol[:, None] * visc, axes)
    # the damped minus the undamped kernel: round-off of the elastic terms (a few ulps of them)
    # survives the difference
    np.testing.assert_allclose(out[0] - out0[0], 0.5 * g * D.sum(), rtol=1e-10, atol=1e-13 * abs(out0[0]))
    np.testing.assert_allclose((Pv - Pv0).transpose(1, 0, 2), 0.5 * g * P, rtol=1e-9,
                               atol=1e-11 * float(np.abs(P).max()) + 1e-13 * float(np.abs(Pv0).max()))
    rng = np.random.default_rng(8)
    R = np.array([np.linalg.qr(rng.standard_normal((3, 3)))[0] for _ in range(len(F))])
    R *= np.linalg.det(R)[:, None, None]
    Dr, _, _ = damping_numpy(R @ Fn, Fn, visc, axes)
    assert np.abs(Dr).max() < 1e-12 * np.abs(D).max()


# ---------------------------------------------------------------- per-point eigen / SVD helpers
from gdgen.sim import kernels as _k  # noqa: E402
from gdcore.runtime import ensure_init  # noqa: E402

_ti = ensure_init()
_nd2 = _ti.types.ndarray(dtype=_ti.f64, ndim=2)
_nd3 = _ti.types.ndarray(dtype=_ti.f64, ndim=3)


@_ti.kernel
def _sym_eig_points(A: _nd3, ev: _nd2, Q: _nd3):
    for n in range(A.shape[0]):
        Am = _ti.Matrix.zero(_ti.f64, 3, 3)
        for a, b in _ti.static(_ti.ndrange(3, 3)):
            Am[a, b] = A[n, a, b]
        e, q = _k._sym_eig3(Am)
        for a, b in _ti.static(_ti.ndrange(3, 3)):
            Q[n, a, b] = q[a, b]
        for a in _ti.static(range(3)):
            ev[n, a] = e[a]


@_ti.kernel
def _svd_points(F: _nd3, U: _nd3, S: _nd2, V: _nd3):
    for n in range(F.shape[0]):
        Fm = _ti.Matrix.zero(_ti.f64, 3, 3)
        for a, b in _ti.static(_ti.ndrange(3, 3)):
            Fm[a, b] = F[n, a, b]
        u, s, v = _k._svd_rv(Fm)
        for a, b in _ti.static(_ti.ndrange(3, 3)):
            U[n, a, b] = u[a, b]
            V[n, a, b] = v[a, b]
        for a in _ti.static(range(3)):
            S[n, a] = s[a]


def _near_rotations(n, eps, seed):
    rng = np.random.default_rng(seed)
    R = np.stack([_rot(rng) for _ in range(n)])
    return R @ (np.eye(3) + eps * rng.standard_normal((n, 3, 3)))


@pytest.mark.parametrize("scale,offset", [(1e-6, 0.0), (1e-6, 1.0), (1e-3, 1.0), (1.0, 0.0), (1e4, 5e4),
                                          ("rank1", 0.0), ("rank1", 2.0)])
def test_sym_eig3_is_accurate_for_tiny_and_nearly_degenerate_matrices(scale, offset):
    """ti.sym_eig alone loses the eigenvalues of 1e-6 E and of I + 1e-3 E (errors ~ the gaps) and
    the eigenvectors of x x^T (a repeated eigenvalue); the robust form must give the eigen-pairs
    to ~1e-15 of the matrix size."""
    rng = np.random.default_rng(7)
    E = rng.standard_normal((120, 3, 3))
    if scale == "rank1":  # eigenvalues (offset, offset, offset + |x|^2)
        x = rng.standard_normal((120, 3))
        A = offset * np.eye(3) + np.einsum("na,nb->nab", x, x)
    else:
        A = offset * np.eye(3) + scale * (E + E.transpose(0, 2, 1))
    ev = np.full((len(A), 3), np.nan)
    Q = np.full((len(A), 3, 3), np.nan)
    _sym_eig_points(A, ev, Q)
    size = np.abs(A).max()
    # backward-stable 3x3 eigen-solvers: errors of a few hundred ulps of |A|
    np.testing.assert_allclose(ev, np.linalg.eigvalsh(A), rtol=0, atol=1e-13 * size)
    np.testing.assert_allclose(A @ Q, Q * ev[:, None, :], rtol=0, atol=1e-13 * size)
    np.testing.assert_allclose(np.transpose(Q, (0, 2, 1)) @ Q, np.tile(np.eye(3), (len(A), 1, 1)), atol=1e-12)


@pytest.mark.parametrize("kind", ["near_rotation", "general", "inverted", "rank_deficient"])
def test_rotation_variant_svd_reconstructs_F(kind):
    """F = U diag(S) V^T with U, V in SO(3) (S[0] carries det F's sign), to round-off, in the
    regimes that break a naive eigen-based SVD: F within 1e-6 of a rotation (all singular values
    nearly equal), inverted elements, and F of rank 1 (a collapsed cubature point)."""
    rng = np.random.default_rng(8)
    n = 150
    if kind == "near_rotation":
        F = _near_rotations(n, 1e-6, 9)
    elif kind == "general":
        F = np.eye(3) + 0.6 * rng.standard_normal((n, 3, 3))
    elif kind == "inverted":
        F = _near_rotations(n, 0.2, 10) @ np.diag([-1.0, 1.0, 1.0])
    else:
        F = np.einsum("na,nb->nab", rng.standard_normal((n, 3)), rng.standard_normal((n, 3)))
    U = np.full((n, 3, 3), np.nan)
    V = np.full((n, 3, 3), np.nan)
    S = np.full((n, 3), np.nan)
    _svd_points(F, U, S, V)
    eye = np.tile(np.eye(3), (n, 1, 1))
    scale = np.abs(F).max(axis=(1, 2))[:, None, None]
    assert np.abs(np.einsum("nab,nb,ncb->nac", U, S, V) - F).max() <= 1e-13 * scale.max()
    np.testing.assert_allclose(np.transpose(U, (0, 2, 1)) @ U, eye, atol=1e-13)
    np.testing.assert_allclose(np.transpose(V, (0, 2, 1)) @ V, eye, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(U), 1.0, atol=1e-13)
    np.testing.assert_allclose(np.linalg.det(V), 1.0, atol=1e-13)
    np.testing.assert_allclose(np.sort(np.abs(S), 1), np.sort(np.linalg.svd(F, compute_uv=False), 1),
                               atol=1e-13 * scale.max())
    np.testing.assert_array_equal(np.sign(np.prod(S, 1)) * (np.abs(np.linalg.det(F)) > 1e-12 * scale[:, 0, 0] ** 3),
                                  np.sign(np.linalg.det(F)) * (np.abs(np.linalg.det(F)) > 1e-12 * scale[:, 0, 0] ** 3))


@pytest.mark.parametrize("eps", [0.0, 1e-9, 1e-6, 1e-3])
def test_projected_hessian_is_psd_near_rotations(eps):
    """F near a rotation (a rigidly turning part: the door of the cabinet) is where the twist
    eigenvalues mu (1 - s_k) + lam (J - 1) s_k cross zero; the projection must still be PSD to
    round-off (an eigen-SVD that loses the nearly equal singular values left -2e-7 |H| here)."""
    F = _near_rotations(200, eps, 11)
    _, mu, lam, alpha, axes = _random_inputs(n=len(F), seed=12)
    _, _, H = eval_points(F, mu, lam + mu, alpha, axes, True, 2)
    ev = np.linalg.eigvalsh(H)
    assert ev.min() >= -1e-12 * np.abs(ev).max()
