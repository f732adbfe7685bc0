"""The reduced solver's static model: DOF layout, skinning bases, cubature, masses, fixed DOFs.

DOFs: Z (3,K), K = 4(J+1), Z[a, 4j+c] = z[j,a,c] with z (J+1,3,4) = [A_j - I | b_j] of
:class:`gdgen.reduced_model.ReducedModel`. Every point moves linearly in Z:

    x_i(Z) = X_i + Z h_i,        h_i[4j+c] = w_ij (X_i, 1)_c                (K,)
    F_c(Z) = I + Z G_c,          G_c[4j+c', b] = w_cj d_c'b + (X_c, 1)_c' grad w_cj,b   (K,3)

so h_i and G_c are computed once per model (dF/dZ is constant). Everything here is fixed for a
solver's lifetime; the time step, state and loads live elsewhere (:mod:`gdgen.sim.integrator`).

Two places hold the model's inertia and constraints, each one function:

- :func:`reduced_mass_matrix`: M = sum_i m_i h_i h_i^T (K,K) over all sample points;
- the free directions B (K,r), Z = Y B^T, and the pinned points' metric M_fix = sum_pinned
  m_i h_i h_i^T (pinned: fixed sample points and joint anchors), whose residual motion in the
  free directions is penalised (:mod:`gdgen.sim.potential`). ``SolverConfig.basis = "mass"``
  (:func:`mass_orthonormal_dofs`): B^T M B = I, directions chosen by generalised eigenvalues
  that do not depend on how the span is parametrised (massless directions dropped, directions
  with more than ``fix_fraction`` of their mass norm on the pinned points eliminated);
  ``"svd"`` (:func:`remove_fixed_dofs`): a Euclidean-orthonormal B from a singular-value cut
  (``fix_rtol``) on the rows sqrt(m_i) h_i of the pinned points, which depends on the
  parametrisation, with M used as it is.

Locking. A smooth basis built without the boundary condition has no field that vanishes on the
pinned points and bends freely next to them, so an exact clamp removes bending with the pinned
motion: measured on a slender cantilever (L = 0.5 m, 0.05 m square, 40x4x4 points, smooth RBF
basis), the exact clamp (fix_fraction = 1e-12) gives 0.79 (J = 8) and 0.93 (J = 16) of the
Euler-Bernoulli tip deflection. ``SolverConfig.pin_enrich`` (:class:`PinEnrichment`) adds, for
every eliminated direction v, its field u_v = h . v gated to vanish on the pinned points,
g u_v with g = S(d / ramp) (:func:`dirichlet_gate`): the bending the clamp took along comes
back as fields that satisfy the clamp, and the exact clamp gives 0.95 (J = 8) and 0.95 (J = 16).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gdcore.geometry import nearest
from gdgen.reduced_model import ReducedModel
from gdgen.sim.config import SolverConfig
from gdgen.sim.warp import spatial_clusters


def handle_index(z: np.ndarray) -> np.ndarray:
    """z (J+1,3,4) -> Z (3,4(J+1))."""
    return np.ascontiguousarray(np.transpose(z, (1, 0, 2)).reshape(3, -1))


def handle_unindex(Z: np.ndarray) -> np.ndarray:
    """Z (3,4(J+1)) -> z (J+1,3,4)."""
    return np.ascontiguousarray(np.transpose(Z.reshape(3, -1, 4), (1, 0, 2)))


def point_basis(points: np.ndarray, w: np.ndarray) -> np.ndarray:
    """h (N,K): x(Z) = X + Z h for points X (N,3) m with weights w (N,J+1)."""
    xh = np.concatenate([points, np.ones((len(points), 1))], 1)
    return np.einsum("nj,nc->njc", w, xh).reshape(len(points), -1)


def gradient_basis(points: np.ndarray, w: np.ndarray, grad_w: np.ndarray) -> np.ndarray:
    """G (N,K,3): F = I + Z G_n, for points (N,3) m, w (N,J+1), grad_w (N,J+1,3) 1/m."""
    n, J1 = w.shape
    xh = np.concatenate([points, np.ones((n, 1))], 1)
    G = np.einsum("nc,njb->njcb", xh, grad_w)
    G[:, :, :3, :] += w[:, :, None, None] * np.eye(3)[None, None]
    return np.ascontiguousarray(G.reshape(n, 4 * J1, 3))


def aligned_empty(shape, align: int = 64) -> np.ndarray:
    """Uninitialised float64 C-contiguous array whose first element is ``align``-byte aligned.

    NumPy only guarantees 16 bytes. The reduced solver's skinny GEMMs (3 x 39 @ 39 x 3000 for F,
    3 x 3000 @ 3000 x 36 for the gradient) stream a ~0.9 MB matrix per call; measured on this
    project's machine (OpenBLAS, AVX-512) they take 16 / 20 us with that matrix on a cache-line
    boundary and 28 / 32 us off it, so an unlucky allocation cost ~20 % of a whole evaluation
    (and made runs of the same code differ by that much)."""
    n = int(np.prod(shape))
    buf = np.empty(n + align // 8)
    k = (-buf.ctypes.data % align) // 8
    return buf[k:k + n].reshape(shape)


def reduced_mass_matrix(hbasis: np.ndarray, mass: np.ndarray) -> np.ndarray:
    """M (K,K) kg = sum_i m_i h_i h_i^T for the point basis h (N,K) and masses m (N,) kg: the
    kinetic energy of velocities V (3,K) is 1/2 sum_a V_a M V_a^T."""
    return (hbasis * mass[:, None]).T @ hbasis


@dataclass
class FixedDOFs:
    """The free directions of a reduced model (the reduced space the solver integrates in).

    basis (K,r): free directions, Z = Y basis^T (identity when ``identity``); dual (K,r): the
    projection onto them is Z -> (Z dual) basis^T; n_removed: directions eliminated by the pins;
    n_massless: directions dropped as massless (``SolverConfig.basis = "mass"``), r = K -
    n_removed - n_massless; M_fix (K,K) kg: sum over pinned points of m_i h_i h_i^T (the residual
    penalty's metric); has_pins: any pinned point or anchor; n_anchors: joint anchors;
    pinned_fraction (r,): for each free direction the fraction of its mass norm carried by the
    pinned points (``basis = "mass"``; None otherwise)."""

    basis: np.ndarray
    dual: np.ndarray
    n_removed: int
    M_fix: np.ndarray
    has_pins: bool
    n_anchors: int
    n_massless: int = 0
    identity: bool = False
    pinned_fraction: np.ndarray | None = None
    removed: np.ndarray | None = None  # (K, n_removed) the eliminated directions (``basis = "mass"``)


def _pinned_rows(hbasis, mass, fixed, anchors):
    """sqrt(m_i) h_i (P,K) of every pinned point: fixed sample points, then joint anchors (each of
    the mean sample-point mass, with the moving part's weights)."""
    rows = []
    if fixed.any():
        rows.append(hbasis[fixed] * np.sqrt(mass[fixed])[:, None])
    n_anchors = 0 if anchors is None else len(anchors["points"])
    if n_anchors:
        ra = point_basis(np.asarray(anchors["points"], float), np.asarray(anchors["w"], float))
        # columns past the model's (SolverConfig.pin_enrich) vanish on the pins, anchors included
        ra = np.concatenate([ra, np.zeros((len(ra), hbasis.shape[1] - ra.shape[1]))], 1)
        rows.append(ra * np.sqrt(float(mass.mean())))
    return rows, n_anchors


def remove_fixed_dofs(hbasis: np.ndarray, mass: np.ndarray, fixed: np.ndarray, anchors: dict | None,
                      fix_rtol: float) -> FixedDOFs:
    """Singular-value cut (``SolverConfig.basis = "svd"``): eliminate the directions pinned by
    ``fixed`` (N,) bool sample points and ``anchors`` ({"points": (P,3) m, "w": (P,J+1)} or None;
    each pins like a sample point of mean mass with the moving part's w): SVD of the rows
    sqrt(m_i) h_i of every pinned point, the right singular vectors with singular value >
    ``fix_rtol`` x the largest are removed; the free basis is Euclidean-orthonormal. The cut
    depends on the parametrisation of the span (a mixing Z -> Z A changes the singular values),
    and the reduced mass matrix is used as it is (it can be numerically singular)."""
    K = hbasis.shape[1]
    basis = np.eye(K)
    M_fix = np.zeros((K, K))
    n_removed = 0
    rows, n_anchors = _pinned_rows(hbasis, mass, fixed, anchors)
    if rows:
        Hf = np.concatenate(rows, 0)
        _, sv, Vt = np.linalg.svd(Hf, full_matrices=True)
        r = int(np.sum(sv > fix_rtol * sv.max()))
        basis = np.ascontiguousarray(Vt[r:].T)
        n_removed = r
        M_fix = Hf.T @ Hf
    return FixedDOFs(basis, basis, n_removed, M_fix, bool(rows), n_anchors, identity=not rows)


def mass_orthonormal_dofs(hbasis: np.ndarray, mass: np.ndarray, G: np.ndarray, cvol: np.ndarray,
                          fixed: np.ndarray, anchors: dict | None, mass_rtol: float, fix_fraction: float,
                          spacing: float, span_rtol: float = 1e-8) -> FixedDOFs:
    """Parametrisation-independent free directions, M-orthonormal (``SolverConfig.basis = "mass"``).

    Every quantity below is a generalised eigenvalue of two matrices that transform alike under a
    re-parametrisation of the same span (Z -> Z A: M -> A^T M A, ...), so which directions are
    kept depends on the span and the physics only, not on how the weights are mixed.

    1. Massless directions. The reference metric N = M + l^2 rho D, D = sum_c vol_c G_c G_c^T
       (the squared displacement gradient at the cubature points G (C,K,3) with volumes cvol
       (C,) m^3), l = ``spacing`` m (the sample spacing), rho the mean density: the H1 norm of the
       displacement field. lambda in M v = lambda N v is the fraction of a direction's H1 norm
       that moves mass; lambda < ``mass_rtol`` (a field that strains the material while moving
       no sample point: unresolved by the sample points) is dropped. Before that, the numerical
       rank of the span: singular values of the column-equilibrated factor of N below
       ``span_rtol`` of the largest are dropped (directions the model's DOFs cannot resolve in
       float64; the solver computes in those DOFs, and below ~1e-8 the free-coordinate matrices
       B^T H B lose their positive definiteness to round-off). This cut is the one step that
       depends on the parametrisation, through its conditioning.
       The kept ones are M-orthonormal: B^T M B = I, so the mass matrix the solver uses is the
       identity, positive definite whatever the conditioning of M.
    2. Pinned directions. mu in M_fix v = mu M v, M_fix = sum over the pinned points (``fixed``
       (N,) bool and ``anchors``, as in :func:`remove_fixed_dofs`) of m_i h_i h_i^T, is the
       fraction of a direction's mass norm carried by the pinned points; the directions with mu
       > ``fix_fraction`` are eliminated, the others (M-orthonormal eigenvectors) kept, the
       pinned points' residual motion in them penalised (:mod:`gdgen.sim.potential`).

    Computed from the square-root factors (SVDs of the point rows), not from M, whose
    conditioning is the square of theirs."""
    K = hbasis.shape[1]
    sm = np.sqrt(mass)[:, None]
    rho = float(mass.sum() / max(cvol.sum(), 1e-300))
    C = G.shape[0]
    Grows = (np.sqrt(rho * cvol)[:, None, None] * spacing * np.transpose(G, (0, 2, 1))).reshape(3 * C, K)
    R = np.concatenate([hbasis * sm, Grows], 0)
    # columns equilibrated first: the rank cut then ignores how each DOF is scaled
    cn = np.linalg.norm(R, axis=0)
    D = 1.0 / np.where(cn > 0, cn, 1.0)
    _, S, Vt = np.linalg.svd(R * D, full_matrices=False)
    keep = S > span_rtol * S.max()
    T = D[:, None] * (Vt[keep].T / S[keep])                   # (K,r1): T^T N T = I
    _, s2, W = np.linalg.svd((hbasis * sm) @ T, full_matrices=False)  # lambda = s2^2 in [0, 1]
    ok = s2 ** 2 > mass_rtol
    B0 = (T @ W[ok].T) / s2[ok]                                # (K,r2): B0^T M B0 = I
    n_massless = K - B0.shape[1]
    rows, n_anchors = _pinned_rows(hbasis, mass, fixed, anchors)
    M_fix = np.zeros((K, K))
    n_removed = 0
    frac = np.zeros(B0.shape[1])
    basis = B0
    removed = np.zeros((K, 0))
    if rows:
        Hf = np.concatenate(rows, 0)
        M_fix = Hf.T @ Hf
        _, s3, W3 = np.linalg.svd(Hf @ B0, full_matrices=True)
        mu = np.zeros(B0.shape[1])
        mu[:len(s3)] = s3 ** 2                                 # mass fraction on the pins, descending
        free = mu <= fix_fraction
        basis = B0 @ W3[free].T
        removed = B0 @ W3[~free].T
        frac = mu[free]
        n_removed = int((~free).sum())
    M = (hbasis * mass[:, None]).T @ hbasis
    basis = np.ascontiguousarray(basis)
    return FixedDOFs(basis, np.ascontiguousarray(M @ basis), n_removed, M_fix, bool(rows), n_anchors,
                     n_massless=n_massless, identity=False, pinned_fraction=frac, removed=removed)


def slide_penalty(anchors: dict | None, K: int, mass: float) -> np.ndarray | None:
    """P (3K,3K) kg of a prismatic joint: 1/2 z^T P z = 1/2 sum_i m |(I - d d^T) Z h_i|^2, z =
    Z.ravel() for Z (3,K), over the joint's ``slide_points`` (weights ``slide_w``, each of mass
    ``mass`` kg), d = ``slide_direction``: the mass-weighted squared motion of the part off its
    slide. None without a slide in ``anchors``. Columns past the model's (SolverConfig.pin_enrich)
    are 0 here (they vanish on the pins only, not on the part)."""
    if anchors is None or anchors.get("slide_direction") is None:
        return None
    d = np.asarray(anchors["slide_direction"], float)
    d = d / np.linalg.norm(d)
    hs = point_basis(np.asarray(anchors["slide_points"], float), np.asarray(anchors["slide_w"], float))
    hs = np.concatenate([hs, np.zeros((len(hs), K - hs.shape[1]))], 1)
    return np.kron(np.eye(3) - np.outer(d, d), mass * hs.T @ hs)


def dirichlet_gate(points: np.ndarray, pinned: np.ndarray, ramp: float) -> tuple[np.ndarray, np.ndarray]:
    """g (N,) and grad g (N,3) 1/m of the gate g(x) = S(d(x) / ramp), d the distance (m) of
    ``points`` (N,3) m to the nearest of ``pinned`` (P,3) m, S(t) = 3t^2 - 2t^3 (1 for t >= 1):
    0 with zero slope on the pinned points, 1 beyond ``ramp`` (m)."""
    P = np.asarray(points, float)
    F = np.asarray(pinned, float)
    d, k = nearest(P, F)
    diff = P - F[k]
    t = np.clip(d / ramp, 0.0, 1.0)
    g = t * t * (3 - 2 * t)
    dg = np.where((t < 1.0)[:, None], (6 * t * (1 - t) / ramp)[:, None] * diff / np.maximum(d, 1e-300)[:, None], 0.0)
    return g, dg


@dataclass
class PinEnrichment:
    """Fields added at the pins (``SolverConfig.pin_enrich``): for each direction v the pins
    eliminate, the gated field g(x) u_v(x), u_v = h(x) . v. V (K0,n) the eliminated directions
    in the model's DOFs; pinned (P,3) m the gate's Dirichlet points; ramp (m)."""

    V: np.ndarray
    pinned: np.ndarray
    ramp: float

    def point_columns(self, points: np.ndarray, h0: np.ndarray) -> np.ndarray:
        """(M,n) extra point-basis columns at ``points`` (M,3) m whose model point basis is h0 (M,K0)."""
        g, _ = dirichlet_gate(points, self.pinned, self.ramp)
        return g[:, None] * (h0 @ self.V)

    def gradient_columns(self, points: np.ndarray, h0: np.ndarray, G0: np.ndarray) -> np.ndarray:
        """(C,n,3) extra dF/dZ rows: grad (g u_v) = g grad u_v + u_v grad g, for points (C,3) m,
        h0 (C,K0), G0 (C,K0,3) the model's point and gradient bases there."""
        g, dg = dirichlet_gate(points, self.pinned, self.ramp)
        u = h0 @ self.V                                          # (C,n)
        gu = np.einsum("ckb,kn->cnb", G0, self.V)                # (C,n,3)
        return g[:, None, None] * gu + u[:, :, None] * dg[:, None, :]


class ReducedSystem:
    """Static model of the reduced solver (newton-style Model): built once from a
    :class:`ReducedModel`, the pinned sample points and the solver's cubature settings.

    Attributes (N sample points, C cubature points, K = 4(J+1) DOFs per axis, r free ones):
    X (N,3) m rest positions; hbasis (N,K) point basis; mass (N,) kg; M (K,K) kg reduced mass
    matrix; scale_len (m) rest bounding-box diagonal; cub (C,) indices of the cubature points,
    ordered by warp cluster; cvol (C,) m^3 their volumes rescaled to the total volume; G (C,K,3)
    dF/dZ; Gv (C,3,K) volume-weighted dF/dZ; G2I (K+3, 3C) = [G2; E] with F = [Z | I3] G2I;
    n_clusters and cluster_bounds (k+1,) of the warp clusters; E (C,4) Pa moduli rows (E_iso,
    E_aniso_1..3) at the cubature points; axes (3,3) anisotropy axes (rows); nu Poisson ratio;
    fixed (N,) bool; dofs (:class:`FixedDOFs`): basis (K,r), n_removed, M_fix, n_anchors;
    M_free (r,r) kg = B^T M B; Q (3K,3r) = I3 x basis; P_slide (3K,3K) kg or None: a prismatic
    joint's penalty metric (:func:`slide_penalty`); enrichment (:class:`PinEnrichment` or
    None): with ``SolverConfig.pin_enrich`` the gated eliminated directions appended as the last
    K - 4(J+1) columns of hbasis and G."""

    def __init__(self, model: ReducedModel, fixed: np.ndarray | None, cfg: SolverConfig):
        X = np.asarray(model.rest_points, np.float64)
        n = len(X)
        self.model = model
        self.X = X
        self.K = 4 * model.n_handles
        self.hbasis = point_basis(X, model.w)                    # (N,K)
        self.mass = np.asarray(model.mass, np.float64)
        self.mtot = float(self.mass.sum())
        self.M = reduced_mass_matrix(self.hbasis, self.mass)     # (K,K)
        self.h_max = float(np.linalg.norm(self.hbasis, axis=1).max())
        self.scale_len = float(np.linalg.norm(X.max(0) - X.min(0))) or 1.0
        # cubature subset, volumes rescaled so the total volume is kept
        rng = np.random.default_rng(cfg.seed)
        nc = min(int(cfg.n_cubature), n)
        idx = np.sort(rng.choice(n, nc, replace=False)) if nc < n else np.arange(n)
        # spatial clusters of the cubature points for the warped lagged Hessian, each contiguous in
        # the cubature order (so that its part of the Hessian is one range of the assembly)
        self.n_clusters = 0
        self.cluster_bounds = None
        if int(cfg.warp_clusters) > 0:
            lab = spatial_clusters(X[idx], int(cfg.warp_clusters))
            order = np.argsort(lab, kind="stable")
            idx, lab = idx[order], lab[order]
            self.n_clusters = int(lab.max()) + 1
            self.cluster_bounds = np.searchsorted(lab, np.arange(self.n_clusters + 1)).astype(np.int32)
        self.cub = idx
        self.cvol = np.asarray(model.volume, np.float64)[idx]
        self.cvol = self.cvol * (np.sum(model.volume) / self.cvol.sum())
        self.G = gradient_basis(X[idx], model.w[idx], model.grad_w[idx])  # (C,K,3)
        vol = np.asarray(model.volume, np.float64)
        self.fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
        anchors = getattr(model, "joint_anchors", None)
        spacing = float(np.cbrt(vol.sum() / n))
        self.enrichment = None
        if cfg.pin_enrich > 0 and cfg.basis == "mass" and (self.fixed.any() or anchors is not None):
            self._enrich(X, idx, vol, anchors, spacing, cfg)
        self.Gv = aligned_empty((len(idx), 3, self.K))   # (C,3,K) volume-weighted dF/dZ
        self.Gv[:] = (self.G * self.cvol[:, None, None]).transpose(0, 2, 1)
        # [q, (n,d)]: F = I + Z G2; G2.T (a view) is dF/dZ in [(n,d), q] for the gradient. G2 is the
        # top of G2I = [G2; E], E[b', (n,b)] = d_b'b, so that F = [Z | I3] G2I is one GEMM with the
        # identity included (three strided += passes over F cost ~30 % of that GEMM)
        nc_ = len(idx)
        self.G2I = aligned_empty((self.K + 3, 3 * nc_))
        self.G2I[:self.K] = self.G.transpose(1, 0, 2).reshape(self.K, -1)
        self.G2I[self.K:] = np.tile(np.eye(3), (1, nc_))
        self.G2 = self.G2I[:self.K]
        E = np.asarray(model.E, np.float64)
        if E.ndim == 1:
            E = np.stack([E, np.zeros_like(E), np.zeros_like(E), np.zeros_like(E)], 1)
        self.E = E[idx]
        self.axes = np.ascontiguousarray(model.axes, np.float64)
        self.nu = model.nu
        # fixed points: eliminate dominant directions, penalise the rest
        if cfg.basis == "mass":
            if not (np.isfinite(self.mass).all() and (self.mass > 0).all()):
                raise ValueError(f"ReducedModel.mass: expected finite masses > 0 kg at every sample point "
                                 f"(min {float(np.min(self.mass)):.3g})")
            self.dofs = mass_orthonormal_dofs(self.hbasis, self.mass, self.G, self.cvol, self.fixed, anchors,
                                              cfg.mass_rtol, cfg.fix_fraction, spacing, cfg.span_rtol)
        else:
            self.dofs = remove_fixed_dofs(self.hbasis, self.mass, self.fixed, anchors, cfg.fix_rtol)
        # the Newton loop works in the free coordinates d (3, r): Z = d B^T, gradient g B, and the
        # update's mass norm |d B^T|_M = |d|_{B^T M B}
        self.basis_t = np.ascontiguousarray(self.basis.T)
        if self.dofs.identity:
            self.M_free = self.M
        elif cfg.basis == "mass":  # from the factor: B^T M B = (sqrt(m) h B)^T (sqrt(m) h B) = I up to round-off
            hb = self.hbasis @ self.basis * np.sqrt(self.mass)[:, None]
            self.M_free = hb.T @ hb
        else:
            self.M_free = self.basis.T @ self.M @ self.basis
        self.Q = np.kron(np.eye(3), self.basis)          # (3K,3r) I3 x basis
        # a prismatic joint: its part's motion off the slide direction, penalised like the pins' residual
        self.P_slide = slide_penalty(anchors, self.K, float(self.mass.mean()))

    def _enrich(self, X, idx, vol, anchors, spacing, cfg):
        """Append the gated eliminated directions (:class:`PinEnrichment`) to the point and
        gradient bases: K grows by the number of directions the pins eliminate."""
        if not (np.isfinite(self.mass).all() and (self.mass > 0).all()):
            return  # rejected by name below
        pre = mass_orthonormal_dofs(self.hbasis, self.mass, self.G, self.cvol, self.fixed, anchors,
                                    cfg.mass_rtol, cfg.fix_fraction, spacing, cfg.span_rtol)
        if pre.removed is None or pre.removed.shape[1] == 0:
            return
        pinned = [X[self.fixed]]
        if anchors is not None and len(anchors["points"]):
            pinned.append(np.asarray(anchors["points"], float))
        enr = PinEnrichment(pre.removed, np.concatenate(pinned, 0), float(cfg.pin_enrich) * spacing)
        h0c = self.hbasis[idx]
        self.G = np.ascontiguousarray(np.concatenate([self.G, enr.gradient_columns(X[idx], h0c, self.G)], 1))
        self.hbasis = np.concatenate([self.hbasis, enr.point_columns(X, self.hbasis)], 1)
        self.K = self.hbasis.shape[1]
        self.M = reduced_mass_matrix(self.hbasis, self.mass)
        self.h_max = float(np.linalg.norm(self.hbasis, axis=1).max())
        self.enrichment = enr

    # the fixed-DOF removal, read often
    @property
    def basis(self) -> np.ndarray:
        """(K,r) free directions."""
        return self.dofs.basis

    @property
    def n_removed(self) -> int:
        return self.dofs.n_removed

    @property
    def n_massless(self) -> int:
        return self.dofs.n_massless

    @property
    def identity_basis(self) -> bool:
        """The free directions are the DOFs themselves (nothing removed, ``basis = "svd"``)."""
        return self.dofs.identity

    @property
    def has_pins(self) -> bool:
        """Any pinned point, joint anchor or slide penalty (the penalty block of the potential)."""
        return self.dofs.has_pins or self.P_slide is not None

    @property
    def n_anchors(self) -> int:
        return self.dofs.n_anchors

    # ------------------------------------------------------------------ maps
    def positions(self, Z: np.ndarray) -> np.ndarray:
        """x (N,3) m of the sample points for DOFs Z (3,K)."""
        return self.X + self.hbasis @ Z.T

    def deformation_gradients(self, Z: np.ndarray) -> np.ndarray:
        """F (C,3,3) at the cubature points for DOFs Z (3,K)."""
        return np.eye(3)[None] + np.matmul(Z, self.G)

    def project(self, Z: np.ndarray) -> np.ndarray:
        """Z (3,K) -> its projection onto the free directions: M-orthogonal (the nearest in kinetic
        energy) with ``basis = "mass"``, Euclidean with ``"svd"``."""
        return (Z @ self.dofs.dual) @ self.basis.T

    def to_free(self, H: np.ndarray) -> np.ndarray:
        """(3K,3K) -> (3r,3r): Q^T H Q with Q = I3 x basis (the free directions); H itself when
        nothing is removed."""
        if self.dofs.identity:
            return H
        Q = self.Q
        return Q.T @ H @ Q

    def external_load(self, gravity, forces=None) -> np.ndarray:
        """F_ext (3,K) N = sum_i (m_i g + f_i) h_i^T; gravity (3,) m/s^2, forces (N,3) N or None."""
        f = self.mass[:, None] * np.asarray(gravity, np.float64)[None]
        if forces is not None:
            f = f + np.asarray(forces, np.float64)
        return f.T @ self.hbasis

    def frames_to_points(self, Zs: np.ndarray, points=None, w=None) -> np.ndarray:
        """(T,3,K) -> (T,N,3) m positions of the sample points (or of ``points`` (M,3) m with
        weights ``w`` (M,J+1))."""
        if points is None:
            return self.X[None] + np.einsum("np,tap->tna", self.hbasis, Zs)
        hb = point_basis(points, w)
        if self.enrichment is not None:
            hb = np.concatenate([hb, self.enrichment.point_columns(np.asarray(points, float), hb)], 1)
        return np.asarray(points)[None] + np.einsum("np,tap->tna", hb, Zs)

    def project_points(self, x: np.ndarray) -> np.ndarray:
        """Z (3,K) = argmin_Z sum_i m_i |X_i + Z h_i - x_i|^2 within the free (non-fixed) space;
        x (N,3) m."""
        B = self.basis
        R = ((x - self.X) * self.mass[:, None]).T @ self.hbasis  # (3,K)
        Mr = B.T @ self.M @ B
        Y = np.linalg.solve(Mr + 1e-12 * np.trace(Mr) * np.eye(len(Mr)), (R @ B).T).T
        return Y @ B.T
