"""Per-cubature-point energy density, first Piola stress and 9x9 Hessian in Taichi.

Energy density (the paper's W_total, eq. W_total, plus an optional rest-stability term)::

    W(F) = mu/2 (tr C - 3) + lam/2 (J - 1)^2 - s mu (J - 1) + sum_k alpha_k/2 (a_k^T C a_k - 1)^2

with C = F^T F, J = det F. The paper's form (s = 0) is zero under rigid motion but *not
stationary* at F = I: dW/dF = mu I there, so an unloaded body would contract until
lam (J - 1) = -mu (J ~ 0.3 for nu = 0.3). The simulator therefore uses s = 1 by default
(the "stable Neo-Hookean" linear correction of Smith et al. 2018 / Simplicits): it vanishes
for every rigid motion (J = 1), so rigid motions still cost zero energy, and makes F = I
an equilibrium. ``stable=0`` gives exactly the training energy of the paper. With s = 1 the
energy linearises to Lame parameters (lam - mu, mu), so the solver passes lam + mu (Smith et
al.'s reparametrisation): small strains then follow linear elasticity with the given (E, nu).

Derivatives (index order F_ab, vec index 3a + b):

    P        = mu F + psi'(J) cof(F) + sum_k 2 alpha_k (I4_k - 1) F a_k a_k^T
    psi'(J)  = lam (J - 1) - s mu,  cof(F)_ab = dJ/dF_ab
    H_abcd   = mu d_ac d_bd + lam cof_ab cof_cd + psi'(J) eps_aci eps_bdj F_ij
               + sum_k [4 alpha_k (F a_k)_a a_kb (F a_k)_c a_kd + 2 alpha_k (I4_k - 1) d_ac a_kb a_kd]

(the anisotropic lines are the appendix's J_aniso and H_aniso).

PSD projection (``mode = 2``): the isotropic part mu/2 tr C + psi(J) is projected exactly
through its analytic eigensystem (Smith et al. 2019, "Analytic eigensystems for isotropic
distortion energies"): with F = U S V^T (``ti.svd``), six twist/flip modes
U (e_i e_j^T -+ e_j e_i^T) V^T / sqrt 2 with eigenvalues mu +- psi'(J) s_k, and three scaling
modes U diag(q) V^T with q the eigenvectors of the 3x3 matrix
mu I + psi'' gh gh^T + psi' [[0,s2,s1],[s2,0,s0],[s1,s0,0]], gh = (s1 s2, s0 s2, s0 s1)
(``ti.sym_eig``); each eigenvalue is clamped at 0. This equals the per-point 9x9 eigenvalue
clamp of the isotropic Hessian (tested). The anisotropic part is PSD-approximated: 4 alpha f f^T
is kept, 2 alpha (I4 - 1) d_ac a_b a_d is dropped where I4 < 1. ``mode = 1`` returns the exact
Hessian (used by the FD tests); the solver's ``project = 3`` clamps the full 9x9 in NumPy.
"""


import numpy as np

from gdgen.ti_runtime import ensure_init


ti = ensure_init()

_nd1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
_nd2 = ti.types.ndarray(dtype=ti.f64, ndim=2)
_nd3 = ti.types.ndarray(dtype=ti.f64, ndim=3)


def _eps(i, j, k):
    return (i - j) * (j - k) * (k - i) // 2


# (a, c) -> (i, sign) with eps_aci = sign != 0 (python-side table unrolled at compile time)
_EPS2 = {(a, c): [(i, _eps(a, c, i)) for i in range(3) if _eps(a, c, i) != 0] for a in range(3) for c in range(3)}


@ti.func
def _cof(F):
    # cof_ab = dJ/dF_ab = 1/2 eps_aci eps_bdj F_cd F_ij
    return ti.Matrix([
        [F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1], F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2], F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]],
        [F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2], F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0], F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]],
        [F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1], F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2], F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]],
    ], ti.f64)


@ti.func
def _energy_stress(Fm, m, l, al0, al1, al2, axes: ti.template(), stable):
    """(W(F) J/m^3, P = dW/dF Pa, cof(F), psi'(J) Pa) of one point (see module docstring)."""
    J = Fm.determinant()
    g = _cof(Fm)
    trC = 0.0
    for a, b in ti.static(ti.ndrange(3, 3)):
        trC += Fm[a, b] * Fm[a, b]
    e = 0.5 * m * (trC - 3.0) + 0.5 * l * (J - 1.0) ** 2 - stable * m * (J - 1.0)
    dpsi = l * (J - 1.0) - stable * m
    Pm = m * Fm + dpsi * g
    al = ti.Vector([al0, al1, al2], ti.f64)
    for k in ti.static(range(3)):
        ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
        Fa = Fm @ ak
        I4 = Fa.dot(Fa)
        e += 0.5 * al[k] * (I4 - 1.0) ** 2
        Pm += 2.0 * al[k] * (I4 - 1.0) * Fa.outer_product(ak)
    return e, Pm, g, dpsi


