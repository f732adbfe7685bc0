"""The Newton matrix of the reduced solver: lagged, rotation-warped, factorised, quasi-Newton.

In the free coordinates (3r) the matrix is A_free + H_lag (+ the floor's exact Hessian at the
iterate): A_free the kinetic and fixed-penalty quadratic (:class:`gdgen.sim.potential.QuadraticTerms`),
H_lag the PSD elastic Hessian plus gamma/h x the damping's Gauss-Newton part gamma/h sum_c vol_c
dS^T C_visc dS (exact at the step start, where S = 0; PSD), assembled at some earlier Z and kept
(modified Newton, ``hessian_reuse``). The lagged part is *rotation-warped* (``warp_clusters``,
:mod:`gdgen.sim.warp`): each spatial cluster's part is kept and rotated by the rotation its points
have turned through since the assembly (exact for a rigidly turned cluster, since W(R F) = W(F)
and F is linear in Z), whenever some cluster has turned by more than ``warp_angle``. Without a
floor the matrix is constant between assemblies and warps and its Cholesky factor (or explicit
inverse, ``quasi_newton = "bfgs"``) is cached under (version, quadratic-term key). Directions
are quasi-Newton with this matrix as H_0 (:mod:`gdgen.sim.lbfgs`). The matrix only chooses
directions: every iterate is accepted on the true energy. A re-warp and refactorisation costs
~0.15 ms at J = 8 (against ~2.2 ms for an assembly, :mod:`gdgen.sim.elastic`).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg.blas import dsymv
from scipy.linalg.lapack import dpotrf, dpotri, dpotrs

from gdcore.methods import Diverged
from gdgen.sim.config import SolverConfig, SolverStats
from gdgen.sim.elastic import ElasticTerm
from gdgen.sim.lbfgs import InverseBFGS, SecantHistory
from gdgen.sim.potential import Contacts, StepContext
from gdgen.sim.system import ReducedSystem
from gdgen.sim.warp import free_cluster_blocks, rotation_angles, warp_matrix


def chol_solve(c, b: np.ndarray) -> np.ndarray:
    """A^-1 b from the lower Cholesky factor c of A (LAPACK potrf): potrs directly (scipy's
    cho_solve wrapper costs ~15 us of checks per call, more than the 100 x 100 solve itself)."""
    x, info = dpotrs(c, b, lower=1)
    if info != 0:
        raise Diverged(f"Cholesky solve failed (LAPACK info {info})")
    return x


class LaggedNewtonMatrix:
    """The lagged (warped) material Hessian in free coordinates and the Newton systems built on it.

    Public state: ``H_free`` (3r,3r) the lagged material Hessian (None before the first
    assembly); ``H_gh`` (1/s) and ``H_Z`` (3,K) the gamma/h and Z it was assembled with;
    ``version``, bumped at every assembly and warp; ``warp_blocks`` (9k, r^2) each cluster's part
    (:func:`gdgen.sim.warp.free_cluster_blocks`). Assemblies and warps are counted in ``stats``."""

    def __init__(self, system: ReducedSystem, elastic: ElasticTerm, floor: Contacts | None,
                 cfg: SolverConfig, stats: SolverStats):
        self.system = system
        self.elastic = elastic
        self.floor = floor
        self.cfg = cfg
        self.stats = stats
        self.H_free = None
        self.H_gh, self.H_Z = 0.0, None
        self.version = 0
        self._inv_key = self._fac_key = None

    def invalidate(self) -> None:
        """Forget the lagged Hessian and the cached factorisations (the material changed)."""
        self.H_free = None
        self._inv_key = self._fac_key = None

    def assemble(self, Z: np.ndarray, gh: float = 0.0) -> None:
        """Assemble the PSD elastic Hessian at Z (3,K), plus gh = gamma/h x the Gauss-Newton
        Hessian of the strain-rate dissipation, as the lagged material part, in the free
        coordinates; with warping also each cluster's part and the clusters' rotations at Z. Both
        parts satisfy H(R F) = (R x I) H(F) (R x I)^T, so both are warped alike."""
        sys_, el = self.system, self.elastic
        el.fill_F(Z)
        self.H_gh, self.H_Z = float(gh), np.array(Z)
        if sys_.n_clusters:
            Hs, Bk = el.hessian_at_F(clusters=True, gh=gh)
            self._R_lag = el.cluster_rotations().copy()       # cluster rotations at the F of Z
            self._R_warp = self._R_lag                         # the rotations H_free is warped to
            k, r = sys_.n_clusters, sys_.basis.shape[1]
            self.warp_blocks = free_cluster_blocks(Bk, sys_.basis).reshape(9 * k, r * r)
        else:
            Hs = el.hessian_at_F(gh=gh)
        self.stats.hessian_assemblies += 1
        self.H_free = sys_.to_free(Hs)
        self.version += 1

    def warp(self) -> bool:
        """Rotate each cluster's part of the lagged Hessian by the rotation the cluster has turned
        through since the assembly, reading F from the elastic term's scratch (the Newton start,
        just evaluated). Only when some cluster has turned by more than ``warp_angle`` since the
        matrix was last warped (a new matrix resets the secant pairs). Returns whether it warped."""
        Rc = self.elastic.cluster_rotations()
        if float(rotation_angles(Rc, self._R_warp).max()) <= self.cfg.warp_angle:
            return False
        dR = Rc @ np.transpose(self._R_lag, (0, 2, 1))
        self.H_free = warp_matrix(self.warp_blocks, dR)
        self._R_warp = Rc.copy()
        self.version += 1
        self.stats.warps += 1
        return True

    def matrix(self, ctx: StepContext) -> np.ndarray:
        """Free-coordinate Newton matrix (3r,3r) of every term but the floor: the kinetic and
        fixed-penalty quadratic plus the lagged (warped) material Hessian. A matrix assembled for
        another gamma/h (calibration changes the damping between rollouts) is reassembled at its
        own Z first."""
        if self.H_gh != ctx.gh:
            self.assemble(self.H_Z, ctx.gh)
        return ctx.A_free + self.H_free

    def solve(self, v: np.ndarray, ctx: StepContext, Z: np.ndarray) -> np.ndarray:
        """A^-1 v (3r,) for the Newton matrix A in the free directions. Without a floor A is
        constant between refreshes and warps: its cached explicit inverse for the explicit BFGS
        model (``quasi_newton = "bfgs"``, whose H0 it is), else its cached Cholesky factor (potrs:
        no potri per new matrix, which costs ~5 solves at n ~ 100). With a floor a fresh
        factorisation with the floor's Hessian at Z."""
        if self.floor is None:
            if self.cfg.quasi_newton == "bfgs":
                return dsymv(1.0, self.inverse(ctx), v, lower=1)
            return chol_solve(self.factor(ctx), v)
        return chol_solve(self.cholesky(ctx, Z), v)

    def factor(self, ctx: StepContext):
        """Cholesky factor of A (no floor), cached under (version, quadratic-term key)."""
        key = (self.version, ctx.quad_key)
        if self._fac_key != key:
            self._fac, self._fac_key = self.cholesky(ctx, None), key
        return self._fac

    def cholesky(self, ctx: StepContext, Z):
        """Lower Cholesky factor (LAPACK potrf, upper triangle not cleared) of A in the free
        directions, floor terms at Z included when there is a floor."""
        Ar = self.matrix(ctx)
        if self.floor is not None:
            Ar = Ar + self.system.to_free(self.floor.terms(Z, ctx.x_start, ctx.lam_n, 2, ctx.h)[2])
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
        # a free basis with a large dynamic range (an ill-conditioned model span) forms B^T H B with
        # round-off ~ eps |H| |B|^2: clamp the eigenvalues of the (symmetrised) matrix to a floor
        # instead (it is only the direction's matrix; every iterate is checked on the true energy)
        lam, V = np.linalg.eigh(0.5 * (Ar + Ar.T))
        if not np.isfinite(lam).all() or lam.max() <= 0:
            raise Diverged(f"singular Newton system (Cholesky: LAPACK info {info}; no positive eigenvalue)")
        lam = np.maximum(lam, 1e-8 * lam.max())
        c, info = dpotrf((V * lam) @ V.T, lower=1, clean=0, overwrite_a=1)
        if info == 0:
            return c
        raise Diverged(f"singular Newton system (Cholesky: LAPACK info {info})")

    def inverse(self, ctx: StepContext) -> np.ndarray:
        """Lower triangle of A^-1 (3r,3r) (no floor), cached under (version, quadratic-term key):
        A is constant while the lagged Hessian and the quadratic terms are. An explicit inverse
        (LAPACK potri from the Cholesky factor) because it is applied many times: a (3r)^2 symv is
        ~2 us against ~7 us for potrs and its wrapper; for an SPD matrix both have forward error
        O(cond(A) eps), and it is only the Newton / quasi-Newton H0 (every accepted iterate is
        checked on the true energy)."""
        key = (self.version, ctx.quad_key)
        if self._inv_key != key:
            inv, info = dpotri(self.factor(ctx), lower=1)
            if info != 0:
                raise Diverged(f"Newton matrix inversion failed (LAPACK info {info})")
            self._inv, self._inv_key = inv, key
        return self._inv

    def secant_history(self, ctx: StepContext, n_free: int):
        """An empty quasi-Newton model on the current matrix (:mod:`gdgen.sim.lbfgs`): the
        explicit full-memory BFGS inverse without a floor (``quasi_newton = "bfgs"``), else the
        ``lbfgs``-pair limited-memory form (its H0, the Newton matrix with the floor's Hessian at
        the current iterate, changes every iteration)."""
        if self.floor is None and self.cfg.quasi_newton == "bfgs":
            return InverseBFGS(self.inverse(ctx))
        return SecantHistory(max(self.cfg.lbfgs, 1), n_free)

    def direction(self, gr: np.ndarray, ctx: StepContext, Z: np.ndarray, hist) -> np.ndarray:
        """-H gr for the quasi-Newton inverse H with this matrix as H_0 (Liu et al. 2017,
        quasi-Newton for hyperelastic simulation): the secant pairs (s, y) of accepted iterates
        correct the lagged matrix towards the current Hessian; no pair: Newton with the lagged
        matrix."""
        return -hist.apply(gr, lambda v: self.solve(v, ctx, Z))
