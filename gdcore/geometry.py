"""Point-set geometry shared by the scene loaders, the methods and the metric: k nearest
neighbours, nearest-neighbour distances and spacing (SciPy's cKDTree, imported on first use).

Distances are in the points' units (m for scenes)."""
from __future__ import annotations

import numpy as np


class PointTree:
    """A k-d tree of ``points`` (K,3), built once, for repeated queries of the same point set."""

    def __init__(self, points: np.ndarray):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, float)
        self._tree = cKDTree(self.points)

    def knn(self, query: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """As :func:`knn` against this tree's points."""
        q = np.asarray(query, float)
        if not 1 <= k <= len(self.points):
            raise ValueError(f"knn: k must be in [1, {len(self.points)}] (the number of points), got {k}")
        d, i = self._tree.query(q, k=k)
        return np.asarray(d, float).reshape(len(q), k), np.asarray(i, np.int64).reshape(len(q), k)

    def nearest(self, query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """As :func:`nearest` against this tree's points."""
        d, i = self.knn(query, 1)
        return d[:, 0], i[:, 0]


def knn(query: np.ndarray, points: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest rows of ``points`` (K,3), 1 <= k <= K, for each row of ``query`` (M,3),
    nearest first: distances (M,k) and indices (M,k) into ``points``.

    With ``query`` = ``points`` every point's own index comes first (distance 0; for an exact
    duplicate either copy can come first); drop column 0 for "the k - 1 nearest others"."""
    return PointTree(points).knn(query, k)


def nearest(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``query`` (M,3): the distance (M,) to its nearest row of ``points`` (K,3)
    and that row's index (M,) int."""
    d, i = knn(query, points, 1)
    return d[:, 0], i[:, 0]


def nn_distances(points: np.ndarray) -> np.ndarray:
    """Distance (N,) from each of ``points`` (N,3), N >= 2, to its nearest *other* point
    (0 for an exact duplicate)."""
    pts = np.asarray(points, float)
    if len(pts) < 2:
        raise ValueError(f"nn_distances: at least 2 points are needed, got {len(pts)}")
    return knn(pts, pts, 2)[0][:, 1]


def median_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of ``points`` (N,3) over the points that have a nonzero
    one (duplicates ignored); ``nan`` when there is none (fewer than 2 distinct points)."""
    if len(points) < 2:
        return float("nan")
    nn = nn_distances(points)
    nn = nn[nn > 0]
    return float(np.median(nn)) if len(nn) else float("nan")
