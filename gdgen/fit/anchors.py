"""Joint anchors inferred from a tracked observation (an addition to the paper's method).

Why: with the Dirichlet gate (``FitConfig.dirichlet_gate``) a part attached to the fixed body
by a joint (the cabinet door) gets modes that are exactly zero on the fixed body, so in
simulation nothing holds it: the energy lives at the cubature points and none of them sees
the cut, and the door falls as a free body. An isotropic soft region (the paper's material
field) resists the door sagging no more than it resists it opening. A hinge is a set of
points of the moving part that stay still while it moves, on a line (a revolute joint) or at
one point (a ball joint); pinning that line or point leaves exactly the joint's rotations.

:func:`observed_anchors` finds the non-fixed sample points whose tracked trajectory never moves
more than ``still`` x the bbox diagonal from rest; if they are compact (rms extent along
their principal axis < ``still`` x diagonal) the anchor is their centroid (a ball joint), if
they lie within that distance of their principal line (rms) the anchors are 3 points on it
spanning them (a hinge); otherwise none (a still region that is neither is not a joint, e.g.
a link at rest, and pinning it would freeze it under new forces). Each anchor carries the
eigenmode weights w of the still points nearest to it (inverse-distance mean of 3), so it pins
the moving part's handles, not the fixed body's. The simulator removes the anchors' DOF
directions like those of fixed points (:class:`gdgen.sim.reduced_solver.ReducedSolver`).

Still points beside a clamp can pass the test too (a stiff rod clamped at one end: its first
layers barely move and lie on a line), which is why :class:`gdgen.method.GDGenMethod` keeps a
joint only when the anchored model calibrates better on the observed window than the model
fitted without anchors (``ReducedMethodConfig.joint_selection``).
"""
from __future__ import annotations

import numpy as np


def detect_joint(rest: np.ndarray, frames: np.ndarray, fixed: np.ndarray, diag: float,
                 still: float = 0.02) -> tuple[dict | None, str]:
    """The joint to the fixed body seen in a tracked observation (needs no eigenmodes, so the
    fit can decide before training whether to gate the modes).

    rest (N,3) m; frames (T,N,3) m tracked positions; fixed (N,) bool; diag (m) bbox diagonal;
    still: see the module docstring. Returns ({"points": (k,3) m, "kind": "line" |
    "point", "still": (N,) bool} or None, a one-line reason)."""
    rest = np.asarray(rest, float)
    frames = np.asarray(frames, float)
    if frames.ndim != 3 or frames.shape[1:] != rest.shape:
        raise ValueError(f"detect_joint: frames must be (T,{len(rest)},3) tracked positions, got {frames.shape}")
    fixed = np.asarray(fixed, bool)
    if not fixed.any():
        return None, "no fixed points to be jointed to"
    disp = np.linalg.norm(frames - rest[None], axis=2).max(0)
    moving_part = ~fixed
    if disp[moving_part].max(initial=0.0) < still * diag:
        return None, "nothing moves in the observation"
    cand = moving_part & (disp < still * diag)
    n = int(cand.sum())
    if n == 0:
        return None, f"no still non-fixed point (max displacement < {still:g} x diagonal)"
    P = rest[cand]
    c = P.mean(0)
    if n == 1:
        pts, kind = c[None], "point"
    else:
        _, sv, vt = np.linalg.svd(P - c, full_matrices=False)
        rms = sv / np.sqrt(n)                      # rms extent along the principal axes
        perp = float(np.sqrt(np.sum(rms[1:] ** 2)))  # rms distance from the principal line
        if rms[0] < still * diag:
            pts, kind = c[None], "point"
        elif perp < still * diag:
            t = (P - c) @ vt[0]
            pts, kind = c[None] + np.linspace(t.min(), t.max(), 3)[:, None] * vt[0][None], "line"
        else:
            return None, (f"{n} still points neither within {still:g} x diagonal of a line (rms distance "
                          f"{perp / diag:.3f} x diagonal) nor of a point: not a joint")
    return {"points": pts, "kind": kind, "still": cand}, f"{kind} joint from {n} still points"


def anchor_weights(joint: dict, rest: np.ndarray, w: np.ndarray) -> np.ndarray:
    """w (k,J+1) at the joint's anchor points: inverse-distance mean over the 3 nearest still
    points (the moving part's weights; the fixed body's may be gated to 0 right next to it)."""
    P = np.asarray(rest, float)[joint["still"]]
    Wc = np.asarray(w, float)[joint["still"]]
    pts = joint["points"]
    d = np.linalg.norm(P[None] - pts[:, None], axis=2)            # (k, n)
    k = min(3, len(P))
    nn = np.argsort(d, axis=1)[:, :k]
    scale = max(float(d.max()), 1e-30)
    inv = 1.0 / np.maximum(np.take_along_axis(d, nn, 1), 1e-9 * scale)
    return np.einsum("ak,akj->aj", inv, Wc[nn]) / inv.sum(1, keepdims=True)


def observed_anchors(rest: np.ndarray, frames: np.ndarray, w: np.ndarray, fixed: np.ndarray, diag: float,
                     still: float = 0.02) -> tuple[dict | None, str]:
    """:func:`detect_joint` + :func:`anchor_weights`: ({"points" (k,3) m, "w" (k,J+1), "kind",
    "n_still"} or None, reason)."""
    joint, why = detect_joint(rest, frames, fixed, diag, still)
    if joint is None:
        return None, why
    return {"points": joint["points"], "w": anchor_weights(joint, rest, w), "kind": joint["kind"],
            "n_still": int(joint["still"].sum())}, why