@ti.kernel
def point_eval(F: _nd3, mu: _nd1, lam: _nd1, alpha: _nd2, axes: _nd2, stable: ti.f64, mode: ti.i32,
               psi: _nd1, P: _nd3, H: _nd3):
    """F (N,3,3); mu, lam (N,) Pa; alpha (N,3) Pa; axes (3,3) rows a_k; stable 0/1;
    mode 0 energy+stress, 1 + exact Hessian, 2 + PSD-projected Hessian.
    Writes psi (N,) J/m^3, P (N,3,3) Pa, H (N,9,9) Pa (only when mode > 0)."""
    for n in range(F.shape[0]):
        Fm = ti.Matrix.zero(ti.f64, 3, 3)
        for a, b in ti.static(ti.ndrange(3, 3)):
            Fm[a, b] = F[n, a, b]
        m = mu[n]
        l = lam[n]
        e, Pm, g, dpsi = _energy_stress(Fm, m, l, alpha[n, 0], alpha[n, 1], alpha[n, 2], axes, stable)
        psi[n] = e
        for a, b in ti.static(ti.ndrange(3, 3)):
            P[n, a, b] = Pm[a, b]
        if mode >= 1:
            for a in ti.static(range(3)):
                for b in ti.static(range(3)):
                    for cc in ti.static(range(3)):
                        for d in ti.static(range(3)):
                            h = l * g[a, b] * g[cc, d]
                            if ti.static(a == cc and b == d):
                                h += m
                            for i, si in ti.static(_EPS2[(a, cc)]):
                                for j, sj in ti.static(_EPS2[(b, d)]):
                                    h += dpsi * (si * sj) * Fm[i, j]
                            H[n, 3 * a + b, 3 * cc + d] = h
        if mode == 2:
            # analytic eigensystem of mu I + psi'' g g^T + psi' H_J (Smith et al. 2019): with
            # F = U S V^T, 6 twist/flip modes U (e_i e_j^T -+ e_j e_i^T) V^T / sqrt 2 with
            # eigenvalues mu +- psi' s_k, and 3 scaling modes U diag(q) V^T, q the eigenvectors
            # of mu I + psi'' gh gh^T + psi' [[0,s2,s1],[s2,0,s0],[s1,s0,0]], gh = (s1 s2, s0 s2, s0 s1)
            U, S, V = ti.svd(Fm, ti.f64)
            s0, s1, s2 = S[0, 0], S[1, 1], S[2, 2]
            gh = ti.Vector([s1 * s2, s0 * s2, s0 * s1], ti.f64)
            Ms = m * ti.Matrix.identity(ti.f64, 3) + l * gh.outer_product(gh) + dpsi * ti.Matrix(
                [[0.0, s2, s1], [s2, 0.0, s0], [s1, s0, 0.0]], ti.f64)
            ev, Q = ti.sym_eig(Ms, ti.f64)
            # H_proj = H_exact - sum over negative modes of lambda_m b_m b_m^T (usually few)
            for q in ti.static(range(3)):
                lam_q = ev[q]
                if lam_q < 0.0:
                    Bq = U @ ti.Matrix([[Q[0, q], 0.0, 0.0], [0.0, Q[1, q], 0.0], [0.0, 0.0, Q[2, q]]], ti.f64) @ V.transpose()
                    for r in ti.static(range(9)):
                        for c_ in ti.static(range(9)):
                            H[n, r, c_] -= lam_q * Bq[r // 3, r % 3] * Bq[c_ // 3, c_ % 3]
            for i, j, k, sk in ti.static([(1, 2, 0, 0), (0, 2, 1, 1), (0, 1, 2, 2)]):
                sig = S[sk, sk]
                for sgn in ti.static([1.0, -1.0]):
                    # A = (e_i e_j^T + sgn e_j e_i^T)/sqrt2: sgn=-1 twist (mu + psi' s_k), +1 flip (mu - psi' s_k)
                    lam_t = m - sgn * dpsi * sig
                    if lam_t < 0.0:
                        Bt = (U[:, i].outer_product(V[:, j]) + sgn * U[:, j].outer_product(V[:, i])) * (0.5 ** 0.5)
                        for r in ti.static(range(9)):
                            for c_ in ti.static(range(9)):
                                H[n, r, c_] -= lam_t * Bt[r // 3, r % 3] * Bt[c_ // 3, c_ % 3]
        if mode > 0:
            for k in ti.static(range(3)):
                ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
                Fa = Fm @ ak
                I4 = Fa.dot(Fa)
                c2 = 2.0 * alpha[n, k] * (I4 - 1.0)
                if mode == 2 and c2 < 0.0:
                    c2 = 0.0
                for a in ti.static(range(3)):
                    for b in ti.static(range(3)):
                        for cc in ti.static(range(3)):
                            for d in ti.static(range(3)):
                                h = 4.0 * alpha[n, k] * Fa[a] * ak[b] * Fa[cc] * ak[d]
                                if ti.static(a == cc):
                                    h += c2 * ak[b] * ak[d]
                                H[n, 3 * a + b, 3 * cc + d] += h


def lame(E_iso: np.ndarray, E_aniso: np.ndarray, nu: float):
    """(mu, lam, alpha) from Young's moduli (Pa): mu = E/(2(1+nu)), lam = E nu/((1+nu)(1-2nu)),
    alpha_k = E_k/(2(1+nu)) (the paper's relations)."""
    E_iso = np.asarray(E_iso, np.float64)
    mu = E_iso / (2.0 * (1.0 + nu))
    lam = E_iso * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    alpha = np.asarray(E_aniso, np.float64) / (2.0 * (1.0 + nu))
    return mu, lam, alpha


def eval_points(F, mu, lam, alpha, axes=None, stable=True, mode=0):
    """Numpy wrapper of :func:`point_eval`: returns psi (N,), P (N,3,3), H (N,9,9) or None."""
    F = np.ascontiguousarray(F, np.float64)
    n = F.shape[0]
    axes = np.eye(3) if axes is None else np.ascontiguousarray(axes, np.float64)
    psi = np.empty(n)
    P = np.empty((n, 3, 3))
    H = np.empty((n, 9, 9)) if mode > 0 else np.empty((1, 1, 1))
    point_eval(F, np.ascontiguousarray(mu, np.float64), np.ascontiguousarray(lam, np.float64),
               np.ascontiguousarray(alpha, np.float64), axes, float(bool(stable)), int(mode), psi, P, H)
    return psi, P, (H if mode > 0 else None)


def energy_density_numpy(F, mu, lam, alpha, axes=None, stable=True):
    """Slow NumPy reference of W(F) (N,) for the kernel tests."""
    axes = np.eye(3) if axes is None else np.asarray(axes)
    C = np.einsum("nab,nac->nbc", F, F)
    J = np.linalg.det(F)
    W = 0.5 * mu * (np.trace(C, axis1=1, axis2=2) - 3) + 0.5 * lam * (J - 1) ** 2 - float(stable) * mu * (J - 1)
    I4 = np.einsum("ka,nab,kb->nk", axes, C, axes)
    return W + 0.5 * np.sum(alpha * (I4 - 1) ** 2, axis=1)


@ti.kernel
def stress_eval(F: _nd3, mat: _nd2, axes: _nd2, stable: ti.f64, Pv: _nd3, out: _nd1):
    """Per-cubature-point energy and stress in the GEMM layout of the reduced solver:
    F (3,C,3) with F[a,c,b] = F_c[a,b]; mat (C,6) rows (vol m^3, mu, lam, alpha_1..3 Pa);
    axes (3,3) rows a_k; stable 0/1. Writes out[0] = sum_c vol_c W(F_c) (J) and
    Pv[a,c,b] = vol_c P_c[a,b] (N m), so that the reduced gradient is one GEMM
    Pv.reshape(3, 3C) @ G.reshape(3C, K)."""
    out[0] = 0.0
    for n in range(F.shape[1]):
        Fm = ti.Matrix.zero(ti.f64, 3, 3)
        for a, b in ti.static(ti.ndrange(3, 3)):
            Fm[a, b] = F[a, n, b]
        e, Pm, _g, _d = _energy_stress(Fm, mat[n, 1], mat[n, 2], mat[n, 3], mat[n, 4], mat[n, 5], axes, stable)
        v = mat[n, 0]
        out[0] += v * e
        for a, b in ti.static(ti.ndrange(3, 3)):
            Pv[a, n, b] = v * Pm[a, b]


_nd4 = ti.types.ndarray(dtype=ti.f64, ndim=4)

# the 6 blocks (a <= c) of the symmetric reduced Hessian
HESSIAN_BLOCKS = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


@ti.kernel
def hessian_left_upper(H: _nd3, Gv: _nd3, Y: _nd4):
    """First half of the reduced Hessian assembly for the blocks a <= c (``HESSIAN_BLOCKS``),
    in GEMM-ready layout: Y[t,p,n,d] = sum_b Gv[n,p,b] H[n,3a+b,3c+d] with (a,c) = block t;
    H (N,9,9), Gv (N,K,3) (volume-weighted dF/dZ), Y (6,K,N,3). Block (a,c) of the reduced
    Hessian is then Y[t].reshape(K, 3N) @ G.reshape(3N, K); the others follow by symmetry."""
    for p, n in ti.ndrange(Gv.shape[1], H.shape[0]):
        for t in ti.static(range(6)):
            a, c = ti.static(HESSIAN_BLOCKS[t])
            for d in ti.static(range(3)):
                Y[t, p, n, d] = (Gv[n, p, 0] * H[n, 3 * a, 3 * c + d] + Gv[n, p, 1] * H[n, 3 * a + 1, 3 * c + d]
                                 + Gv[n, p, 2] * H[n, 3 * a + 2, 3 * c + d])
