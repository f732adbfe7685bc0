"""Is a detected joint clear-cut? The rigid-rotation residual of the moving part about it.

A joint found by :func:`gdgen.fit.anchors.detect_joint` is a line (hinge) or a point (ball
joint) of still points next to the fixed body. Still points beside a clamp pass that test too
(a bending rod's first layers barely move), which is why :class:`gdgen.method.GDGenMethod`
compares the anchored fit against a fit without anchors. When the whole moving part turns as
one rigid body about the joint, that comparison cannot come out the other way: a body that is
clamped cannot turn rigidly, and the smooth learned modes without anchors tie the part to the
fixed body (on the cabinet the model without anchors calibrates 10x worse). So the method
skips the second fit when the residual computed here is small.

For every observed frame t the best rotation R_t about the joint is fitted to the moving
(non-fixed) points in the least-squares sense,

    R_t = argmin_R sum_i |c + R (p_i - c) - x_ti|^2,

with c the joint's centre; for a hinge R_t is restricted to rotations about the joint line's
direction a, R u = u_par + cos(theta) u_perp + sin(theta) (a x u_perp), whose optimum is
theta = atan2(sum x'.(a x u_perp), sum x'.u_perp) (x' = x_t - c); for a ball joint it is the
Kabsch rotation of the centred point sets. The residual is

    rho = sqrt( sum_ti |c + R_t (p_i - c) - x_ti|^2 / sum_ti |x_ti - p_i|^2 ),

the part of the observed motion a rigid turn about the joint does not explain (0: a rigid
hinged part; ~1: nothing of the motion is such a turn). For a prismatic joint (kind "slide",
direction a, no joint points) the rigid motion is a translation along a,
x_ti = p_i + s_t a with s_t = mean_i (x_ti - p_i).a, and rho is the same ratio for it.
"""
from __future__ import annotations

import numpy as np


def _rotation_about_axis(u: np.ndarray, x: np.ndarray, a: np.ndarray) -> np.ndarray:
    """R u (n,3) for the rotation about the unit axis a (3,) that best maps u (n,3) onto x (n,3)."""
    u_par = (u @ a)[:, None] * a[None]
    u_perp = u - u_par
    a_x_u = np.cross(a[None], u_perp)
    theta = np.arctan2(np.sum(x * a_x_u), np.sum(x * u_perp))
    return u_par + np.cos(theta) * u_perp + np.sin(theta) * a_x_u


def _rotation_kabsch(u: np.ndarray, x: np.ndarray) -> np.ndarray:
    """R u (n,3) for the proper rotation that best maps u (n,3) onto x (n,3) (no translation)."""
    U, _, Vt = np.linalg.svd(u.T @ x)
    d = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = (U @ np.diag([1.0, 1.0, d]) @ Vt).T
    return u @ R.T


def rigid_turn_residual(rest: np.ndarray, frames: np.ndarray, fixed: np.ndarray, joint: dict) -> float:
    """rho of the module docstring (dimensionless, >= 0).

    rest (N,3) m; frames (T,N,3) m tracked positions; fixed (N,) bool; joint: a
    :func:`~gdgen.fit.anchors.detect_joint` result ({"points" (k,3) m, "kind" "line" |
    "point", or "kind" "slide" with "direction" (3,)}). inf when the moving part does not move at all."""
    rest = np.asarray(rest, float)
    frames = np.asarray(frames, float)
    if frames.ndim != 3 or frames.shape[1:] != rest.shape:
        raise ValueError(f"rigid_turn_residual: frames must be (T,{len(rest)},3) tracked positions, "
                         f"got {frames.shape}")
    moving = ~np.asarray(fixed, bool)
    if joint.get("kind") == "slide":  # the best translation along the slide per frame
        a = np.asarray(joint["direction"], float)
        a = a / np.linalg.norm(a)
        disp = frames[:, moving] - rest[moving][None]                  # (T,M,3)
        s_t = (disp @ a).mean(1)                                       # (T,)
        res2 = float(np.sum((disp - s_t[:, None, None] * a) ** 2))
        mot2 = float(np.sum(disp ** 2))
        return float(np.sqrt(res2 / mot2)) if mot2 > 0 else float("inf")
    pts = np.asarray(joint["points"], float)
    c = pts.mean(0)
    u = rest[moving] - c
    axis = None
    if joint.get("kind") == "line" and len(pts) >= 2:
        d = pts[-1] - pts[0]
        n = float(np.linalg.norm(d))
        axis = d / n if n > 0 else None
    res2 = mot2 = 0.0
    for x_t in frames[:, moving]:
        x = x_t - c
        Ru = _rotation_about_axis(u, x, axis) if axis is not None else _rotation_kabsch(u, x)
        res2 += float(np.sum((Ru - x) ** 2))
        mot2 += float(np.sum((x - u) ** 2))
    if not mot2 > 0:
        return float("inf")
    return float(np.sqrt(res2 / mot2))
