"""Reduced-order implicit (backward-Euler) Newton simulator over handle DOFs.

DOFs: Z (3,K), K = 4(J+1), Z[a, 4j+c] = z[j,a,c] with z (J+1,3,4) = [A_j - I | b_j] of
:class:`gdgen.reduced_model.ReducedModel`. Every point moves linearly in Z:

    x_i(Z) = X_i + Z h_i,        h_i[4j+c] = w_ij (X_i, 1)_c                (K,)
    F_c(Z) = I + Z G_c,          G_c[4j+c', b] = w_cj d_c'b + (X_c, 1)_c' grad w_cj,b   (K,3)

so h_i and G_c are precomputed once per model (dF/dZ is constant).

Step (time step h, state Z_n, V_n): minimise the incremental potential

    E(Z) = 1/(2h^2) |Z - Z_n - h V_n|^2_M + s sum_c vol_c W(F_c(Z)) - <F_ext, Z>
           + gamma/(2h) sum_c D'_c(F_c(Z), F_c(Z_n))           (strain-rate damping)
           + c_fix/(2h^2) sum_{i fixed} m_i |Z h_i|^2          (residual fixed-point penalty)
           + floor penalty c_floor/(2h^2) m_i max(0, z_f - x_iz)^2 + lagged friction

with the reduced mass matrix M = sum_i m_i h_i h_i^T (K,K) over all sample points,
F_ext = sum_i (m_i g + f_i) h_i^T, and |X|^2_M = sum_a X_a M X_a^T. The elastic term sums
over a cubature subset of the sample points with volumes rescaled to the total volume.
Damping (Kelvin-Voigt viscosity gamma x the elastic moduli at rest on the Green-strain rate):
D'_c = vol_c s [2 mu |S|^2 + lam tr(S)^2 + 4 sum_k alpha_k (a_k . S a_k)^2] with
S = (F^T F - F_n^T F_n) / 2 the step's Green-strain increment
(:func:`gdgen.sim.kernels.stress_eval_damped`). Near rest it is Rayleigh stiffness damping
gamma K_0 (K_0 the elastic Hessian at F = I) to leading order; unlike gamma K_0, or any lagged
K, a rigid motion of any configuration (F -> R F) dissipates nothing, and it is a property of
the model alone: no solver setting changes it.
Fixed points: the directions of span{h_i : i fixed} with singular values
above ``fix_rtol`` of the largest are eliminated exactly (hard constraint on the reduced
space, "fixed DOFs removed"), the small remainder is penalised. The model's joint anchors
(``ReducedModel.joint_anchors``: points with their own w, inferred from an observation by
:mod:`gdgen.fit.anchors`) are pinned the same way, as points of mean sample mass: anchors on a
hinge line leave the moving part only its rotation about that line. Floor: penalty per sample
point (stiffness relative to mass, so the static penetration is g h^2 / c_floor) with
Huber-smoothed Coulomb friction mu lambda_n f(|u_T|) using the normal force lambda_n from
the start of the step (lagged, as in IPC).

Newton: PSD Hessian (see :mod:`gdgen.sim.kernels`), Cholesky factorisation (LAPACK), Armijo
backtracking. A step stops when the estimated distance of the current iterate to the step's
minimiser, |d|_M / (1 - rho) with d the update computed there and rho = |d| / |s_prev| the observed
contraction (capped at 0.95; |d|_M alone at the first iterate), has a mass-weighted RMS below
``tol`` (x bbox diagonal, m), or at the cap ``max_iter``; that iterate is returned (every returned
iterate has had its energy checked). Per-step iterations/convergence are recorded in ``stats``.
NaN or unbounded states raise :class:`gdcore.methods.Diverged`. With ``hessian_reuse`` (default)
the elastic Hessian is lagged (modified Newton): kept across iterations and steps, reassembled
when an iteration makes the gradient norm grow by ``refresh_ratio`` (2 by default) or a step
reaches ``refresh_iter`` iterations; the damping's Hessian enters as its Gauss-Newton part
gamma/h sum_c vol_c dS^T C_visc dS (exact at the step start, where S = 0; PSD), assembled and
lagged with the elastic one; the kinetic, fixed and floor terms are exact every iteration. Without a floor the Newton
matrix is then constant between refreshes and warps and its factorisation is reused. The lagged
Hessian is *rotation-warped* (``warp_clusters``, :mod:`gdgen.sim.warp`): the cubature points form
spatial clusters, each cluster's part of the Hessian is kept, and at the start of a step each is
rotated by the rotation its points have turned through since the assembly (exact for a rigidly
turned cluster, since W(R F) = W(F) and F is linear in Z), whenever some cluster has turned by more
than ``warp_angle``. Every accepted iterate still decreases the energy (Armijo); only the direction
uses the lagged matrix. The direction is quasi-Newton with the lagged Newton matrix as the initial
inverse Hessian (Liu et al. 2017): the secant pairs of accepted iterates correct it (L-BFGS,
``quasi_newton = "lbfgs"``, default; or an explicit full-memory BFGS inverse without a floor,
"bfgs"). Without a floor the pairs are carried from step to step while the matrix is unchanged
(the elastic and kinetic parts of each step's potential differ from the last only by linear terms;
the damping term's metric follows F_n, a slow change the line search absorbs).
Newton starts from a
constant-acceleration prediction Z_n + h V_n + h (V_n - V_{n-1}) when a step continues the
previous one (``predictor``); the minimiser does not depend on the start.

Cost (J = 8, 1000 cubature points, this project's 2-vCPU machine): one energy + gradient
evaluation ~0.09 ms undamped, ~0.11 ms damped (F of all points in one GEMM with the identity
folded in, energy, damping and stress in one prepared Taichi launch, the gradient in one GEMM,
operands cache-line aligned); one Hessian assembly ~2.2 ms (per-point projected 9x9 Hessians in
one Taichi launch, their contraction with dF/dZ in batched matmuls and the sum over points in
GEMMs, chunked to stay in L2); a re-warp and refactorisation ~0.15 ms. ``scripts/benchmark_sim.py``
(a clamped bar released from rest, gamma = 0.01 s): ~3.5 Newton iterations per step over the
30-step release transient with warping against ~6.4 without (see ``docs/results/benchmark_sim.md``
for steps/s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.blas import dsymv
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs
from threadpoolctl import threadpool_limits

from gdcore.methods import Diverged
from gdgen.reduced_model import ReducedModel
from gdgen.sim.lbfgs import InverseBFGS, SecantHistory
from gdgen.sim.kernels import (HESSIAN_BLOCKS, cluster_rotations, damping_gn_numpy, damping_numpy,
                               damping_reference_eval, eval_points, hessian_blocks, lame, stress_eval,
                               stress_eval_damped)
from gdgen.sim.warp import free_cluster_blocks, rotation_angles, spatial_clusters, warp_matrix
from gdcore.runtime import PreparedLaunch


@dataclass
class SolverConfig:
    """Numerical settings of the reduced solver (SI units)."""

    n_cubature: int = 1000          # elastic quadrature points (subset of the sample points)
    substeps: int = 1               # backward-Euler steps per frame
    max_iter: int = 30              # Newton iterations cap per step
    tol: float = 1e-5               # stop: estimated RMS mass-weighted distance to the step's minimiser, x bbox diag
    stiffness_scale: float = 1.0    # s: global multiplier of every modulus
    damping: float = 0.0            # gamma (s): strain-rate (Kelvin-Voigt) damping, gamma x the elastic moduli
    stable: bool = True             # rest-stable Neo-Hookean correction (see kernels)
    project: int = 2                # 2 analytic iso eigensystem clamp (Taichi), 3 full 9x9 eigh clamp (numpy), 0 none
    fix_rtol: float = 1e-3          # singular-value ratio above which fixed directions are removed
    c_fix: float = 1e3              # residual fixed penalty relative to mass / h^2
    c_floor: float = 1e2            # floor penalty relative to mass / h^2
    friction_eps: float = 1e-3      # m/s, Huber velocity of the smoothed Coulomb friction
    max_extent: float = 1e3         # x bbox diag: a state further away is a divergence
    # modified Newton: reuse the last assembled elastic Hessian (the costly part: ~50 MFlop, ~2.2 ms
    # at J = 8, 1000 cubature points) across iterations and steps, reassembled as below. False: a
    # fresh Hessian every iteration.
    hessian_reuse: bool = True
    # with the quasi-Newton corrections a refresh (~12 iterations' worth) rarely pays: reassemble
    # only when an iteration doubles the gradient norm (the model is off) or a step has taken
    # ``refresh_iter`` iterations (and again at 2x, ...). Use ~0.5 for plain modified Newton
    # (lbfgs = 0). J = 8 / 1000 points, 30 damped steps, before warping: 0.9 -> 5.4 iterations +
    # 0.33 Hessians per step, 2.0 with refresh_iter 10 -> 6.4 + 0.07, about 1.5x faster
    # (docs/results/benchmark_sim.md)
    refresh_ratio: float = 2.0
    refresh_iter: int = 10
    # Newton start from a constant-acceleration extrapolation of the previous step (else Z_n + h V_n)
    predictor: bool = True
    # secant (quasi-Newton) updates of the lagged Newton matrix from accepted iterates, carried
    # across steps without a floor while the matrix is unchanged. "lbfgs": the last ``lbfgs`` pairs
    # in the limited-memory recursion on the matrix's Cholesky factor; "bfgs": every pair since the
    # last new matrix updates an explicit (3r x 3r) inverse (no floor; with a floor the
    # limited-memory form is used, as the floor's Hessian changes every iteration). "bfgs" was the
    # faster one before warping (long-lived matrices, many pairs); with warping a matrix lives ~1
    # step, the pairs are few (the two are then the same matrix) and the explicit inverse (potri,
    # ~5 solves) does not pay (docs/results/benchmark_sim.md)
    quasi_newton: str = "lbfgs"
    # pairs of the limited-memory form; 0: no secant updates at all (plain modified Newton)
    lbfgs: int = 16
    # rotation-warped lagged Hessian (gdgen.sim.warp): the cubature points form this many spatial
    # clusters; at the start of each step every cluster's part of the lagged Hessian is rotated by
    # the rotation its points turned through since the assembly (0: no warping). A re-warp resets the
    # secant pairs, so it is done only when some cluster has turned by more than warp_angle (rad)
    # since the last one.
    warp_clusters: int = 8
    warp_angle: float = 0.03
    seed: int = 0


@dataclass
class StepStats:
    iterations: int
    converged: bool
    energy_decrease: float
    line_search_halvings: int = 0


def handle_index(z: np.ndarray) -> np.ndarray:
    """z (J+1,3,4) -> Z (3,4(J+1))."""
    return np.ascontiguousarray(np.transpose(z, (1, 0, 2)).reshape(3, -1))


def handle_unindex(Z: np.ndarray) -> np.ndarray:
    """Z (3,4(J+1)) -> z (J+1,3,4)."""
    return np.ascontiguousarray(np.transpose(Z.reshape(3, -1, 4), (1, 0, 2)))


def point_basis(points: np.ndarray, w: np.ndarray) -> np.ndarray:
    """h (N,K): x(Z) = X + Z h for points X (N,3) with weights w (N,J+1)."""
    xh = np.concatenate([points, np.ones((len(points), 1))], 1)
    return np.einsum("nj,nc->njc", w, xh).reshape(len(points), -1)


def gradient_basis(points: np.ndarray, w: np.ndarray, grad_w: np.ndarray) -> np.ndarray:
    """G (N,K,3): F = I + Z G_n."""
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


_HESSIAN_CHUNK = 128  # points per chunk of the Hessian contraction (see ReducedSolver._hessian_at_F)


def _chol_solve(c, b: np.ndarray) -> np.ndarray:
    """A^-1 b from the lower Cholesky factor c of A (LAPACK potrf): potrs directly (scipy's
    cho_solve wrapper costs ~15 us of checks per call, more than the 100 x 100 solve itself)."""
    x, info = dpotrs(c, b, lower=1)
    if info != 0:
        raise Diverged(f"Cholesky solve failed (LAPACK info {info})")
    return x


class ReducedSolver:
    """Backward-Euler Newton integrator of a :class:`ReducedModel` (see module docstring).

    fixed (N,) bool mask of the sample points; floor (z, friction) or None.
    """

    def __init__(self, model: ReducedModel, dt: float, fixed: np.ndarray | None = None,
                 floor=None, config: SolverConfig | None = None):
        self.model = model
        self.cfg = cfg = config or SolverConfig()
        if cfg.quasi_newton not in ("bfgs", "lbfgs"):
            raise ValueError(f"SolverConfig.quasi_newton must be 'bfgs' or 'lbfgs', got {cfg.quasi_newton!r}")
        if int(cfg.warp_clusters) < 0 or not cfg.warp_angle >= 0:
            raise ValueError(f"SolverConfig.warp_clusters and warp_angle must be >= 0, got "
                             f"{cfg.warp_clusters!r}, {cfg.warp_angle!r}")
        if int(cfg.refresh_iter) < 1 or not cfg.refresh_ratio > 0:
            raise ValueError(f"SolverConfig.refresh_iter must be >= 1 and refresh_ratio > 0, got "
                             f"{cfg.refresh_iter!r}, {cfg.refresh_ratio!r}")
        self.dt = float(dt)
        self.h = self.dt / max(1, int(cfg.substeps))
        X = np.asarray(model.rest_points, np.float64)
        n = len(X)
        self.X = X
        self.K = 4 * model.n_handles
        self.hbasis = point_basis(X, model.w)                    # (N,K)
        self.mass = np.asarray(model.mass, np.float64)
        self._mtot = float(self.mass.sum())
        self.M = (self.hbasis * self.mass[:, None]).T @ self.hbasis  # (K,K)
        self._h_max = float(np.linalg.norm(self.hbasis, axis=1).max())
        self.scale_len = float(np.linalg.norm(X.max(0) - X.min(0))) or 1.0
        # cubature subset, volumes rescaled so the total volume is kept
        rng = np.random.default_rng(cfg.seed)
        nc = min(int(cfg.n_cubature), n)
        idx = np.sort(rng.choice(n, nc, replace=False)) if nc < n else np.arange(n)
        # spatial clusters of the cubature points for the warped lagged Hessian, each contiguous in
        # the cubature order (so that its part of the Hessian is one range of the assembly)
        self.n_clusters = 0
        if int(cfg.warp_clusters) > 0:
            lab = spatial_clusters(X[idx], int(cfg.warp_clusters))
            order = np.argsort(lab, kind="stable")
            idx, lab = idx[order], lab[order]
            self.n_clusters = int(lab.max()) + 1
            self._cluster_bounds = np.searchsorted(lab, np.arange(self.n_clusters + 1)).astype(np.int32)
        self.cub = idx
        vol = np.asarray(model.volume, np.float64)
        self.cvol = vol[idx] * (vol.sum() / vol[idx].sum())
        self.G = gradient_basis(X[idx], model.w[idx], model.grad_w[idx])  # (C,K,3)
        self.Gv = aligned_empty((len(idx), 3, self.K))   # (C,3,K) volume-weighted dF/dZ
        self.Gv[:] = (self.G * self.cvol[:, None, None]).transpose(0, 2, 1)
        self._Hb = self._Y = None  # scratch of the Hessian assembly
        # [q, (n,d)]: F = I + Z G2; G2.T (a view) is dF/dZ in [(n,d), q] for the gradient. G2 is the
        # top of G2I = [G2; E], E[b', (n,b)] = d_b'b, so that F = [Z | I3] G2I is one GEMM with the
        # identity included (three strided += passes over F cost ~30 % of that GEMM)
        nc_ = len(idx)
        self._G2I = aligned_empty((self.K + 3, 3 * nc_))
        self._G2I[:self.K] = self.G.transpose(1, 0, 2).reshape(self.K, -1)
        self._G2I[self.K:] = np.tile(np.eye(3), (1, nc_))
        self.G2 = self._G2I[:self.K]
        self._Zaug = np.zeros((3, self.K + 3))
        self._Zaug[:, self.K:] = np.eye(3)
        self._F3 = aligned_empty((3, len(idx), 3))              # scratch: F[a,n,b], vol P[a,n,b]
        self._Pv = aligned_empty((3, len(idx), 3))
        self._Fn3 = aligned_empty((3, len(idx), 3))             # F at the step start (damping)
        self._F3_Z = np.full((3, self.K), np.nan)               # the Z whose F is in _F3
        self._ref = aligned_empty((len(idx), 9))                # its C_n = F_n^T F_n and a_k . C_n a_k
        self._gam = np.zeros(1)                                 # gamma / h of the current step context
        self._gam_H = np.zeros(1)                               # gamma / h of the Hessian being assembled
        E = np.asarray(model.E, np.float64)
        if E.ndim == 1:
            E = np.stack([E, np.zeros_like(E), np.zeros_like(E), np.zeros_like(E)], 1)
        self.E = E[idx]
        self.axes = np.ascontiguousarray(model.axes, np.float64)
        self.set_stiffness_scale(cfg.stiffness_scale)
        # fixed points: eliminate dominant directions, penalise the rest
        self.fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
        self.basis = np.eye(self.K)                                # (K,r) free directions
        self.M_fix = np.zeros((self.K, self.K))
        self.n_removed = 0
        rows = []  # sqrt(m) h_i of every pinned point: fixed sample points, then joint anchors
        if self.fixed.any():
            rows.append(self.hbasis[self.fixed] * np.sqrt(self.mass[self.fixed])[:, None])
        anchors = getattr(model, "joint_anchors", None)
        self.n_anchors = 0 if anchors is None else len(anchors["points"])
        if self.n_anchors:
            # an anchor pins like a sample point of mean mass at that place, with the moving part's w
            rows.append(point_basis(np.asarray(anchors["points"], float), np.asarray(anchors["w"], float))
                        * np.sqrt(float(self.mass.mean())))
        self.has_pins = bool(rows)
        if rows:
            Hf = np.concatenate(rows, 0)
            _, sv, Vt = np.linalg.svd(Hf, full_matrices=True)
            r = int(np.sum(sv > cfg.fix_rtol * sv.max()))
            self.basis = np.ascontiguousarray(Vt[r:].T)
            self.n_removed = r
            self.M_fix = Hf.T @ Hf
        # the Newton loop works in the free coordinates d (3, r): Z = d B^T, gradient g B, and the
        # update's mass norm |d B^T|_M = |d|_{B^T M B}
        self._basis_t = np.ascontiguousarray(self.basis.T)
        self._M_free = self.M if self.n_removed == 0 else self.basis.T @ self.M @ self.basis
        self.floor = floor
        self._H_free = None  # lagged elastic Hessian in the free coordinates (3r,3r) for hessian_reuse
        self._H_gh, self._H_Z = 0.0, None  # the gamma / h and Z it was assembled with
        self._A_free = None  # _quad in the free coordinates, rebuilt with it (make_context)
        self.warps = 0  # re-warps of the lagged Hessian (SolverConfig.warp_clusters)
        self._H_version = 0  # bumped at every assembly: key of the cached Newton factor
        self._newton_inv_key = self._newton_fac_key = None
        self._last = None  # (Z, V, V_in) of the last step, for the predictor
        self._kron_key = None  # (h, c_fix) of the cached _kron_blocks
        self._quad_key = None  # (h, c_fix, gamma / h) of the cached quadratic-term matrix
        self._secant_carry = (None, None)  # quasi-Newton model of the last step, keyed as in _step
        self.hessian_assemblies = 0
        self.stats: list[StepStats] = []
        self.energy_trace: list[list[float]] | None = None

    # ------------------------------------------------------------------ parameters
    def set_stiffness_scale(self, s: float):
        self.stiffness_scale = float(s)
        self._H_free = None
        self._newton_inv_key = self._newton_fac_key = None
        E = self.E * self.stiffness_scale
        self.mu, self.lam, self.alpha = lame(E[:, 0], E[:, 1:4], self.model.nu)
        # strain-rate damping moduli (2 mu, lam, 4 alpha) with the linear Lame lam (before the shift below)
        self._visc = np.ascontiguousarray(np.column_stack([2.0 * self.mu, self.lam, 4.0 * self.alpha]))
        if self.cfg.stable:
            # stable Neo-Hookean linearises to Lame (lam - mu, mu): shift so that small strains
            # follow linear elasticity with the given (E, nu) (Smith et al. 2018, sec. 3.4)
            self.lam = self.lam + self.mu
        # (C,6) rows (vol, mu, lam, alpha_1..3) for the stress kernel of the order-1 path
        self._mat = np.ascontiguousarray(np.column_stack([self.cvol, self.mu, self.lam, self.alpha]))
        self._eout = np.empty(1)
        # bound once to the scratch buffers: each evaluation only writes F into _F3 and relaunches
        self._stress_launch = PreparedLaunch(stress_eval, self._F3, self._mat, self.axes,
                                             float(bool(self.cfg.stable)), self._Pv, self._eout)
        self._ref_launch = PreparedLaunch(damping_reference_eval, self._Fn3, self.axes, self._ref)
        self._damped_launch = PreparedLaunch(stress_eval_damped, self._F3, self._mat, self.axes,
                                             float(bool(self.cfg.stable)), self._ref, self._visc, self._gam,
                                             self._Pv, self._eout)
        self._hessian_launch: dict[int, PreparedLaunch] = {}  # per Hessian mode, bound to _mat
        if self.n_clusters:
            self._Rc = np.empty((self.n_clusters, 3, 3))       # cluster rotations at the F in _F3
            self._rot_launch = PreparedLaunch(cluster_rotations, self._F3, self._mat, self._cluster_bounds, self._Rc)

    # ------------------------------------------------------------------ energy pieces
    def positions(self, Z: np.ndarray) -> np.ndarray:
        """x (N,3) m of the sample points for DOFs Z (3,K)."""
        return self.X + self.hbasis @ Z.T

    def deformation_gradients(self, Z: np.ndarray) -> np.ndarray:
        """F (C,3,3) at the cubature points."""
        return np.eye(3)[None] + np.matmul(Z, self.G)

    def elastic(self, Z: np.ndarray, order: int = 2, project: int | None = None):
        """Elastic energy s sum_c vol_c W(F_c) (J), gradient (3,K) and Hessian (3K,3K).

        F of all cubature points in one GEMM, energy and stress in one Taichi launch
        (:func:`stress_eval`), the gradient in one GEMM; order 2 adds :meth:`elastic_hessian`."""
        return self._elastic(Z, order, project, damped=False)

    def _elastic(self, Z, order, project=None, damped=False):
        """:meth:`elastic`; ``damped``: plus the strain-rate dissipation from the F_n and gamma / h
        of the last :meth:`make_context` (:func:`stress_eval_damped`; no Hessian term)."""
        n = self.G.shape[0]
        self._fill_F(Z)
        (self._damped_launch if damped else self._stress_launch).launch()  # -> energy in _eout, vol P in _Pv
        # G2.T (a view, not a transposed copy): the second GEMM reads the matrix the first just streamed
        g = self._Pv.reshape(3, 3 * n) @ self.G2.T if order >= 1 else None
        H = self._hessian_at_F(project) if order >= 2 else None
        return float(self._eout[0]), g, H

    def elastic_hessian(self, Z: np.ndarray, project: int | None = None) -> np.ndarray:
        """PSD (``project`` 2 or 3) or exact (0) elastic Hessian (3K,3K) at Z, J per unit Z^2."""
        self._fill_F(Z)
        return self._hessian_at_F(project)

    def _fill_F(self, Z, out=None):
        """F of every cubature point into ``out`` (default the scratch _F3) in the layout
        out[a, n, b] = F_n[a, b]: one GEMM [Z | I3] [G2; E]. The Z of the scratch's F is kept
        (``_F3_Z``): the next step's F_n is usually the last F evaluated, a copy instead of a GEMM."""
        self._Zaug[:, :self.K] = Z
        np.matmul(self._Zaug, self._G2I, out=(self._F3 if out is None else out).reshape(3, -1))
        if out is None:
            self._F3_Z[...] = Z

    def _hessian_at_F(self, project=None, clusters=False, gh=0.0):
        """sum_n vol_n dF_n/dZ^T H_n dF_n/dZ (3K,3K) at the F in _F3; ``clusters``: also each
        spatial cluster's part as the assembly buffers (k, K, 6K) of :func:`free_cluster_blocks`;
        ``gh`` = gamma/h > 0: H_n plus gamma/h x the per-point Gauss-Newton Hessian of the
        strain-rate dissipation (:func:`gdgen.sim.kernels.hessian_blocks`; the Newton matrix).

        Hs[(a,p),(c,q)] = sum_n vol_n sum_{b,d} G[n,p,b] H_n[(a,b),(c,d)] G[n,q,d]: one Taichi
        launch forms the per-point Hessians (in registers) and writes the entries of the 6 blocks
        a <= c (:func:`hessian_blocks`), one batched matmul contracts them with Gv, one GEMM with
        G2 sums over points; the 3 blocks c < a are transposes (H_n is symmetric). ``project = 3``
        takes the per-point 9x9 Hessians from :func:`eval_points`, clamps their eigenvalues in
        NumPy and contracts them in NumPy (a slow reference of the analytic projection)."""
        project = self.cfg.project if project is None else project
        Gv = self.Gv                                        # (C,3,K) volume-weighted dF/dZ
        n, K = Gv.shape[0], self.K
        # point ranges summed separately: the clusters (contiguous), or all points at once
        ranges = (list(zip(self._cluster_bounds[:-1], self._cluster_bounds[1:])) if clusters and self.n_clusters
                  else [(0, n)])
        Bk = np.zeros((len(ranges), K, 6 * K))              # [range, q, (t, p)] = block_t[p, q]
        if self._Hb is None:
            self._Hb = aligned_empty((n, 18, 3))
        if project == 3:
            Yt = np.empty((n, 3, 6, K))
            F = np.ascontiguousarray(self._F3.transpose(1, 0, 2))
            _, _, H = eval_points(F, self.mu, self.lam, self.alpha, self.axes, self.cfg.stable, 1)
            lam_, V = np.linalg.eigh(H)
            Hp = (V * np.maximum(lam_, 0.0)[:, None, :]) @ np.transpose(V, (0, 2, 1))
            if gh > 0:
                Hp = Hp + gh * damping_gn_numpy(F, self._visc, self.axes)
            H5 = Hp.reshape(n, 3, 3, 3, 3)
            for t, (a, c) in enumerate(HESSIAN_BLOCKS):
                Yt[:, :, t, :] = np.einsum("nbp,nbd->ndp", Gv, H5[:, a, :, c, :])
            for k, (i0, i1) in enumerate(ranges):
                Bk[k] = self.G2[:, 3 * i0:3 * i1] @ Yt[i0:i1].reshape(3 * (i1 - i0), 6 * K)
        else:
            mode = 2 if project == 2 else 1
            if mode not in self._hessian_launch:
                self._hessian_launch[mode] = PreparedLaunch(hessian_blocks, self._F3, self._mat, self.axes,
                                                            float(bool(self.cfg.stable)), mode, self._visc,
                                                            self._gam_H, self._Hb)
            self._gam_H[0] = gh
            self._hessian_launch[mode].launch()
            # contraction and point sum in chunks of _HESSIAN_CHUNK points, so that each chunk's
            # rows Y[n, (d, t), p] (~0.7 MB) stay in L2 between the matmul writing and the GEMM
            # reading them (all 1000 points at once: 5 MB through L3/RAM, ~0.2-0.6 ms more)
            c = _HESSIAN_CHUNK
            if self._Y is None:
                self._Y = aligned_empty((min(c, n), 18, K))
            for k, (i0, i1) in enumerate(ranges):
                for i in range(i0, i1, c):
                    m = min(c, i1 - i)
                    Y = self._Y[:m]
                    np.matmul(self._Hb[i:i + m], Gv[i:i + m], out=Y)        # [n, (d, t), p]
                    Bk[k] += self.G2[:, 3 * i:3 * (i + m)] @ Y.reshape(3 * m, 6 * K)  # [q, (t, p)]
        Bt = Bk[0] if len(ranges) == 1 else Bk.sum(0)
        Hs = np.empty((3, K, 3, K))
        for t, (a, c) in enumerate(HESSIAN_BLOCKS):
            B = Bt[:, t * K:(t + 1) * K]
            if a == c:
                Hs[a, :, a, :] = 0.5 * (B + B.T)
            else:
                Hs[a, :, c, :] = B.T
                Hs[c, :, a, :] = B
        self.hessian_assemblies += 1
        Hs = Hs.reshape(3 * K, 3 * K)
        return (Hs, Bk) if clusters else Hs

    def _floor_terms(self, Z, x_start, lam_n, order):
        """Floor penalty + lagged friction: energy, grad (3,K), Hessian (3K,3K) or zeros."""
        zf, mu_f = float(self.floor.z), float(self.floor.friction)
        kc = self.cfg.c_floor / self.h**2
        x = self.positions(Z)
        d = zf - x[:, 2]
        e = 0.0
        gx = np.zeros_like(x)
        Hd = np.zeros((len(x), 3, 3))
        pen = d > 0
        if pen.any():
            k = kc * self.mass[pen]
            e += float(0.5 * np.sum(k * d[pen] ** 2))
            gx[pen, 2] -= k * d[pen]
            Hd[pen, 2, 2] += k
        act = lam_n > 0
        if act.any() and mu_f > 0:
            eps = self.cfg.friction_eps * self.h
            u = (x[act] - x_start[act])[:, :2]
            s = np.linalg.norm(u, axis=1)
            c = mu_f * lam_n[act]
            quad = s < eps
            e += float(np.sum(np.where(quad, c * s**2 / (2 * eps), c * (s - eps / 2))))
            sd = np.maximum(s, 1e-300)
            gu = np.where(quad[:, None], c[:, None] * u / eps, c[:, None] * u / sd[:, None])
            gx[act, :2] += gu
            uh = u / sd[:, None]
            Hq = np.where(quad[:, None, None], (c / eps)[:, None, None] * np.eye(2)[None],
                          (c / sd)[:, None, None] * (np.eye(2)[None] - uh[:, :, None] * uh[:, None, :]))
            Hd[np.flatnonzero(act)[:, None, None], np.arange(2)[None, :, None], np.arange(2)[None, None, :]] += Hq
        if order == 0:
            return e, None, None
        g = gx.T @ self.hbasis
        if order < 2:
            return e, g, None
        hb = self.hbasis
        sel = np.flatnonzero(np.abs(Hd).sum((1, 2)) > 0)
        if len(sel) == 0:
            return e, g, np.zeros((3 * self.K, 3 * self.K))
        hs = hb[sel]
        K = self.K
        Hs = np.zeros((3, K, 3, K))
        for a in range(3):
            for c in range(3):
                wac = Hd[sel, a, c]
                if np.any(wac):
                    Hs[a, :, c, :] = (hs * wac[:, None]).T @ hs   # sum_n h_n H_n[a,c] h_n^T
        return e, g, Hs.reshape(3 * K, 3 * K)

    def normal_force(self, Z: np.ndarray) -> np.ndarray:
        """lambda_n (N,) N: floor penalty force magnitude per sample point."""
        if self.floor is None:
            return np.zeros(len(self.X))
        d = float(self.floor.z) - self.positions(Z)[:, 2]
        return np.where(d > 0, self.cfg.c_floor / self.h**2 * self.mass * d, 0.0)

    def external_load(self, gravity, forces=None) -> np.ndarray:
        """F_ext (3,K) = sum_i (m_i g + f_i) h_i^T; gravity (3,) m/s^2, forces (N,3) N."""
        f = self.mass[:, None] * np.asarray(gravity, np.float64)[None]
        if forces is not None:
            f = f + np.asarray(forces, np.float64)
        return f.T @ self.hbasis

    # ------------------------------------------------------------------ the step
    def step_energy(self, Z, ctx, order=2):
        """Total incremental potential at Z for the step context ``ctx`` (see :meth:`step`):
        energy (J), gradient (3,K) for order >= 1, exact-at-Z PSD Hessian (3K,3K) for order 2.

        The kinetic and fixed-point terms are quadratic in Z with a Hessian A that is constant per
        solver, evaluated as 1/2 w^T A w + r^T w + c in w = Z - Zpred (centred at the predictor,
        where w is the step's small correction): one (3K,3K) mat-vec. The damping dissipation is
        summed over the cubature points with the elastic energy, in the same launch."""
        w = (Z - ctx["Zpred"]).ravel()
        Aw = ctx["A"] @ w
        damped = ctx["gh"] > 0
        e_el, g_el, H_el = self._elastic(Z, order, damped=damped)
        e = 0.5 * float(w @ Aw) + float(ctx["r"] @ w) + ctx["c"] + e_el
        g = None
        if order >= 1:
            g = (Aw + ctx["r"]).reshape(3, -1) + g_el
        H = None
        if order >= 2:
            H = ctx["A"] + H_el
            if damped:
                H = H + self.damping_hessian(Z, ctx)
        if self.floor is not None:
            e_f, g_f, H_f = self._floor_terms(Z, ctx["x_start"], ctx["lam_n"], order)
            e += e_f
            if order >= 1:
                g = g + g_f
            if order >= 2:
                H = H + H_f
        return e, g, H

    def damping_hessian(self, Z, ctx) -> np.ndarray:
        """Exact Hessian (3K,3K) at Z of the step's damping dissipation gamma/(2h) sum_c D'_c
        (:func:`gdgen.sim.kernels.stress_eval_damped`), from the slow per-point NumPy reference
        :func:`damping_numpy` (for ``step_energy(order=2)`` and the FD tests; the Newton loop
        uses its Gauss-Newton part, lagged with the elastic Hessian: ``hessian_blocks``)."""
        F = self.deformation_gradients(Z)
        Fn = np.ascontiguousarray(self._Fn3.transpose(1, 0, 2))
        _, _, H9 = damping_numpy(F, Fn, self.cvol[:, None] * self._visc, self.axes)
        H5 = H9.reshape(-1, 3, 3, 3, 3)
        Hd = np.einsum("npb,nabcd,nqd->apcq", self.G, H5, self.G).reshape(3 * self.K, 3 * self.K)
        return (0.5 * ctx["gh"]) * (0.5 * (Hd + Hd.T))  # gamma/(2h) x the symmetrised sum

    def _kron_blocks(self):
        """(I3 x M/h^2, I3 x c_fix/h^2 M_fix, I3 x basis): constant per solver, built once
        (np.kron of 108 x 108 blocks was ~10 % of a lagged-Hessian step)."""
        key = (self.h, self.cfg.c_fix)
        if self._kron_key != key:
            I3 = np.eye(3)
            self._kron = (np.kron(I3, self.M / self.h**2), np.kron(I3, self.cfg.c_fix / self.h**2 * self.M_fix),
                          np.kron(I3, self.basis))
            self._kron_key = key
        return self._kron

    def make_context(self, Zn, Vn, Fext):
        """The step's constants: predictor Zpred = Z_n + h V_n, load, the quadratic part of the
        incremental potential, 1/2 w^T A w + r^T w + c in w = Z - Zpred, with
        A = I3 x M/h^2 + I3 x c_fix M_fix/h^2 (constant per solver), r = A_fix Zpred - F_ext and
        c its value at w = 0; with damping, F at Z_n (into the solver's buffer read by the damped
        stress kernel: a context is valid until the next make_context) and gh = gamma / h."""
        Zpred = Zn + self.h * Vn
        gamma = float(self.cfg.damping)
        ctx = {"Zpred": Zpred, "gh": gamma / self.h if gamma > 0 else 0.0}
        if gamma > 0:
            if (self._F3_Z == Zn).all():  # F(Z_n) was the last F evaluated (the step's final iterate)
                np.copyto(self._Fn3, self._F3)
            else:
                self._fill_F(Zn, out=self._Fn3)
            self._ref_launch.launch()  # C_n, a_k . C_n a_k of F_n into _ref
            self._gam[0] = ctx["gh"]
        # A only changes with h; gamma / h is in the key because the Newton matrix (and so the
        # cached inverse and the carried secant pairs, keyed on this) contains (1 + gamma / h) H_lag
        key = (self.h, self.cfg.c_fix, ctx["gh"])
        if self._quad_key != key:
            kin, fix, _ = self._kron_blocks()
            self._quad, self._quad_key = (kin + fix if self.has_pins else kin.copy()), key
            self._A_free = self._to_free(self._quad)
        A = self._quad
        zp = Zpred.ravel()
        r = -np.asarray(Fext, np.float64).ravel()
        c = float(r @ zp)
        if self.has_pins:
            fz = self._kron_blocks()[1] @ zp
            r = r + fz
            c += 0.5 * float(zp @ fz)
        ctx["A"], ctx["r"], ctx["c"] = A, r, c
        if self.floor is not None:
            ctx["x_start"] = self.positions(Zn)
            ctx["lam_n"] = self.normal_force(Zn)
        return ctx

    def _assemble_hessian(self, Z, gh=0.0):
        """Assemble the PSD elastic Hessian at Z, plus gh = gamma/h x the Gauss-Newton Hessian of
        the strain-rate dissipation, as the (lagged) Newton matrix's material part, in the free
        coordinates (``_H_free``, 3r x 3r); with warping also each cluster's part
        (``_warp_blocks``) and the clusters' rotations at Z (``_R_lag``). Both parts satisfy
        H(R F) = (R x I) H(F) (R x I)^T, so both are warped alike."""
        self._fill_F(Z)
        self._H_gh, self._H_Z = float(gh), np.array(Z)
        if self.n_clusters:
            Hs, Bk = self._hessian_at_F(clusters=True, gh=gh)
            self._rot_launch.launch()                         # cluster rotations at the F in _F3
            self._R_lag = self._Rc.copy()
            self._R_warp = self._R_lag                         # the rotations _H_free is warped to
            k, r = self.n_clusters, self.basis.shape[1]
            self._warp_blocks = free_cluster_blocks(Bk, self.basis).reshape(9 * k, r * r)
        else:
            Hs = self._hessian_at_F(gh=gh)
        self._H_free = self._to_free(Hs)
        self._H_version += 1

    def _to_free(self, H):
        """(3K,3K) -> (3r,3r): Q^T H Q with Q = I3 x basis (the free directions)."""
        if self.n_removed == 0:
            return H
        Q = self._kron_blocks()[2]
        return Q.T @ H @ Q

    def _warp_lagged_hessian(self):
        """Rotate each cluster's part of the lagged Hessian by the rotation the cluster has turned
        through since the assembly (:mod:`gdgen.sim.warp`), reading F from _F3 (the Newton start,
        just evaluated). Only when some cluster has turned by more than ``warp_angle`` since the
        matrix was last warped (a new matrix resets the secant pairs). Returns whether it warped."""
        self._rot_launch.launch()
        Rc = self._Rc
        if float(rotation_angles(Rc, self._R_warp).max()) <= self.cfg.warp_angle:
            return False
        dR = Rc @ np.transpose(self._R_lag, (0, 2, 1))
        self._H_free = warp_matrix(self._warp_blocks, dR)
        self._R_warp = Rc.copy()
        self._H_version += 1
        self.warps += 1
        return True

    def _newton_matrix(self, ctx):
        """Free-coordinate Newton matrix (3r,3r) of every term but the floor: the kinetic and
        fixed-penalty quadratic ctx["A"] projected, plus the lagged (warped) material Hessian
        (elastic + the damping's Gauss-Newton part; the line search checks the exact energy).
        A matrix assembled for another gamma/h (calibration changes the damping between
        rollouts) is reassembled at its own Z first."""
        if self._H_gh != ctx["gh"]:
            self._assemble_hessian(self._H_Z, ctx["gh"])
        return self._A_free + self._H_free

    def _newton_inverse(self, v, ctx, Z):
        """A^-1 v for the Newton matrix A (every Hessian term, the elastic one lagged) in the free
        directions. Without a floor A is constant between refreshes and warps: its cached explicit
        inverse for the explicit BFGS model (``quasi_newton = "bfgs"``, whose H0 it is), else its
        cached Cholesky factor (potrs: no potri per new matrix, which costs ~5 solves at n ~ 100).
        With a floor a fresh factorisation (the floor's Hessian changes with Z)."""
        if self.floor is None:
            if self.cfg.quasi_newton == "bfgs":
                return dsymv(1.0, self._newton_inverse_matrix(ctx), v, lower=1)
            return _chol_solve(self._newton_factor(ctx), v)
        return _chol_solve(self._newton_cholesky(ctx, Z), v)

    def _newton_factor(self, ctx):
        """Cholesky factor of A (no floor), cached under (Hessian version, quadratic-term key)."""
        key = (self._H_version, self._quad_key)
        if self._newton_fac_key != key:
            self._newton_fac, self._newton_fac_key = self._newton_cholesky(ctx, None), key
        return self._newton_fac

    def _newton_cholesky(self, ctx, Z):
        """Lower Cholesky factor (LAPACK potrf, upper triangle not cleared) of A in the free
        directions, floor terms at Z included when there is a floor."""
        Ar = self._newton_matrix(ctx)
        if self.floor is not None:
            Ar = Ar + self._to_free(self._floor_terms(Z, ctx["x_start"], ctx["lam_n"], 2)[2])
        if not np.isfinite(Ar).all():
            raise Diverged("non-finite Newton system")
        # A is PSD + the mass term, so PD in exact arithmetic; a stiff, nearly collapsed state
        # (E = 1e9 Pa, det F ~ 0.03) can lose that to round-off over a dynamic range of ~1e16:
        # shift by a growing multiple of the largest diagonal (it is only the direction's matrix)
        diag = np.diagonal(Ar)
        dmax = float(np.abs(diag).max())
        n = len(Ar)
        info = 0
        for shift in (1e-12 * float(diag.sum()) / n, 1e-10 * dmax, 1e-7 * dmax):
            As = Ar.copy()
            As.flat[::n + 1] += shift  # the diagonal, in place
            c, info = dpotrf(As, lower=1, clean=0, overwrite_a=1)
            if info == 0:
                return c
        raise Diverged(f"singular Newton system (Cholesky: LAPACK info {info})")

    def _newton_inverse_matrix(self, ctx):
        """Lower triangle of A^-1 (no floor), cached under (Hessian version, quadratic-term key): A
        is constant while the lagged Hessian and the quadratic terms are. An explicit inverse
        (LAPACK potri from the Cholesky factor) because it is applied many times: a (3r)^2 symv is
        ~2 us against ~7 us for potrs and its wrapper; for an SPD matrix both have forward error
        O(cond(A) eps), and it is only the Newton / quasi-Newton H0 (every accepted iterate is
        checked on the true energy)."""
        key = (self._H_version, self._quad_key)
        if self._newton_inv_key != key:
            inv, info = dpotri(self._newton_factor(ctx), lower=1)
            if info != 0:
                raise Diverged(f"Newton matrix inversion failed (LAPACK info {info})")
            self._newton_inv, self._newton_inv_key = inv, key
        return self._newton_inv

    def _secant_history(self, ctx, n_free):
        """An empty quasi-Newton model on the current lagged Newton matrix (:mod:`gdgen.sim.lbfgs`):
        the explicit full-memory BFGS inverse without a floor (``quasi_newton = "bfgs"``), else
        the ``lbfgs``-pair limited-memory form (its H0, the Newton matrix with the floor's Hessian
        at the current iterate, changes every iteration)."""
        if self.floor is None and self.cfg.quasi_newton == "bfgs":
            return InverseBFGS(self._newton_inverse_matrix(ctx))
        return SecantHistory(max(self.cfg.lbfgs, 1), n_free)

    def _quasi_newton_direction(self, gr, ctx, Z, hist):
        """-H gr for the quasi-Newton inverse H with the lagged Newton matrix as H_0 (Liu et al.
        2017, quasi-Newton for hyperelastic simulation): the secant pairs (s, y) of accepted
        iterates correct the lagged matrix towards the current Hessian; no pair: Newton with the
        lagged matrix."""
        return -hist.apply(gr, lambda v: self._newton_inverse(v, ctx, Z))

    def _project(self, Z):
        return (Z @ self.basis) @ self.basis.T

    def step(self, Zn: np.ndarray, Vn: np.ndarray, Fext: np.ndarray, record_energy: bool = False):
        """One backward-Euler step; returns (Z_{n+1}, V_{n+1}). Raises Diverged."""
        # the dense systems are small: threaded BLAS only adds spin contention with Taichi
        with threadpool_limits(1, user_api="blas"):
            return self._step(Zn, Vn, Fext, record_energy)

    def _step(self, Zn, Vn, Fext, record_energy=False):
        cfg = self.cfg
        ctx = self.make_context(Zn, Vn, Fext)
        # Newton works in the free coordinates: gradient g (3,K) -> g B (3r,), update d -> d B^T
        B = None if self.n_removed == 0 else self.basis
        Bt = self._basis_t
        Mf = self._M_free

        def reduced(v):  # gradient in the free (non-fixed) directions
            return v.ravel() if B is None else (v @ B).ravel()

        Z = self._project(self._initial_guess(Zn, Vn, ctx["Zpred"]))
        reuse = bool(cfg.hessian_reuse)
        # Newton matrix assembled at the current Z (also when the damping changed since the last one)
        fresh = not reuse or self._H_free is None or self._H_gh != ctx["gh"]
        if fresh:
            self._assemble_hessian(Z, ctx["gh"])
        e, g, _ = self.step_energy(Z, ctx, order=1)
        if not fresh and self.n_clusters:
            self._warp_lagged_hessian()  # to the rotations at the Newton start (F of Z is in _F3)
        e0 = e
        gr = reduced(g)
        gnorm = float(np.sqrt(gr @ gr))
        tol2 = (cfg.tol * self.scale_len) ** 2 * self._mtot  # |update|_M^2 below this: converged
        trace = [e] if record_energy else None
        converged = False
        halvings = 0
        it = 0
        prev_m2 = None  # |s|_M^2 of the last accepted update
        # Secant pairs (s, y) on the lagged matrix. Without a floor every step minimises the same
        # function up to linear terms (kinetic M/h^2 and pins are fixed quadratics, Psi is the
        # same) plus the damping term, whose metric moves with F_n, so the pairs of earlier steps
        # remain (nearly) curvature samples of this step's energy and are carried over; with a
        # floor (contact set, lagged friction) they are not.
        n_free = gr.size
        # carried only under the same Newton matrix and quadratic terms as when taken
        hist, carry_key = self._secant_carry
        if self.floor is not None or carry_key != (self._H_version, self._quad_key):
            hist = self._secant_history(ctx, n_free)
        hist_version = self._H_version
        for it in range(1, cfg.max_iter + 1):
            if hist_version != self._H_version:  # a new Newton matrix: old secant pairs describe the old one
                hist, hist_version = self._secant_history(ctx, n_free), self._H_version
            d = self._quasi_newton_direction(gr, ctx, Z, hist)
            slope = float(gr @ d)
            if not math.isfinite(slope):
                raise Diverged("non-finite Newton direction")
            if slope >= 0:  # not a descent direction (cannot happen with PSD H); use -g
                d = -gr
                slope = -float(gr @ gr)
            d3 = d.reshape(3, -1)
            step_m2 = float(np.vdot(d3 @ Mf, d3))  # |dZ|_M^2 (mass-weighted squared update)
            # distance of Z to the minimiser: |d| alone with an accurate matrix; with a lagged one the
            # iterates converge linearly at the observed rate rho = |d_k| / |s_(k-1)|, and the rest
            # of the path is ~|d_k| / (1 - rho) (a lagged matrix from before a large rotation gives
            # rho ~ 0.9: stopping at |d| < tol there left 10-15 % velocity errors after 30 steps)
            est2 = step_m2
            if prev_m2 is not None:
                rho = min(math.sqrt(step_m2 / prev_m2), 0.95) if prev_m2 > 0 else 0.95
                est2 = step_m2 / (1.0 - rho) ** 2
            if est2 < tol2:  # the estimated RMS distance to the step's minimiser is below tol
                converged = True
                break
            dZ = d3 if B is None else d3 @ Bt
            alpha = 1.0
            while True:
                Zt = Z + alpha * dZ
                trial = self.step_energy(Zt, ctx, order=1)  # the gradient costs ~1 GEMM more than the energy
                et = trial[0]
                if math.isfinite(et) and et <= e + 1e-4 * alpha * slope + 1e-14 * abs(e):
                    break
                alpha *= 0.5
                halvings += 1
                if alpha < 1e-10:
                    break
            if alpha < 1e-10:
                if not fresh:  # the lagged direction failed: retry with the Hessian at Z
                    self._assemble_hessian(Z, ctx["gh"])
                    fresh = True
                    continue
                converged = step_m2 < 1e6 * tol2  # no decrease possible: at the minimum up to round-off
                break
            prev_m2 = alpha * alpha * step_m2
            gr_t = reduced(trial[1])
            if cfg.lbfgs > 0:
                s_k = alpha * d
                y_k = gr_t - gr
                if float(s_k @ y_k) > 1e-12 * float(np.sqrt((s_k @ s_k) * (y_k @ y_k))):
                    hist.add(s_k, y_k)
            Z = Zt
            e, g, _ = trial
            gr = gr_t
            fresh = False
            gn = float(np.sqrt(gr @ gr))
            # reassemble here when an iteration made the gradient norm grow by refresh_ratio, or once
            # a step has taken refresh_iter iterations (the quasi-Newton model is not catching up)
            if not reuse or gn > cfg.refresh_ratio * gnorm or it % cfg.refresh_iter == 0:
                self._assemble_hessian(Z, ctx["gh"])
                fresh = True
            gnorm = gn
            if trace is not None:
                trace.append(e)
            if not math.isfinite(e):
                raise Diverged("non-finite step energy")
        if not np.isfinite(Z).all():
            raise Diverged("non-finite DOFs")
        # |x_i - X_i| = |Z h_i| <= |Z|_F max_i |h_i|: the exact check only when the bound fails
        if np.sqrt(np.vdot(Z, Z)) * self._h_max > cfg.max_extent * self.scale_len:
            ext = np.abs(self.positions(Z) - self.X).max()
            if ext > cfg.max_extent * self.scale_len:
                raise Diverged(f"state left {cfg.max_extent:g} x the body size (|dx| = {ext:.3g} m)")
        self.stats.append(StepStats(it, converged, e0 - e, halvings))
        self._secant_carry = (hist, (hist_version, self._quad_key))
        if trace is not None:
            if self.energy_trace is None:
                self.energy_trace = []
            self.energy_trace.append(trace)
        V = (Z - Zn) / self.h
        self._last = (Z, V, Vn)
        return Z, V

    def _initial_guess(self, Zn, Vn, Zpred):
        """Newton start: Z_n + h V_n, plus h (V_n - V_{n-1}) (constant-acceleration predictor)
        when this step continues the previous one. Only the start changes, not the minimiser."""
        last = self._last
        if (self.cfg.predictor and last is not None and last[0].shape == Zn.shape
                and np.array_equal(last[0], Zn) and np.array_equal(last[1], Vn)):
            return Zpred + self.h * (Vn - last[2])
        return Zpred

    # ------------------------------------------------------------------ rollouts
    def rollout(self, n_frames: int, gravity, forces=None, Z0=None, V0=None, include_start=True,
                progress: bool = False):
        """Simulate ``n_frames`` frames; returns (Zs (T,3,K), Vs (T,3,K)).

        include_start: frame 0 is the initial state (observed/novel semantics); otherwise frame
        0 is one frame after it (future semantics)."""
        Fext = self.external_load(gravity, forces)
        Z = np.zeros((3, self.K)) if Z0 is None else np.asarray(Z0, np.float64).copy()
        V = np.zeros((3, self.K)) if V0 is None else np.asarray(V0, np.float64).copy()
        Z = self._project(Z)
        V = self._project(V)
        Zs, Vs = [], []
        if include_start:
            Zs.append(Z.copy())
            Vs.append(V.copy())
        n_steps = n_frames - (1 if include_start else 0)
        it = range(n_steps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="simulate", unit="frame")
        # energy blow-up guard: backward Euler dissipates the mechanical energy
        # E_mech = 1/2 |V|^2_M + Psi(Z) - <F_ext, Z> of a conservative system; a rise by more
        # than 10 x max(|E_mech(0)|, m |a| L) (a = the load per unit mass) is a divergence
        mtot = float(self.mass.sum())
        f_abs = 0.0 if forces is None else float(np.linalg.norm(np.asarray(forces, float), axis=1).sum())
        a_load = float(np.linalg.norm(np.asarray(gravity, float))) + f_abs / max(mtot, 1e-300)
        e_mech0 = self.mechanical_energy(Z, V, Fext)
        e_scale = max(abs(e_mech0), mtot * a_load * self.scale_len, 1e-12)
        with threadpool_limits(1, user_api="blas"):
            for _ in it:
                for _ in range(max(1, int(self.cfg.substeps))):
                    Z, V = self._step(Z, V, Fext)
                e_mech = self.mechanical_energy(Z, V, Fext)
                if not np.isfinite(e_mech) or e_mech - e_mech0 > 10.0 * e_scale:
                    raise Diverged(f"mechanical energy grew from {e_mech0:.3g} J to {e_mech:.3g} J "
                                   f"(scale {e_scale:.3g} J): energy blow-up")
                Zs.append(Z.copy())
                Vs.append(V.copy())
        return np.array(Zs), np.array(Vs)

    def mechanical_energy(self, Z: np.ndarray, V: np.ndarray, Fext: np.ndarray) -> float:
        """1/2 |V|^2_M + elastic energy - <F_ext, Z> (J); floor and fixed penalties excluded."""
        return 0.5 * float(np.sum((V @ self.M) * V)) + self.elastic(Z, order=0)[0] - float(np.sum(Fext * Z))

    def frames_to_points(self, Zs: np.ndarray, points=None, w=None) -> np.ndarray:
        """(T,3,K) -> (T,N,3) positions of the sample points (or of ``points`` with ``w``)."""
        if points is None:
            return self.X[None] + np.einsum("np,tap->tna", self.hbasis, Zs)
        hb = point_basis(points, w)
        return np.asarray(points)[None] + np.einsum("np,tap->tna", hb, Zs)

    def project_points(self, x: np.ndarray) -> np.ndarray:
        """Z = argmin_Z sum_i m_i |X_i + Z h_i - x_i|^2 within the free (non-fixed) space; x (N,3)."""
        B = self.basis
        R = ((x - self.X) * self.mass[:, None]).T @ self.hbasis  # (3,K)
        Mr = B.T @ self.M @ B
        Y = np.linalg.solve(Mr + 1e-12 * np.trace(Mr) * np.eye(len(Mr)), (R @ B).T).T
        return Y @ B.T

    def newton_summary(self) -> dict:
        if not self.stats:
            return {"steps": 0}
        its = np.array([s.iterations for s in self.stats])
        return {"steps": int(len(its)), "newton_iter_mean": float(its.mean()), "newton_iter_max": int(its.max()),
                "converged_fraction": float(np.mean([s.converged for s in self.stats])),
                "hessian_assemblies": int(self.hessian_assemblies), "warps": int(self.warps)}
