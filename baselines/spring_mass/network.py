"""The spring network of the spring-mass baseline and the skinning of the sample points to its
nodes (NumPy/SciPy).

- nodes: voxel down-sampling of the rest points (one representative per occupied voxel:
  the point nearest the voxel's centroid; voxel size bisected to hit a target count) plus a
  seeded random subset of the remaining points (Spring-Gaus's "voxel + random" nodes).
  Nodes are sample points, so ``node_idx`` indexes ``rest_points``.
- springs: each node to its k nearest nodes with rest length <= ``radius`` (m); pairs
  de-duplicated; rest lengths from the rest state.
- skinning: each point to its ``k_skin`` nearest nodes with normalised inverse-distance
  weights w_ij = (1/(d_ij + eps)) / sum_l (1/(d_il + eps)); displacements are interpolated,
  p_i = P0_i + sum_j w_ij (x_j - X0_j), so weights sum to one and points are reproduced
  exactly at rest.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from gdcore.geometry import knn


def _voxel_representatives(pts: np.ndarray, voxel: float) -> np.ndarray:
    """Index of the point nearest each occupied voxel's centroid (sorted)."""
    lo = pts.min(0)
    keys = np.floor((pts - lo) / voxel).astype(np.int64)
    _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.ravel()
    n_vox = inv.max() + 1
    cnt = np.bincount(inv, minlength=n_vox).astype(float)
    cen = np.stack([np.bincount(inv, weights=pts[:, c], minlength=n_vox) for c in range(3)], 1) / cnt[:, None]
    d = np.linalg.norm(pts - cen[inv], axis=1)
    order = np.lexsort((d, inv))  # by voxel, then distance to its centroid
    first = np.ones(len(order), bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    return np.sort(order[first])


def voxel_size_for(pts: np.ndarray, target: int, iters: int = 30) -> float:
    """Voxel edge (m) whose down-sampling gives about ``target`` occupied voxels (bisection
    on log size; the count is monotone up to grid-offset noise)."""
    ext = float(np.max(pts.max(0) - pts.min(0)))
    if target >= len(pts) or ext <= 0:
        return max(ext, 1e-9) * 1e-6
    lo, hi = ext * 1e-4, ext * 2.0
    for _ in range(iters):
        mid = np.sqrt(lo * hi)
        n = len(_voxel_representatives(pts, mid))
        if n > target:
            lo = mid
        else:
            hi = mid
    return float(hi)


@dataclass
class NodeSkinning:
    """node_idx (A,) indices into the rest points; weights: sparse (N, A) rows sum to 1;
    voxel (m) the down-sampling voxel size."""

    node_idx: np.ndarray
    weights: sp.csr_matrix
    voxel: float

    def points(self, rest_points: np.ndarray, X: np.ndarray, X0: np.ndarray) -> np.ndarray:
        """Point positions (..., N, 3) m from node positions X (..., A, 3)."""
        D = np.asarray(X) - X0
        if D.ndim == 2:
            return rest_points + self.weights @ D
        return rest_points[None] + np.stack([self.weights @ d for d in D])

    def pull_back(self, dL_dP: np.ndarray) -> np.ndarray:
        """Chain rule through the skinning: dL/dX (..., A, 3) = W^T dL/dP."""
        G = np.asarray(dL_dP)
        Wt = self.weights.T.tocsr()
        if G.ndim == 2:
            return Wt @ G
        return np.stack([Wt @ g for g in G])

    def invert(self, rest_points: np.ndarray, P: np.ndarray, X0: np.ndarray, damp: float) -> np.ndarray:
        """Least-squares node positions (A,3) for observed points P (N,3):
        argmin_u |W u - (P - P0)|^2 + damp^2 |u|^2, X = X0 + u (Tikhonov keeps nodes that few
        points see near rest)."""
        from scipy.sparse.linalg import lsqr

        D = np.asarray(P) - rest_points
        U = np.stack([lsqr(self.weights, D[:, c], damp=damp, atol=1e-12, btol=1e-12, iter_lim=2000)[0]
                      for c in range(3)], 1)
        return X0 + U


def make_nodes(rest_points: np.ndarray, n_voxel_nodes: int, random_frac: float, seed: int):
    """(node_idx (A,), voxel (m)): voxel representatives + a seeded random subset."""
    pts = np.asarray(rest_points, float)
    target = int(min(max(n_voxel_nodes, 1), len(pts)))
    voxel = voxel_size_for(pts, target)
    idx = _voxel_representatives(pts, voxel)
    rest = np.setdiff1d(np.arange(len(pts)), idx)
    n_rand = int(min(round(random_frac * len(idx)), len(rest)))
    if n_rand > 0:
        rng = np.random.default_rng(seed)
        idx = np.sort(np.concatenate([idx, rng.choice(rest, n_rand, replace=False)]))
    return idx, voxel


def make_springs(nodes: np.ndarray, k: int, radius: float):
    """(springs (E,2) int with a<b, rest_len (E,) m): k-nearest-node springs no longer
    than ``radius``; every node keeps at least its nearest neighbour."""
    A = len(nodes)
    if A < 2:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    kk = min(k + 1, A)
    d, nb = knn(nodes, nodes, kk)
    pairs = []
    for i in range(A):
        for r in range(1, kk):
            if d[i, r] <= radius or r == 1:
                a, b = i, int(nb[i, r])
                pairs.append((min(a, b), max(a, b)))
    springs = np.unique(np.array(pairs, np.int64), axis=0)
    springs = springs[springs[:, 0] != springs[:, 1]]
    L0 = np.linalg.norm(nodes[springs[:, 1]] - nodes[springs[:, 0]], axis=1)
    return springs, L0


def make_skinning(rest_points: np.ndarray, node_idx: np.ndarray, k_skin: int, voxel: float) -> NodeSkinning:
    """Normalised inverse-distance skinning of every point to its ``k_skin`` nearest nodes."""
    pts = np.asarray(rest_points, float)
    nodes = pts[node_idx]
    kk = int(min(k_skin, len(nodes)))
    d, nb = knn(pts, nodes, kk)
    eps = 1e-3 * voxel  # a node's own point is skinned (almost) only to it
    w = 1.0 / (d + eps)
    w /= w.sum(1, keepdims=True)
    W = sp.csr_matrix((w.ravel(), (np.repeat(np.arange(len(pts)), kk), nb.ravel())), shape=(len(pts), len(nodes)))
    return NodeSkinning(np.asarray(node_idx), W, float(voxel))
