"""Elastic energy and strain-rate damping of the reduced solver over its cubature points.

Elastic term: s sum_c vol_c W(F_c(Z)) (J), W the (rest-stable) anisotropic Neo-Hookean energy
of :mod:`gdgen.sim.kernels`, s the global stiffness scale. Damping (Kelvin-Voigt viscosity gamma
x the elastic moduli at rest on the Green-strain rate), for a step of length h from Z_n:

    gamma/(2h) sum_c D'_c,  D'_c = vol_c s [2 mu |S|^2 + lam tr(S)^2 + 4 sum_k alpha_k (a_k . S a_k)^2]

with S = (F^T F - F_n^T F_n) / 2 the step's Green-strain increment
(:func:`gdgen.sim.kernels.stress_eval_damped`). Near rest it is Rayleigh stiffness damping
gamma K_0 to leading order; unlike gamma K_0, or any lagged K, a rigid motion of any
configuration (F -> R F) dissipates nothing, and it is a property of the model alone.

Cost (J = 8, 1000 cubature points, this project's 2-vCPU machine): one energy + gradient
evaluation ~0.09 ms undamped, ~0.11 ms damped (F of all points in one GEMM with the identity
folded in, energy, damping and stress in one prepared Taichi launch, the gradient in one GEMM,
operands cache-line aligned); one Hessian assembly ~2.2 ms (per-point projected 9x9 Hessians in
one Taichi launch, their contraction with dF/dZ in batched matmuls and the sum over points in
GEMMs, chunked to stay in L2).
"""
from __future__ import annotations

import numpy as np

from gdcore.runtime import PreparedLaunch
from gdgen.sim.config import SolverConfig
from gdgen.sim.kernels import (HESSIAN_BLOCKS, cluster_rotations, damping_gn_numpy, damping_numpy,
                               damping_reference_eval, eval_points, hessian_blocks, lame, stress_eval,
                               stress_eval_damped)
from gdgen.sim.system import ReducedSystem, aligned_empty

HESSIAN_CHUNK = 128  # points per chunk of the Hessian contraction (see ElasticTerm.hessian_at_F)


