"""Rotation-warped lagged stiffness for the reduced solver's Newton matrix.

The reduced solver's Newton matrix (:mod:`gdgen.sim.newton_matrix`) keeps the elastic Hessian of an earlier
configuration (a Hessian assembly costs ~20 energy evaluations) and corrects it with secant
(BFGS) pairs. Most of what makes a lagged Hessian stale in the built-in scenes is *rotation*: a
bending bar or a swinging link turns its stiffness with it. This module turns it back
("stiffness warping", Mueller et al. 2002, here on the reduced DOFs):

Every elastic energy of the simulator is invariant under a rotation of the deformed body,
W(R F) = W(F) (isotropic and anisotropic terms alike: they read F^T F and |F a_k|), and F is
linear in the DOFs, F_n(Z) = I + Z G_n, so a left rotation of the DOFs rotates every F:
(R Z) G_n = R (Z G_n). Hence if a group of cubature points has rotated rigidly by R since the
Hessian was assembled, its part of the Hessian is exactly

    H_k(now) = (R (x) I_r) H_k(lag) (R (x) I_r)^T        (rows of Z, a = x, y, z, rotated by R)

and the same holds in the solver's free coordinates (the fixed-point projection acts on the
columns of Z, the rotation on its rows: they commute). The solver splits its cubature points
into spatial clusters (:func:`spatial_clusters`), keeps each cluster's Hessian (in free
coordinates, as 3 x 3 blocks of r x r), and at the start of every step warps each by the
rotation its points have turned through since the assembly: the polar rotation of the cluster's
mean deformation gradient (:func:`gdgen.sim.kernels.cluster_rotations`). The warped sum is a
one-GEMM linear combination of the blocks (:func:`warp_matrix`). Stretch is not warped: the
gradient-norm refresh rule of the solver still reassembles when the matrix is off for other
reasons. The matrix is only the Newton / quasi-Newton H0: every iterate is accepted on the true
energy, so warping changes the path to the step's minimiser, never the minimiser.
"""
from __future__ import annotations

import numpy as np

from gdgen.sim.kernels import HESSIAN_BLOCKS


def spatial_clusters(points: np.ndarray, n: int, iters: int = 25) -> np.ndarray:
    """Labels (C,) int in [0, k) of ``n`` spatial clusters of ``points`` (C,3): Lloyd's k-means
    from a farthest-point start (the first point is the one nearest the centroid), so the result
    is deterministic; empty clusters are dropped and the labels renumbered (k <= n)."""
    X = np.asarray(points, np.float64)
    c = len(X)
    n = int(min(max(n, 1), c))
    if n == 1:
        return np.zeros(c, np.int64)
    first = int(np.argmin(np.linalg.norm(X - X.mean(0), axis=1)))
    idx = [first]
    d = np.linalg.norm(X - X[first], axis=1)
    for _ in range(n - 1):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(X - X[idx[-1]], axis=1))
    C = X[idx].copy()
    lab = np.zeros(c, np.int64)
    for it in range(iters):
        lab_new = np.argmin(((X[:, None, :] - C[None]) ** 2).sum(-1), 1)
        if it > 0 and np.array_equal(lab_new, lab):  # Lloyd's fixed point
            break
        lab = lab_new
        for k in range(n):
            m = lab == k
            if m.any():
                C[k] = X[m].mean(0)
    _, lab = np.unique(lab, return_inverse=True)
    return lab.astype(np.int64)


def cluster_rotations_numpy(F: np.ndarray, vol: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Slow reference of :func:`gdgen.sim.kernels.cluster_rotations`: F (C,3,3), vol (C,), bounds
    (k+1,) -> (k,3,3) polar rotations (in SO(3): for det < 0 the smallest singular direction is
    flipped) of the volume-weighted mean F of each contiguous cluster."""
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        Fm = np.einsum("n,nij->ij", vol[a:b], F[a:b])
        U, _, Vt = np.linalg.svd(Fm)
        if np.linalg.det(U @ Vt) < 0:
            U[:, -1] *= -1
        out.append(U @ Vt)
    return np.array(out)


def free_cluster_blocks(Bt: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per-cluster elastic Hessians in free coordinates as (k, 3, 3, r, r) blocks
    out[k, a, c] = B^T H_k[a, :, c, :] B, from the solver's per-cluster assembly buffers
    Bt (k, K, 6K) (Bt[k][q, t K + p] = H_k[a, p, c, q] for the t-th pair (a, c), a <= c, of
    :data:`gdgen.sim.kernels.HESSIAN_BLOCKS`) and the free basis B (K, r). Diagonal blocks are
    symmetrised and the blocks c < a are the transposes, as in the full assembly."""
    k, K, _ = Bt.shape
    r = B.shape[1]
    # T[k, t][r1, s1] = sum_{q,p} B[q, r1] Bt[k][q, t K + p] B[p, s1] = (B^T block_t B)[s1, r1]
    T = (B.T @ Bt).reshape(k, r, 6, K) @ B                        # (k, r, 6, r) [k, r1, t, s1]
    out = np.empty((k, 3, 3, r, r))
    for t, (a, c) in enumerate(HESSIAN_BLOCKS):
        blk = np.swapaxes(T[:, :, t, :], 1, 2)                     # (k, s1, r1) = B^T H_k[a,:,c,:] B
        if a == c:
            out[:, a, a] = 0.5 * (blk + np.swapaxes(blk, 1, 2))
        else:
            out[:, a, c] = blk
            out[:, c, a] = np.swapaxes(blk, 1, 2)
    return out


def warp_matrix(blocks: np.ndarray, dR: np.ndarray) -> np.ndarray:
    """sum_k (dR_k (x) I_r) H_k (dR_k (x) I_r)^T as a (3r, 3r) matrix, for blocks (k*9, r*r)
    (the C-ordered reshape of :func:`free_cluster_blocks`' (k, 3, 3, r, r)) and rotations
    dR (k, 3, 3): block (a, c) of the result is sum_{k,a',c'} dR_k[a,a'] dR_k[c,c'] H_k[a',c'],
    one (9, 9k) x (9k, r^2) GEMM. With every dR_k = I it is the unwarped sum."""
    k = dR.shape[0]
    r = int(round(np.sqrt(blocks.shape[1])))
    coef = (dR[:, :, None, :, None] * dR[:, None, :, None, :]).transpose(1, 2, 0, 3, 4).reshape(9, 9 * k)
    out = coef @ blocks                                            # [(a, c), (p, q)]
    return out.reshape(3, 3, r, r).transpose(0, 2, 1, 3).reshape(3 * r, 3 * r)


def rotation_angles(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Angles (k,) rad of the relative rotations Ra_k Rb_k^T of two (k,3,3) rotation stacks."""
    tr = np.einsum("kab,kab->k", Ra, Rb)                           # tr(Ra Rb^T)
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))
