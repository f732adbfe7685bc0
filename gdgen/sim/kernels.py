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
distortion energies"): with F = U S V^T (``_svd_rv``), six twist/flip modes
U (e_i e_j^T -+ e_j e_i^T) V^T / sqrt 2 with eigenvalues mu +- psi'(J) s_k, and three scaling
modes U diag(q) V^T with q the eigenvectors of the 3x3 matrix
mu I + psi'' gh gh^T + psi' [[0,s2,s1],[s2,0,s0],[s1,s0,0]], gh = (s1 s2, s0 s2, s0 s1)
(``_sym_eig3``); each eigenvalue is clamped at 0. This equals the per-point 9x9 eigenvalue
clamp of the isotropic Hessian (tested). The anisotropic part is PSD-approximated: 4 alpha f f^T
is kept, 2 alpha (I4 - 1) d_ac a_b a_d is dropped where I4 < 1. ``mode = 1`` returns the exact
Hessian (used by the FD tests); the solver's ``project = 3`` clamps the full 9x9 in NumPy.
"""


import numpy as np

import taichi as ti  # kernels are defined here; Taichi is initialised by gdcore.runtime.ensure_init

from gdcore.runtime import planned_arch

# The reduced solver's per-step kernels loop over ~1000 points doing ~40 us of work: on the CPU
# backend the thread-pool hand-off costs more than it saves (measured on the 2-vCPU machine:
# steps/s +10-20 % serial), so they run on the launching thread. On a GPU arch they stay parallel.
_SERIAL_SMALL = planned_arch() == "cpu"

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
    e, Pm, g, dpsi = _energy_stress_visc(Fm, m, l, al0, al1, al2, axes, stable, False,
                                         ti.Vector.zero(ti.f64, 9), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return e, Pm, g, dpsi


@ti.func
def _energy_stress_visc(Fm, m, l, al0, al1, al2, axes: ti.template(), stable, damped: ti.template(),
                        ref, v0, v1, v2, v3, v4, gh):
    """:func:`_energy_stress`, with ``damped`` (compile-time) plus the step's strain-rate
    dissipation gh/2 D' and its gradient (see :func:`stress_eval_damped`), sharing C = F^T F and
    I4_k with the elastic terms. ref: (C_n00, C_n11, C_n22, C_n01, C_n02, C_n12, I4n_0..2)
    of the step's start F_n (C_n = F_n^T F_n, I4n_k = a_k . C_n a_k); v0..v4 (2 mu, lam,
    4 alpha_1..3) Pa; gh = gamma / h. Per unit volume, like the elastic terms."""
    J = Fm.determinant()
    g = _cof(Fm)
    dpsi = l * (J - 1.0) - stable * m
    e = 0.0
    Pm = ti.Matrix.zero(ti.f64, 3, 3)
    al = ti.Vector([al0, al1, al2], ti.f64)
    if ti.static(damped):
        # P = F T + psi'(J) cof F with the symmetric T = mu I + gh (v0 S + v1 tr(S) I)
        # + sum_k c_k a_k a_k^T: one 3x3 product instead of F S, tr(S) F and three (F a) a^T
        # outer products (~10 % of the kernel); S = (C - C_n) / 2,
        # dD'_iso/dF = 2 F (v0 S + v1 tr(S) I), d(a.Sa)^2/dF = 2 (a.Sa) F a a^T
        C = Fm.transpose() @ Fm
        trC = C[0, 0] + C[1, 1] + C[2, 2]
        e = 0.5 * m * (trC - 3.0) + 0.5 * l * (J - 1.0) ** 2 - stable * m * (J - 1.0)
        S = 0.5 * (C - ti.Matrix([[ref[0], ref[3], ref[4]], [ref[3], ref[1], ref[5]], [ref[4], ref[5], ref[2]]],
                                 ti.f64))
        trS = S[0, 0] + S[1, 1] + S[2, 2]
        e += 0.5 * gh * (v0 * S.norm_sqr() + v1 * trS * trS)
        T = (gh * v0) * S
        dT = m + gh * v1 * trS
        for i in ti.static(range(3)):
            T[i, i] += dT
        vk = ti.Vector([v2, v3, v4], ti.f64)
        for k in ti.static(range(3)):
            ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
            I4 = ak.dot(C @ ak)
            q = 0.5 * (I4 - ref[6 + k])            # a_k . S a_k
            e += 0.5 * al[k] * (I4 - 1.0) ** 2 + 0.5 * gh * vk[k] * q * q
            T += (2.0 * al[k] * (I4 - 1.0) + gh * vk[k] * q) * ak.outer_product(ak)
        Pm = Fm @ T + dpsi * g
    else:
        trC = 0.0
        for a, b in ti.static(ti.ndrange(3, 3)):
            trC += Fm[a, b] * Fm[a, b]
        e = 0.5 * m * (trC - 3.0) + 0.5 * l * (J - 1.0) ** 2 - stable * m * (J - 1.0)
        Pm = m * Fm + dpsi * g
        for k in ti.static(range(3)):
            ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
            Fa = Fm @ ak
            I4 = Fa.dot(Fa)
            e += 0.5 * al[k] * (I4 - 1.0) ** 2
            Pm += 2.0 * al[k] * (I4 - 1.0) * Fa.outer_product(ak)
    return e, Pm, g, dpsi


@ti.func
def _unit_perp(u):
    """A unit vector orthogonal to the unit vector u."""
    e = ti.Vector([1.0, 0.0, 0.0], ti.f64)
    if ti.abs(u[0]) > 0.6:
        e = ti.Vector([0.0, 1.0, 0.0], ti.f64)
    w = u.cross(e)
    return w / w.norm()


@ti.func
def _eigvec_of(D, lam):
    """Unit eigenvector of symmetric D for its eigenvalue lam (assumed simple): the largest cross
    product of two rows of D - lam I. Returns a zero vector when all rows vanish (D = lam I)."""
    M = D - lam * ti.Matrix.identity(ti.f64, 3)
    r0 = ti.Vector([M[0, 0], M[0, 1], M[0, 2]], ti.f64)
    r1 = ti.Vector([M[1, 0], M[1, 1], M[1, 2]], ti.f64)
    r2 = ti.Vector([M[2, 0], M[2, 1], M[2, 2]], ti.f64)
    c01, c02, c12 = r0.cross(r1), r0.cross(r2), r1.cross(r2)
    n01, n02, n12 = c01.norm_sqr(), c02.norm_sqr(), c12.norm_sqr()
    v = c01
    nv = n01
    if n02 > nv:
        v, nv = c02, n02
    if n12 > nv:
        v, nv = c12, n12
    out = ti.Vector([0.0, 0.0, 0.0], ti.f64)
    if nv > 0.0:
        out = v / ti.sqrt(nv)
    return out


@ti.func
def _sym_eig3(A):
    """Eigenvalues (ascending) and orthonormal, right-handed eigenvectors (columns) of a
    symmetric 3x3 A. ti.sym_eig (Kopp's analytic method) has three flaws, measured on random
    matrices: it forms p = tr(A)^2 - 3 c1, which cancels catastrophically when eigenvalues nearly
    coincide (I + 1e-3 E: eigenvalues off by 2e-3); it is not scale-invariant (1e-6 E: off by as
    much as they are large); and its eigenvectors are wrong for an exactly repeated eigenvalue
    (x x^T: residual ~|A|). So its eigenvalues are taken of the traceless part scaled to unit
    size, (A - tr(A)/3 I) / max|.|, where they are accurate to ~1e-15, and the eigenvectors are
    built robustly (Eberly, "A robust eigensolver for 3x3 symmetric matrices"): the eigenvector
    of the more isolated extreme eigenvalue from the largest cross product of rows of D - lam I,
    the middle one from the 2x2 problem in its orthogonal complement, the third by a cross
    product."""
    m = A.trace() / 3.0
    D = A - m * ti.Matrix.identity(ti.f64, 3)
    s = 0.0
    for i, j in ti.static(ti.ndrange(3, 3)):
        s = ti.max(s, ti.abs(D[i, j]))
    ev = ti.Vector([m, m, m], ti.f64)
    Q = ti.Matrix.identity(ti.f64, 3)
    if s > 0.0:
        D = D / s
        e, _q = ti.sym_eig(D, ti.f64)           # ascending eigenvalues of the normalised matrix
        # the extreme eigenvalue farther from the middle one is simple: its vector first
        k_ext = 2
        lam_ext = e[2]
        if e[1] - e[0] > e[2] - e[1]:
            k_ext = 0
            lam_ext = e[0]
        x = _eigvec_of(D, lam_ext)
        if x.norm_sqr() == 0.0:
            x = ti.Vector([1.0, 0.0, 0.0], ti.f64)
        u = _unit_perp(x)
        w = x.cross(u)
        # 2x2 restriction of D to span(u, w); eigenvector of the middle eigenvalue e[1]
        a11 = u.dot(D @ u) - e[1]
        a12 = u.dot(D @ w)
        a22 = w.dot(D @ w) - e[1]
        y = u
        if ti.abs(a11) >= ti.abs(a22):
            nn = ti.sqrt(a11 * a11 + a12 * a12)
            if nn > 0.0:
                y = (-a12 * u + a11 * w) / nn
        else:
            nn = ti.sqrt(a22 * a22 + a12 * a12)
            if nn > 0.0:
                y = (a22 * u - a12 * w) / nn
        ev = s * e + m
        if k_ext == 2:
            Q = ti.Matrix.cols([y.cross(x), y, x])
        else:
            Q = ti.Matrix.cols([x, y, x.cross(y)])
    return ev, Q


@ti.func
def _svd_rv(Fm):
    """Rotation-variant SVD F = U diag(S) V^T (U, V in SO(3), S[0] carries det F's sign) from
    the symmetric eigensystem of C = F^T F (``_sym_eig3``): ~10x cheaper than ti.svd's Jacobi
    iterations in f64 and much cheaper to compile. u2 = F v2 / s2, u1 = F v1 orthogonalised against u2 and
    normalised, u0 = u1 x u2, then s_k = (F v_k) . u_k (s0 signed). A (near) rank-deficient F
    takes any unit u2 / u1 orthogonal to the others, which is still an SVD to round-off."""
    ev, Vc = _sym_eig3(Fm.transpose() @ Fm)           # ascending
    # Gram-Schmidt to an orthonormal, right-handed V: written against ti.sym_eig's vectors, which
    # lose orthogonality near coincident eigenvalues; _sym_eig3's are orthonormal to round-off, so
    # this only re-rounds them (kept: the results tables were computed with it)
    v2 = ti.Vector([Vc[0, 2], Vc[1, 2], Vc[2, 2]], ti.f64)
    v2 = v2 / v2.norm()
    v1 = ti.Vector([Vc[0, 1], Vc[1, 1], Vc[2, 1]], ti.f64)
    v1 = v1 - v1.dot(v2) * v2
    v1 = v1 / v1.norm()
    v0 = v1.cross(v2)
    V = ti.Matrix.cols([v0, v1, v2])
    f0 = Fm @ v0
    f1 = Fm @ v1
    f2 = Fm @ v2
    n2 = f2.norm()
    u2 = ti.Vector([0.0, 0.0, 1.0], ti.f64)
    if n2 > 0.0:
        u2 = f2 / n2
    u1 = f1 - f1.dot(u2) * u2
    n1 = u1.norm()
    if n1 > 1e-12 * n2:
        u1 = u1 / n1
    else:
        u1 = _unit_perp(u2)
    u0 = u1.cross(u2)
    U = ti.Matrix.cols([u0, u1, u2])
    S = ti.Vector([f0.dot(u0), f1.dot(u1), f2.dot(u2)], ti.f64)
    return U, S, V


@ti.func
def _add_rank1(Hm: ti.template(), c, bv):
    """Hm += c bv bv^T (9x9, 9-vector); runtime loops keep the compiled code small."""
    for r in range(9):
        for q in range(9):
            Hm[r, q] += c * bv[r] * bv[q]


@ti.func
def _vec9(B):
    return ti.Vector([B[0, 0], B[0, 1], B[0, 2], B[1, 0], B[1, 1], B[1, 2], B[2, 0], B[2, 1], B[2, 2]], ti.f64)


@ti.func
def _hessian(Fm, m, l, al0, al1, al2, axes: ti.template(), stable, mode):
    """d^2 W / dF^2 (9x9, vec index 3a + b) of one point: exact (mode 1) or PSD-projected
    (mode 2; see the module docstring)."""
    J = Fm.determinant()
    gv = _vec9(_cof(Fm))
    dpsi = l * (J - 1.0) - stable * m
    Hm = ti.Matrix.zero(ti.f64, 9, 9)
    for r in range(9):
        Hm[r, r] = m
    _add_rank1(Hm, l, gv)                                   # lam cof cof^T
    for a, cc in ti.static(ti.ndrange(3, 3)):               # psi' eps_aci eps_bdj F_ij (36 entries)
        for i, si in ti.static(_EPS2[(a, cc)]):
            for b, d in ti.static(ti.ndrange(3, 3)):
                for j, sj in ti.static(_EPS2[(b, d)]):
                    Hm[3 * a + b, 3 * cc + d] += dpsi * (si * sj) * Fm[i, j]
    if mode == 2:
        # analytic eigensystem of mu I + psi'' g g^T + psi' H_J (Smith et al. 2019): with
        # F = U S V^T, 6 twist/flip modes U (e_i e_j^T -+ e_j e_i^T) V^T / sqrt 2 with
        # eigenvalues mu +- psi' s_k, and 3 scaling modes U diag(q) V^T, q the eigenvectors
        # of mu I + psi'' gh gh^T + psi' [[0,s2,s1],[s2,0,s0],[s1,s0,0]], gh = (s1 s2, s0 s2, s0 s1).
        # H_proj = H_exact - sum over the negative modes of lambda_m b_m b_m^T (usually few)
        U, S, V = _svd_rv(Fm)
        s0, s1, s2 = S[0], S[1], S[2]
        gh = ti.Vector([s1 * s2, s0 * s2, s0 * s1], ti.f64)
        Ms = m * ti.Matrix.identity(ti.f64, 3) + l * gh.outer_product(gh) + dpsi * ti.Matrix(
            [[0.0, s2, s1], [s2, 0.0, s0], [s1, s0, 0.0]], ti.f64)
        ev, Q = _sym_eig3(Ms)
        for q in range(3):
            if ev[q] < 0.0:
                Dq = ti.Matrix([[Q[0, q], 0.0, 0.0], [0.0, Q[1, q], 0.0], [0.0, 0.0, Q[2, q]]], ti.f64)
                _add_rank1(Hm, -ev[q], _vec9(U @ Dq @ V.transpose()))
        for i, j, k in ti.static([(1, 2, 0), (0, 2, 1), (0, 1, 2)]):
            for sgn in ti.static([1.0, -1.0]):
                # A = (e_i e_j^T + sgn e_j e_i^T)/sqrt2: sgn=-1 twist (mu + psi' s_k), +1 flip (mu - psi' s_k)
                lam_t = m - sgn * dpsi * S[k]
                if lam_t < 0.0:
                    Bt = (U[:, i].outer_product(V[:, j]) + sgn * U[:, j].outer_product(V[:, i])) * (0.5 ** 0.5)
                    _add_rank1(Hm, -lam_t, _vec9(Bt))
    al = ti.Vector([al0, al1, al2], ti.f64)
    for k in ti.static(range(3)):
        # 4 alpha (F a a^T)(F a a^T)^T + 2 alpha (I4 - 1) I3 x a a^T (the latter dropped when
        # negative for the PSD mode)
        ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
        Fa = Fm @ ak
        I4 = Fa.dot(Fa)
        c2 = 2.0 * al[k] * (I4 - 1.0)
        if mode == 2 and c2 < 0.0:
            c2 = 0.0
        _add_rank1(Hm, 4.0 * al[k], _vec9(Fa.outer_product(ak)))
        for a in range(3):
            for b in range(3):
                for d in range(3):
                    Hm[3 * a + b, 3 * a + d] += c2 * ak[b] * ak[d]
    return Hm


@ti.func
def _add_damping_gn(Hm: ti.template(), Fm, c, v0, v1, v2, v3, v4, axes: ti.template()):
    """Hm += c x the Gauss-Newton Hessian of the strain-rate dissipation's quadratic form
    Q(S) = v0 |S|^2 + v1 tr(S)^2 + sum_k v_(2+k) (a_k . S a_k)^2 in F, S = sym(F^T dF) (the
    variation of (F^T F - C_n) / 2; exact at S = 0, PSD always). Per unit dF:
    M[(a,b),(c,d)] = v0/2 ((F F^T)_ac d_bd + F_ad F_cb) + v1 F_ab F_cd + sum_k v_k g_k g_k^T,
    g_k = vec((F a_k) a_k^T). :func:`damping_gn_numpy` is the reference."""
    B = Fm @ Fm.transpose()
    for a, b in ti.static(ti.ndrange(3, 3)):
        for cc, d in ti.static(ti.ndrange(3, 3)):
            t = v1 * Fm[a, b] * Fm[cc, d] + 0.5 * v0 * Fm[a, d] * Fm[cc, b]
            if ti.static(b == d):
                t += 0.5 * v0 * B[a, cc]
            Hm[3 * a + b, 3 * cc + d] += c * t
    vk = ti.Vector([v2, v3, v4], ti.f64)
    for k in ti.static(range(3)):
        ak = ti.Vector([axes[k, 0], axes[k, 1], axes[k, 2]], ti.f64)
        _add_rank1(Hm, c * vk[k], _vec9((Fm @ ak).outer_product(ak)))


def damping_gn_numpy(F: np.ndarray, visc: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`_add_damping_gn` with c = 1: (C,9,9) from F (C,3,3), visc (C,5)
    rows (v0..v4), axes (3,3) rows a_k: the matrix M with vec(dF)^T M vec(dF) = Q(sym(F^T dF))."""
    F = np.asarray(F, np.float64)
    n = len(F)
    out = np.zeros((n, 9, 9))
    for p in range(n):
        Fp, v = F[p], visc[p]
        rows = []
        for a in range(3):
            for b in range(3):
                E = np.zeros((3, 3))
                E[a, b] = 1.0
                rows.append(0.5 * (Fp.T @ E + E.T @ Fp))     # dS for dF = e_a e_b^T
        for i in range(9):
            for j in range(9):
                Si, Sj = rows[i], rows[j]
                q = v[0] * np.sum(Si * Sj) + v[1] * np.trace(Si) * np.trace(Sj)
                q += sum(v[2 + k] * (axes[k] @ Si @ axes[k]) * (axes[k] @ Sj @ axes[k]) for k in range(3))
                out[p, i, j] = q
    return out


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
        e, Pm, _g, _d = _energy_stress(Fm, mu[n], lam[n], alpha[n, 0], alpha[n, 1], alpha[n, 2], axes, stable)
        psi[n] = e
        for a, b in ti.static(ti.ndrange(3, 3)):
            P[n, a, b] = Pm[a, b]
        if mode >= 1:
            Hm = _hessian(Fm, mu[n], lam[n], alpha[n, 0], alpha[n, 1], alpha[n, 2], axes, stable, mode)
            for r, c_ in ti.ndrange(9, 9):
                H[n, r, c_] = Hm[r, c_]


def lame(E_iso: np.ndarray, E_aniso: np.ndarray, nu: float):
    """(mu, lam, alpha) from Young's moduli (Pa) (:func:`gdcore.materials.lame` and
    :func:`gdcore.materials.fibre_moduli`, the paper's relations)."""
    from gdcore import materials

    mu, lam = materials.lame(np.asarray(E_iso, np.float64), nu)
    return mu, lam, materials.fibre_moduli(np.asarray(E_aniso, np.float64), nu)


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


@ti.func
def _load_gemm_layout(F: ti.template(), n):
    """Point n's 3x3 matrix from the solver's (3,C,3) GEMM layout F[a,n,b]."""
    Fm = ti.Matrix.zero(ti.f64, 3, 3)
    for a, b in ti.static(ti.ndrange(3, 3)):
        Fm[a, b] = F[a, n, b]
    return Fm


@ti.func
def _store_gemm_layout(P: ti.template(), n, M):
    """Point n's 3x3 matrix M into the (3,C,3) GEMM layout P[a,n,b]."""
    for a, b in ti.static(ti.ndrange(3, 3)):
        P[a, n, b] = M[a, b]


@ti.func
def _axes_matrix(axes: ti.template()):
    """The (3,3) axes ndarray as a register matrix: read once per launch, not once per point
    (the compiler cannot hoist ndarray loads past the output stores, which might alias)."""
    Ax = ti.Matrix.zero(ti.f64, 3, 3)
    for a, b in ti.static(ti.ndrange(3, 3)):
        Ax[a, b] = axes[a, b]
    return Ax


@ti.kernel
def stress_eval(F: _nd3, mat: _nd2, axes: _nd2, stable: ti.f64, Pv: _nd3, out: _nd1):
    """Per-cubature-point energy and stress in the GEMM layout of the reduced solver:
    F (3,C,3) with F[a,c,b] = F_c[a,b]; mat (C,6) rows (vol m^3, mu, lam, alpha_1..3 Pa);
    axes (3,3) rows a_k; stable 0/1. Writes out[0] = sum_c vol_c W(F_c) (J) and
    Pv[a,c,b] = vol_c P_c[a,b] (N m), so that the reduced gradient is one GEMM
    Pv.reshape(3, 3C) @ G.reshape(3C, K)."""
    Ax = _axes_matrix(axes)
    out[0] = 0.0
    ti.loop_config(serialize=_SERIAL_SMALL)
    for n in range(F.shape[1]):
        Fm = _load_gemm_layout(F, n)
        e, Pm, _g, _d = _energy_stress(Fm, mat[n, 1], mat[n, 2], mat[n, 3], mat[n, 4], mat[n, 5], Ax, stable)
        v = mat[n, 0]
        out[0] += v * e
        _store_gemm_layout(Pv, n, v * Pm)


@ti.kernel
def stress_eval_damped(F: _nd3, mat: _nd2, axes: _nd2, stable: ti.f64, ref: _nd2, visc: _nd2, gam: _nd1,
                       Pv: _nd3, out: _nd1):
    """:func:`stress_eval` plus the backward-Euler dissipation of strain-rate (Kelvin-Voigt)
    damping over the step from F_n, gam[0] = gamma / h (gamma in s):

        out[0] = sum_c vol_c W(F_c) + gamma/(2h) sum_c D'_c,
        D'_c = vol_c [2 mu_c |S_c|^2 + lam_c tr(S_c)^2 + 4 sum_k alpha_ck (a_k . S_c a_k)^2],
        S_c = (F_c^T F_c - F_n,c^T F_n,c) / 2   (the Green-strain increment of the step)

    i.e. h R(S / h) for the viscous dissipation potential R(E') = gamma/2 E' : C_0 : E' of the
    Green-strain rate with the elastic moduli C_0 at rest. ref (C,9): the step start's
    (C_n00, C_n11, C_n22, C_n01, C_n02, C_n12, a_k . C_n a_k) from :func:`damping_reference`;
    visc (C,5) rows (2 mu, lam, 4 alpha_1..3) Pa, lam the material's linear Lame parameter
    (before the stable-Neo-Hookean shift): for a small step from rest, D' is the quadratic form of
    the elastic Hessian at rest (Rayleigh stiffness damping gamma K_0) to leading order, and any
    rigid motion of any configuration, of any size (C unchanged), dissipates exactly nothing.
    (:func:`damping_numpy` is the slow reference.)"""
    Ax = _axes_matrix(axes)
    gh = gam[0]
    out[0] = 0.0
    ti.loop_config(serialize=_SERIAL_SMALL)
    for n in range(F.shape[1]):
        Fm = _load_gemm_layout(F, n)
        rf = ti.Vector.zero(ti.f64, 9)
        for k in ti.static(range(9)):
            rf[k] = ref[n, k]
        e, Pm, _g, _d = _energy_stress_visc(Fm, mat[n, 1], mat[n, 2], mat[n, 3], mat[n, 4], mat[n, 5], Ax, stable,
                                            True, rf, visc[n, 0], visc[n, 1], visc[n, 2], visc[n, 3], visc[n, 4],
                                            gh)
        v = mat[n, 0]
        out[0] += v * e
        _store_gemm_layout(Pv, n, v * Pm)


@ti.kernel
def damping_reference_eval(Fn: _nd3, axes: _nd2, ref: _nd2):
    """Per-step input of :func:`stress_eval_damped`: ref[n] = (C_n00, C_n11, C_n22, C_n01, C_n02,
    C_n12, a_k . C_n a_k) with C_n = F_n^T F_n, F_n in the solver's (3,C,3) layout
    (:func:`damping_reference` is the NumPy reference)."""
    Ax = _axes_matrix(axes)
    ti.loop_config(serialize=_SERIAL_SMALL)
    for n in range(Fn.shape[1]):
        Fo = _load_gemm_layout(Fn, n)
        C = Fo.transpose() @ Fo
        ref[n, 0], ref[n, 1], ref[n, 2] = C[0, 0], C[1, 1], C[2, 2]
        ref[n, 3], ref[n, 4], ref[n, 5] = C[0, 1], C[0, 2], C[1, 2]
        for k in ti.static(range(3)):
            ak = ti.Vector([Ax[k, 0], Ax[k, 1], Ax[k, 2]], ti.f64)
            ref[n, 6 + k] = ak.dot(C @ ak)


def damping_reference(Fn3: np.ndarray, axes: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(C,9) rows (C_n00, C_n11, C_n22, C_n01, C_n02, C_n12, a_k . C_n a_k) of the step start,
    C_n = F_n^T F_n, from F_n in the solver's (3,C,3) layout F[a,n,b]: the per-step input of
    :func:`stress_eval_damped`."""
    Cn = np.einsum("anb,and->nbd", Fn3, Fn3)
    if out is None:
        out = np.empty((Fn3.shape[1], 9))
    out[:, 0], out[:, 1], out[:, 2] = Cn[:, 0, 0], Cn[:, 1, 1], Cn[:, 2, 2]
    out[:, 3], out[:, 4], out[:, 5] = Cn[:, 0, 1], Cn[:, 0, 2], Cn[:, 1, 2]
    out[:, 6:9] = np.einsum("kb,nbd,kd->nk", axes, Cn, axes)
    return out


def damping_numpy(F, Fn, visc, axes):
    """Slow NumPy reference of the per-point damping terms of :func:`stress_eval_damped`:
    F, Fn (N,3,3) -> (D' (N,), dD'/dF (N,3,3), d2D'/dF2 (N,9,9) in the vec index 3a + b)."""
    F = np.asarray(F, np.float64)
    Fn = np.asarray(Fn, np.float64)
    visc = np.asarray(visc, np.float64)
    A = np.asarray(axes, np.float64)
    S = 0.5 * (np.einsum("nki,nkj->nij", F, F) - np.einsum("nki,nkj->nij", Fn, Fn))

    def moduli(S):  # T = M(S)
        tr = np.trace(S, axis1=1, axis2=2)
        T = visc[:, 0, None, None] * S + (visc[:, 1] * tr)[:, None, None] * np.eye(3)
        for k in range(3):
            q = np.einsum("i,nij,j->n", A[k], S, A[k])
            T = T + (visc[:, 2 + k] * q)[:, None, None] * np.outer(A[k], A[k])
        return T

    T = moduli(S)
    D = np.einsum("nij,nij->n", S, T)
    P = 2.0 * F @ T
    # d(2 F T)[X] = 2 X T + 2 F M(sym(F^T X)), X = e_c e_d^T
    H = np.empty((len(F), 3, 3, 3, 3))
    for c, d in np.ndindex(3, 3):
        X = np.zeros((len(F), 3, 3))
        X[:, c, d] = 1.0
        FX = np.einsum("nki,nkj->nij", F, X)
        H[:, :, :, c, d] = 2.0 * X @ T + 2.0 * F @ moduli(0.5 * (FX + np.transpose(FX, (0, 2, 1))))
    return D, P, H.reshape(-1, 9, 9)


# the 6 blocks (a <= c) of the symmetric reduced Hessian
HESSIAN_BLOCKS = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


@ti.kernel
def hessian_blocks(F: _nd3, mat: _nd2, axes: _nd2, stable: ti.f64, mode: ti.i32, visc: _nd2, gam: _nd1,
                   Hb: _nd3):
    """The entries of each point's 9x9 Hessian that the 6 blocks a <= c (``HESSIAN_BLOCKS``) of
    the reduced elastic Hessian need, laid out for one batched matmul with dF/dZ:

        Hb[n, 6 d + t, b] = H_n[3a + b, 3c + d],   (a, c) = HESSIAN_BLOCKS[t]

    so that (Hb @ Gv)[n, 6 d + t, p] = sum_b Gv[n, b, p] H_n[3a + b, 3c + d] (Gv (C,3,K) the
    volume-weighted dF/dZ) and block t of the reduced Hessian is
    (G2 @ (Hb @ Gv).reshape(3C, 6K))[:, tK:(t+1)K].T with G2[q,(n,d)] = G_n[q,d].
    F (3,C,3) in the solver's GEMM layout F[a,n,b] = F_n[a,b]; mat (C,6) rows (vol, mu, lam,
    alpha_1..3); mode 1 exact, 2 PSD-projected H_n (formed in registers); with gam[0] = gamma/h
    > 0 plus gamma/h x the Gauss-Newton Hessian of the strain-rate dissipation
    (:func:`_add_damping_gn`, moduli visc (C,5) as in :func:`stress_eval_damped`), the damped
    Newton matrix's per-point part (exact at the step start, PSD). The contraction with
    Gv is left to NumPy's batched matmul: Taichi's scalar loop over the K columns took ~1 ms of
    the ~1.8 ms of a fused kernel at J = 8, 1000 points; the matmul takes ~0.3 ms."""
    Ax = _axes_matrix(axes)
    gh = gam[0]
    ti.loop_config(serialize=_SERIAL_SMALL)
    for n in range(F.shape[1]):
        Fm = _load_gemm_layout(F, n)
        Hm = _hessian(Fm, mat[n, 1], mat[n, 2], mat[n, 3], mat[n, 4], mat[n, 5], Ax, stable, mode)
        if gh > 0.0:
            _add_damping_gn(Hm, Fm, gh, visc[n, 0], visc[n, 1], visc[n, 2], visc[n, 3], visc[n, 4], Ax)
        for t in ti.static(range(6)):
            a, c = ti.static(HESSIAN_BLOCKS[t])
            for d, b in ti.static(ti.ndrange(3, 3)):
                Hb[n, 6 * d + t, b] = Hm[3 * a + b, 3 * c + d]


_nd1i = ti.types.ndarray(dtype=ti.i32, ndim=1)


@ti.kernel
def cluster_rotations(F: _nd3, mat: _nd2, bounds: _nd1i, R: _nd3):
    """Rotation of each cluster of cubature points: R[k] = the polar rotation (U V^T of
    :func:`_svd_rv`, in SO(3)) of the cluster's volume-weighted mean deformation gradient
    sum_n vol_n F_n over the points n in [bounds[k], bounds[k + 1]) (clusters contiguous in the
    solver's order). F (3,C,3) in the GEMM layout F[a,n,b] = F_n[a,b]; mat (C,6) rows (vol, ...);
    R (k,3,3). The reduced solver warps its lagged Hessian with these
    (:mod:`gdgen.sim.warp`); :func:`gdgen.sim.warp.cluster_rotations_numpy` is the reference."""
    ti.loop_config(serialize=_SERIAL_SMALL)
    for k in range(R.shape[0]):
        Fs = ti.Matrix.zero(ti.f64, 3, 3)
        for n in range(bounds[k], bounds[k + 1]):
            Fs += mat[n, 0] * _load_gemm_layout(F, n)
        U, _S, V = _svd_rv(Fs)
        Rk = U @ V.transpose()
        for a, b in ti.static(ti.ndrange(3, 3)):
            R[k, a, b] = Rk[a, b]
