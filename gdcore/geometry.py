"""Point-set geometry shared by the scene loaders, the methods and the metric: nearest-neighbour
distances and spacing (SciPy's cKDTree, imported on first use).

Distances are in the points' units (m for scenes)."""
from __future__ import annotations

import numpy as np


def nearest(query: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each row of ``query`` (M,3): the distance (M,) to its nearest row of ``points`` (K,3)
    and that row's index (M,) int."""
    from scipy.spatial import cKDTree

    d, i = cKDTree(np.asarray(points, float)).query(np.asarray(query, float), k=1)
    return np.asarray(d, float), np.asarray(i, np.int64)


def nn_distances(points: np.ndarray) -> np.ndarray:
    """Distance (N,) from each of ``points`` (N,3), N >= 2, to its nearest *other* point
    (0 for an exact duplicate)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, float)
    if len(pts) < 2:
        raise ValueError(f"nn_distances: at least 2 points are needed, got {len(pts)}")
    d, _ = cKDTree(pts).query(pts, k=2)
    return d[:, 1]


def median_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of ``points`` (N,3) over the points that have a nonzero
    one (duplicates ignored); ``nan`` when there is none (fewer than 2 distinct points)."""
    if len(points) < 2:
        return float("nan")
    nn = nn_distances(points)
    nn = nn[nn > 0]
    return float(np.median(nn)) if len(nn) else float("nan")
