"""The project's one metric module.

Chamfer distance (pytorch3d / kaolin convention): for point sets P, Q,

    CD(P, Q) = mean_{p in P} min_{q in Q} |p - q|^2 + mean_{q in Q} min_{p in P} |q - p|^2

computed on coordinates divided by the rest bounding-box diagonal ``diag`` (so the value is
CD / diag^2 in metres), averaged over frames. Tracked L2: mean over points of |p_i - q_i| / diag,
averaged over frames (needs correspondence).
"""
from __future__ import annotations

import numpy as np

from gdcore.geometry import nearest


def point_errors(points: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-point distance (N,) m of ``points`` (N,3) to a ground-truth frame ``reference``: to
    the same point where the two correspond (same shape, tracked), else to the nearest
    reference point (untracked). What the viewer and the snapshots colour by."""
    p, r = np.asarray(points, float), np.asarray(reference, float)
    if p.shape == r.shape:
        return np.linalg.norm(p - r, axis=1)
    return nearest(p, r)[0]


def _check_diag(diag: float, who: str) -> float:
    diag = float(diag)
    if not (np.isfinite(diag) and diag > 0):
        raise ValueError(f"{who}: diag (the rest bounding-box diagonal, m) must be finite and > 0, got {diag}")
    return diag


def chamfer(p: np.ndarray, q: np.ndarray, diag: float = 1.0) -> float:
    """Chamfer distance between (M,3) and (K,3) sets after dividing by ``diag`` (m, > 0)."""
    diag = _check_diag(diag, "chamfer")
    p = np.asarray(p, float) / diag
    q = np.asarray(q, float) / diag
    if len(p) == 0 or len(q) == 0:
        raise ValueError("chamfer: both point sets need at least one point")
    if not (np.isfinite(p).all() and np.isfinite(q).all()):
        raise ValueError("chamfer: point sets must be finite")
    d_pq, _ = nearest(p, q)
    d_qp, _ = nearest(q, p)
    return float(np.mean(d_pq**2) + np.mean(d_qp**2))


def chamfer_and_grad(p: np.ndarray, q: np.ndarray, diag: float = 1.0) -> tuple[float, np.ndarray]:
    """:func:`chamfer` of (M,3) ``p`` and (K,3) ``q`` and its gradient (M,3) w.r.t. ``p`` (1/m):
    d/dp_i = 2 (p_i - q_nn(i)) / (M diag^2) + sum over q_j whose nearest p is p_i of
    2 (p_i - q_j) / (K diag^2) (nearest-neighbour assignments held fixed)."""
    diag = _check_diag(diag, "chamfer_and_grad")
    p = np.asarray(p, float) / diag
    q = np.asarray(q, float) / diag
    if len(p) == 0 or len(q) == 0:
        raise ValueError("chamfer_and_grad: both point sets need at least one point")
    d_pq, i_pq = nearest(p, q)
    d_qp, i_qp = nearest(q, p)
    val = float(np.mean(d_pq**2) + np.mean(d_qp**2))
    g = 2.0 * (p - q[i_pq]) / len(p)
    np.add.at(g, i_qp, 2.0 * (p[i_qp] - q) / len(q))
    return val, g / diag


def chamfer_sequence(pred, gt, diag: float = 1.0) -> float:
    """Mean over frames of :func:`chamfer`; pred and gt are sequences of (M_t,3) sets."""
    if len(pred) != len(gt):
        raise ValueError(f"chamfer_sequence: {len(pred)} predicted frames vs {len(gt)} ground-truth frames")
    return float(np.mean([chamfer(a, b, diag) for a, b in zip(pred, gt)]))


def tracked_l2(pred: np.ndarray, gt: np.ndarray, diag: float = 1.0) -> float:
    """Mean point distance |pred - gt| / diag over (T,N,3) (or (N,3)) arrays."""
    diag = _check_diag(diag, "tracked_l2")
    pred = np.asarray(pred, float)
    gt = np.asarray(gt, float)
    if pred.shape != gt.shape:
        raise ValueError(f"tracked_l2: shapes differ {pred.shape} vs {gt.shape}")
    return float(np.mean(np.linalg.norm(pred - gt, axis=-1)) / diag)


def score_segment(pred: np.ndarray, seg, diag: float) -> dict:
    """{'chamfer': ..., 'l2': ... (tracked only)} of a (T,N,3) prediction against a Segment."""
    gt = seg.points if seg.tracked else seg.frames
    out = {"chamfer": chamfer_sequence(list(pred), list(gt), diag)}
    if seg.tracked:
        out["l2"] = tracked_l2(pred, seg.points, diag)
    return out