class ElasticTerm:
    """Elastic energy, its gradient and PSD Hessian, and the strain-rate damping, evaluated on a
    :class:`ReducedSystem`'s cubature points with prepared Taichi launches.

    The launches are bound once to scratch buffers: ``F_scratch`` (3,C,3), F[a,n,b] of the last
    :meth:`fill_F`; the step start's F_n and its damping reference (:meth:`set_step_start`).
    Material: mu, lam, alpha (C,), (C,), (C,3) Pa after the stiffness scale (:meth:`set_stiffness_scale`);
    visc (C,5) the damping moduli (2 mu, lam, 4 alpha) Pa."""

    def __init__(self, system: ReducedSystem, cfg: SolverConfig):
        self.system = sys_ = system
        self.cfg = cfg
        C, K = len(sys_.cub), sys_.K
        self._Hb = self._Y = None  # scratch of the Hessian assembly
        self._Zaug = np.zeros((3, K + 3))
        self._Zaug[:, K:] = np.eye(3)
        self.F_scratch = aligned_empty((3, C, 3))               # scratch: F[a,n,b], vol P[a,n,b]
        self._Pv = aligned_empty((3, C, 3))
        self._Fn3 = aligned_empty((3, C, 3))                    # F at the step start (damping)
        self._F3_Z = np.full((3, K), np.nan)                    # the Z whose F is in F_scratch
        self._ref = aligned_empty((C, 9))                       # its C_n = F_n^T F_n and a_k . C_n a_k
        self._gam = np.zeros(1)                                 # gamma / h of the current step
        self._gam_H = np.zeros(1)                               # gamma / h of the Hessian being assembled
        self.set_stiffness_scale(cfg.stiffness_scale)

    @property
    def axes(self) -> np.ndarray:
        return self.system.axes

    def set_stiffness_scale(self, s: float) -> None:
        """Multiply every modulus of the model by ``s`` and rebind the prepared launches."""
        sys_ = self.system
        self.stiffness_scale = float(s)
        E = sys_.E * self.stiffness_scale
        self.mu, self.lam, self.alpha = lame(E[:, 0], E[:, 1:4], sys_.nu)
        # strain-rate damping moduli (2 mu, lam, 4 alpha) with the linear Lame lam (before the shift below)
        self.visc = np.ascontiguousarray(np.column_stack([2.0 * self.mu, self.lam, 4.0 * self.alpha]))
        if self.cfg.stable:
            # stable Neo-Hookean linearises to Lame (lam - mu, mu): shift so that small strains
            # follow linear elasticity with the given (E, nu) (Smith et al. 2018, sec. 3.4)
            self.lam = self.lam + self.mu
        # (C,6) rows (vol, mu, lam, alpha_1..3) for the stress kernel of the order-1 path
        self._mat = np.ascontiguousarray(np.column_stack([sys_.cvol, self.mu, self.lam, self.alpha]))
        self._eout = np.empty(1)
        stable = float(bool(self.cfg.stable))
        # bound once to the scratch buffers: each evaluation only writes F into F_scratch and relaunches
        self._stress_launch = PreparedLaunch(stress_eval, self.F_scratch, self._mat, self.axes, stable,
                                             self._Pv, self._eout)
        self._ref_launch = PreparedLaunch(damping_reference_eval, self._Fn3, self.axes, self._ref)
        self._damped_launch = PreparedLaunch(stress_eval_damped, self.F_scratch, self._mat, self.axes, stable,
                                             self._ref, self.visc, self._gam, self._Pv, self._eout)
        self._hessian_launch: dict[int, PreparedLaunch] = {}  # per Hessian mode, bound to _mat
        if sys_.n_clusters:
            self._Rc = np.empty((sys_.n_clusters, 3, 3))       # cluster rotations at the F in F_scratch
            self._rot_launch = PreparedLaunch(cluster_rotations, self.F_scratch, self._mat, sys_.cluster_bounds,
                                              self._Rc)

    # ------------------------------------------------------------------ F
    def fill_F(self, Z: np.ndarray, out: np.ndarray | None = None) -> None:
        """F of every cubature point into ``out`` (default ``F_scratch``) in the layout
        out[a, n, b] = F_n[a, b]: one GEMM [Z | I3] [G2; E]. The Z of the scratch's F is kept: the
        next step's F_n is usually the last F evaluated, a copy instead of a GEMM."""
        self._Zaug[:, :self.system.K] = Z
        np.matmul(self._Zaug, self.system.G2I, out=(self.F_scratch if out is None else out).reshape(3, -1))
        if out is None:
            self._F3_Z[...] = Z

    def set_step_start(self, Zn: np.ndarray, gh: float) -> None:
        """Damping reference of a step from Z_n (3,K) with gh = gamma / h (1/s): F_n and C_n =
        F_n^T F_n into the buffers the damped kernel reads (valid until the next call)."""
        if (self._F3_Z == Zn).all():  # F(Z_n) was the last F evaluated (the step's final iterate)
            np.copyto(self._Fn3, self.F_scratch)
        else:
            self.fill_F(Zn, out=self._Fn3)
        self._ref_launch.launch()  # C_n, a_k . C_n a_k of F_n into _ref
        self._gam[0] = gh

    def cluster_rotations(self) -> np.ndarray:
        """(k,3,3) polar rotations of the warp clusters' mean F at the F in ``F_scratch`` (a buffer
        overwritten by the next call)."""
        self._rot_launch.launch()
        return self._Rc

    # ------------------------------------------------------------------ energy
    def evaluate(self, Z: np.ndarray, order: int = 2, project: int | None = None, damped: bool = False):
        """Elastic energy (J), gradient (3,K) N (order >= 1) and Hessian (3K,3K) (order 2) at Z;
        ``damped``: plus the strain-rate dissipation from the last :meth:`set_step_start` (no
        Hessian term). F of all cubature points in one GEMM, energy and stress in one Taichi
        launch (:func:`stress_eval`), the gradient in one GEMM."""
        n = self.system.G.shape[0]
        self.fill_F(Z)
        (self._damped_launch if damped else self._stress_launch).launch()  # -> energy in _eout, vol P in _Pv
        # G2.T (a view, not a transposed copy): the second GEMM reads the matrix the first just streamed
        g = self._Pv.reshape(3, 3 * n) @ self.system.G2.T if order >= 1 else None
        H = self.hessian_at_F(project) if order >= 2 else None
        return float(self._eout[0]), g, H

    def hessian(self, Z: np.ndarray, project: int | None = None) -> np.ndarray:
        """PSD (``project`` 2 or 3) or exact (0) elastic Hessian (3K,3K) at Z, J per unit Z^2."""
        self.fill_F(Z)
        return self.hessian_at_F(project)

    @property
    def hessian_scratch(self) -> tuple:
        """The assembly's scratch buffers allocated so far (per-point blocks, contraction rows)."""
        return tuple(b for b in (self._Hb, self._Y) if b is not None)

    def hessian_at_F(self, project: int | None = None, clusters: bool = False, gh: float = 0.0):
        """sum_n vol_n dF_n/dZ^T H_n dF_n/dZ (3K,3K) at the F in ``F_scratch``; ``clusters``: also each
        spatial cluster's part as the assembly buffers (k, K, 6K) of :func:`free_cluster_blocks`;
        ``gh`` = gamma/h > 0: H_n plus gamma/h x the per-point Gauss-Newton Hessian of the
        strain-rate dissipation (:func:`gdgen.sim.kernels.hessian_blocks`; the Newton matrix).

        Hs[(a,p),(c,q)] = sum_n vol_n sum_{b,d} G[n,p,b] H_n[(a,b),(c,d)] G[n,q,d]: one Taichi
        launch forms the per-point Hessians (in registers) and writes the entries of the 6 blocks
        a <= c (:func:`hessian_blocks`), one batched matmul contracts them with Gv, one GEMM with
        G2 sums over points; the 3 blocks c < a are transposes (H_n is symmetric). ``project = 3``
        takes the per-point 9x9 Hessians from :func:`eval_points`, clamps their eigenvalues in
        NumPy and contracts them in NumPy (a slow reference of the analytic projection)."""
        sys_ = self.system
        project = self.cfg.project if project is None else project
        Gv = sys_.Gv                                        # (C,3,K) volume-weighted dF/dZ
        n, K = Gv.shape[0], sys_.K
        # point ranges summed separately: the clusters (contiguous), or all points at once
        ranges = (list(zip(sys_.cluster_bounds[:-1], sys_.cluster_bounds[1:])) if clusters and sys_.n_clusters
                  else [(0, n)])
        Bk = np.zeros((len(ranges), K, 6 * K))              # [range, q, (t, p)] = block_t[p, q]
        if self._Hb is None:
            self._Hb = aligned_empty((n, 18, 3))
        if project == 3:
            Yt = np.empty((n, 3, 6, K))
            F = np.ascontiguousarray(self.F_scratch.transpose(1, 0, 2))
            _, _, H = eval_points(F, self.mu, self.lam, self.alpha, self.axes, self.cfg.stable, 1)
            lam_, V = np.linalg.eigh(H)
            Hp = (V * np.maximum(lam_, 0.0)[:, None, :]) @ np.transpose(V, (0, 2, 1))
            if gh > 0:
                Hp = Hp + gh * damping_gn_numpy(F, self.visc, self.axes)
            H5 = Hp.reshape(n, 3, 3, 3, 3)
            for t, (a, c) in enumerate(HESSIAN_BLOCKS):
                Yt[:, :, t, :] = np.einsum("nbp,nbd->ndp", Gv, H5[:, a, :, c, :])
            for k, (i0, i1) in enumerate(ranges):
                Bk[k] = sys_.G2[:, 3 * i0:3 * i1] @ Yt[i0:i1].reshape(3 * (i1 - i0), 6 * K)
        else:
            mode = 2 if project == 2 else 1
            if mode not in self._hessian_launch:
                self._hessian_launch[mode] = PreparedLaunch(hessian_blocks, self.F_scratch, self._mat, self.axes,
                                                            float(bool(self.cfg.stable)), mode, self.visc,
                                                            self._gam_H, self._Hb)
            self._gam_H[0] = gh
            self._hessian_launch[mode].launch()
            # contraction and point sum in chunks of HESSIAN_CHUNK points, so that each chunk's
            # rows Y[n, (d, t), p] (~0.7 MB) stay in L2 between the matmul writing and the GEMM
            # reading them (all 1000 points at once: 5 MB through L3/RAM, ~0.2-0.6 ms more)
            c = HESSIAN_CHUNK
            if self._Y is None:
                self._Y = aligned_empty((min(c, n), 18, K))
            for k, (i0, i1) in enumerate(ranges):
                for i in range(i0, i1, c):
                    m = min(c, i1 - i)
                    Y = self._Y[:m]
                    np.matmul(self._Hb[i:i + m], Gv[i:i + m], out=Y)        # [n, (d, t), p]
                    Bk[k] += sys_.G2[:, 3 * i:3 * (i + m)] @ Y.reshape(3 * m, 6 * K)  # [q, (t, p)]
        Bt = Bk[0] if len(ranges) == 1 else Bk.sum(0)
        Hs = np.empty((3, K, 3, K))
        for t, (a, c) in enumerate(HESSIAN_BLOCKS):
            B = Bt[:, t * K:(t + 1) * K]
            if a == c:
                Hs[a, :, a, :] = 0.5 * (B + B.T)
            else:
                Hs[a, :, c, :] = B.T
                Hs[c, :, a, :] = B
        Hs = Hs.reshape(3 * K, 3 * K)
        return (Hs, Bk) if clusters else Hs

    def damping_hessian(self, Z: np.ndarray, gh: float) -> np.ndarray:
        """Exact Hessian (3K,3K) at Z of the step's damping dissipation gamma/(2h) sum_c D'_c from
        the last :meth:`set_step_start`, gh = gamma/h, from the slow per-point NumPy reference
        :func:`damping_numpy` (for the FD tests; the Newton loop uses its Gauss-Newton part,
        lagged with the elastic Hessian: ``hessian_blocks``)."""
        sys_ = self.system
        F = sys_.deformation_gradients(Z)
        Fn = np.ascontiguousarray(self._Fn3.transpose(1, 0, 2))
        _, _, H9 = damping_numpy(F, Fn, sys_.cvol[:, None] * self.visc, self.axes)
        H5 = H9.reshape(-1, 3, 3, 3, 3)
        Hd = np.einsum("npb,nabcd,nqd->apcq", sys_.G, H5, sys_.G).reshape(3 * sys_.K, 3 * sys_.K)
        return (0.5 * gh) * (0.5 * (Hd + Hd.T))  # gamma/(2h) x the symmetrised sum
