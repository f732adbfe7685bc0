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

Joints without still points (:func:`kinematic_joint`, ``FitConfig.joint_detection``): a
drawer has none, and a hinge axis may lie off every sample point. The rigid motion of the part
next to the fixed body gives its joint: a translation on a line (prismatic: no anchor, the
simulator penalises the part's motion off the line), a rotation about a fixed line (hinge) or
point (ball). A part moving rigidly as a whole also gets its indicator as one more mode in the
reduced model (``FitConfig.rigid_part_mode``), and a stop the observation shows
(:func:`observed_stop`) is kept in simulation (``SolverConfig.joint_limits``).

Still points beside a clamp can pass the test too (a stiff rod clamped at one end: its first
layers barely move and lie on a line), which is why :class:`gdgen.method.GDGenMethod` keeps a
joint only when the anchored model calibrates better on the observed window than the model
fitted without anchors (``ReducedMethodConfig.joint_selection``).
"""
from __future__ import annotations

import numpy as np

from gdcore.geometry import nearest


def detect_joint(rest: np.ndarray, frames: np.ndarray, fixed: np.ndarray, diag: float,
                 still: float = 0.02, detection: str = "kinematic") -> tuple[dict | None, str]:
    """The joint to the fixed body seen in a tracked observation (needs no eigenmodes, so the
    fit can decide before training whether to gate the modes).

    rest (N,3) m; frames (T,N,3) m tracked positions; fixed (N,) bool; diag (m) bbox diagonal;
    still: see the module docstring. First the still points (:func:`still_joint`); where they
    show no joint and ``detection`` is "kinematic", the rigid motion of the part next to the
    fixed body (:func:`kinematic_joint`: also prismatic joints and hinges whose axis no sample
    point lies near, which have no still points); "still": the still points only. Returns
    ({"points": (k,3) m, "kind": "line" | "point" | "slide", "still": (N,) bool, ...} or None,
    a one-line reason)."""
    if detection not in ("kinematic", "still"):
        raise ValueError(f"detect_joint: detection must be 'kinematic' or 'still', got {detection!r}")
    joint, why = still_joint(rest, frames, fixed, diag, still)
    if detection == "kinematic" and why not in _NO_MOTION:
        joint2, why2 = kinematic_joint(np.asarray(rest, float), np.asarray(frames, float), np.asarray(fixed, bool),
                                       diag, still)
        if joint is None:
            joint, why = (joint2, why2) if joint2 is not None else (None, f"{why}; {why2}")
        elif joint2 is not None:  # the still points' joint, on the rigid part the motion shows
            joint["part"] = joint2["part"]
    if joint is not None:
        joint["stop"] = observed_stop(rest, frames, joint.get("part", ~np.asarray(fixed, bool)))
        if joint["stop"] is not None:
            why += f", stop at {joint['stop']['range'][1]:.3g} m travel"
        elif joint["kind"] == "slide" and _slides_back(rest, frames, joint):
            return None, (f"{why}, but it slides back without a stop: a spring, which the gated modes "
                          "would cut (no joint)")
    return joint, why


def _slides_back(rest, frames, joint, back: float = 0.1) -> bool:
    """The part's travel along its slide ends more than ``back`` x its largest travel short of
    it: something pulls it back (a spring on the slide; zoo slider-spring), which the Dirichlet
    gate would cut (measured: zoo/slider-spring-s0 observed Chamfer ratio 0.94 -> 2.9e3, the
    block slides off)."""
    part = joint["part"]
    s = (np.asarray(frames, float)[:, part].mean(1) - np.asarray(rest, float)[part].mean(0)) @ joint["direction"]
    return bool(s.max() - s[-1] > back * s.max())


_NO_MOTION = ("no fixed points to be jointed to", "nothing moves in the observation")


def still_joint(rest: np.ndarray, frames: np.ndarray, fixed: np.ndarray, diag: float,
                still: float = 0.02) -> tuple[dict | None, str]:
    """The joint from the still non-fixed points (see the module docstring); arguments and
    result as :func:`detect_joint`."""
    rest = np.asarray(rest, float)
    frames = np.asarray(frames, float)
    if frames.ndim != 3 or frames.shape[1:] != rest.shape:
        raise ValueError(f"detect_joint: frames must be (T,{len(rest)},3) tracked positions, got {frames.shape}")
    fixed = np.asarray(fixed, bool)
    if not fixed.any():
        return None, _NO_MOTION[0]
    disp = np.linalg.norm(frames - rest[None], axis=2).max(0)
    moving_part = ~fixed
    if disp[moving_part].max(initial=0.0) < still * diag:
        return None, _NO_MOTION[1]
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



def rigid_motion(P0: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rigid motion (Kabsch) x = R X + t from points P0 (n,3) m to P (n,3) m:
    (R (3,3), t (3,) m, rms residual m)."""
    c0, c = P0.mean(0), P.mean(0)
    U, _, Vt = np.linalg.svd((P0 - c0).T @ (P - c))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = c - R @ c0
    res = P - (P0 @ R.T + t)
    return R, t, float(np.sqrt(np.mean(np.sum(res ** 2, 1))))


def kinematic_joint(rest: np.ndarray, frames: np.ndarray, fixed: np.ndarray, diag: float, still: float = 0.02,
                    near: float = 0.1) -> tuple[dict | None, str]:
    """The joint of the rigid part next to the fixed body, from its observed motion.

    The non-fixed points within ``near`` x diagonal of the fixed body's nearest approach (at
    least 8) are that part's sample; a least-squares rigid motion (R_t, t_t) per frame must
    fit them to ``still`` x diagonal (rms), else there is no rigid part (a soft body). The
    part is every non-fixed point that follows (R_t, t_t) to that tolerance over the whole
    window. Then, with ``tol`` = ``still`` x diagonal:

    - the part does not move (max |t_t| and rotation arm < ``tol``), or no point of it moves
      more than 5 ``tol`` (a region that barely moves fits a rigid motion whatever it is, the
      links next to a rope's fixed end): no joint;
    - it does not turn (max_t angle(R_t) x the part's rms radius < ``tol``): translations on
      a line (rms distance of the centroid path from its principal line < ``tol``) are a
      prismatic joint (``"slide"``: direction d, oriented along the largest travel), else none;
    - it turns: the point p that moves least, argmin sum_t |(R_t - I) p + t_t|^2 (nearest to
      the part's centroid where that is not unique), must stay within ``tol`` (rms), else no
      joint (a part that floats). If the rotation axes agree (every point of the line through
      p along the mean axis a, over the part's extent along a, stays within ``tol``), a hinge
      (``"line"``: 3 anchor points on that line), else a ball joint at p (``"point"``).

    Returns (joint dict as :func:`detect_joint`'s, plus "part" (N,) bool, and for a slide
    "direction" (3,); or None, reason)."""
    tol = still * diag
    mov = ~fixed
    iv = np.flatnonzero(mov)
    d, _ = nearest(rest[iv], rest[fixed])
    sel = iv[d <= d.min() + near * diag]
    if len(sel) < 8:
        sel = iv[np.argsort(d)[:min(8, len(iv))]]
    if len(sel) < 4:
        return None, f"{len(sel)} moving points next to the fixed body: too few for a rigid motion"
    P0 = rest[sel]
    fits = [rigid_motion(P0, f[sel]) for f in frames]
    worst = max(r for _, _, r in fits)
    if worst > tol:
        return None, (f"the moving points next to the fixed body do not move rigidly (rms residual "
                      f"{worst / diag:.3f} x diagonal)")
    R = np.stack([f[0] for f in fits])
    t = np.stack([f[1] for f in fits])
    pred = np.einsum("tab,nb->tna", R, rest) + t[:, None]
    part = mov & (np.linalg.norm(frames - pred, axis=2).max(0) < tol)
    c = rest[part].mean(0)
    radius = float(np.sqrt(np.mean(np.sum((rest[part] - c) ** 2, 1))))
    ang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    shift = np.linalg.norm(frames[:, part].mean(1) - c, axis=1)
    if shift.max() < tol and ang.max() * radius < tol:
        return None, "the part next to the fixed body does not move"
    reach = float(np.linalg.norm(frames[:, part] - rest[part], axis=2).max())
    if reach < 5 * tol:  # within a few tolerances of rest any small region fits a rigid motion
        return None, (f"the part next to the fixed body moves too little to tell a rigid joint (at most "
                      f"{reach / diag:.3f} x diagonal)")
    base = {"part": part, "still": _mask(len(rest), sel)}
    if ang.max() * radius < tol:
        u = frames[:, part].mean(1) - c                        # (T,3) centroid path
        _, sv, vt = np.linalg.svd(u, full_matrices=False)
        perp = float(np.sqrt(np.sum(sv[1:] ** 2) / len(u)))
        if perp > tol:
            return None, f"the part translates off a line (rms {perp / diag:.3f} x diagonal): not a prismatic joint"
        dvec = vt[0] * np.sign(u[np.argmax(np.abs(u @ vt[0]))] @ vt[0])
        s = u @ dvec
        return dict(base, kind="slide", points=np.zeros((0, 3)), direction=dvec), \
            f"prismatic joint from {int(part.sum())} rigidly moving points (travel {s.max():.3g} m)"
    A = np.concatenate(list(R - np.eye(3)[None]), 0)          # (3T,3)
    b = -np.concatenate(list(t + (R - np.eye(3)[None]) @ c), 0)
    q = np.linalg.lstsq(A, b, rcond=1e-6)[0]
    p = c + q
    drift = float(np.sqrt(np.mean(np.sum(((R - np.eye(3)[None]) @ p + t) ** 2, 1))))
    if drift > tol:
        return None, f"the part turns about no fixed point (rms drift {drift / diag:.3f} x diagonal): not a joint"
    big = ang > 0.5 * ang.max()
    ax = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], 1)[big]
    ax = ax / np.maximum(np.linalg.norm(ax, axis=1, keepdims=True), 1e-30)
    ax = ax * np.sign(ax @ ax[0])[:, None]
    a = ax.mean(0)
    a = a / np.linalg.norm(a)
    sa = (rest[part] - p) @ a
    line = p[None] + np.linspace(sa.min(), sa.max(), 3)[:, None] * a[None]
    off = np.linalg.norm(np.einsum("tab,nb->tna", R - np.eye(3)[None], line) + t[:, None], axis=2).max()
    if off < tol:
        return dict(base, kind="line", points=line), f"hinge joint from {int(part.sum())} rigidly moving points"
    return dict(base, kind="point", points=p[None]), f"ball joint from {int(part.sum())} rigidly moving points"


def _mask(n: int, idx: np.ndarray) -> np.ndarray:
    m = np.zeros(n, bool)
    m[idx] = True
    return m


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


def model_anchors(joint: dict, rest: np.ndarray, w: np.ndarray) -> dict:
    """The model's joint anchors for ``joint`` (:func:`detect_joint`) given the modes w (N,J+1)
    on the rest points (N,3) m: {"points" (k,3) m, "w" (k,J+1)} pinned in simulation (none for
    a slide); for a prismatic joint "slide_direction" (3,), "slide_points" (P,3) m and
    "slide_w" (P,J+1): the part's sample points, whose motion off the direction is penalised
    (:func:`gdgen.sim.system.slide_penalty`); with an observed stop "stop_direction" (3,),
    "stop_range" (2,) m, "stop_points" (P,3) m, "stop_w" (P,J+1) (the part's centroid travel
    limited to the range, :class:`gdgen.sim.potential.JointStop`)."""
    rest = np.asarray(rest, float)
    w = np.asarray(w, float)
    if joint["kind"] == "slide":
        part = joint["part"]
        out = {"points": np.zeros((0, 3)), "w": np.zeros((0, w.shape[1])),
               "slide_direction": np.asarray(joint["direction"], float), "slide_points": rest[part],
               "slide_w": w[part]}
    else:
        out = {"points": np.asarray(joint["points"], float), "w": anchor_weights(joint, rest, w)}
    stop = joint.get("stop")
    if stop is not None:
        out.update(stop_direction=np.asarray(stop["direction"], float), stop_range=np.asarray(stop["range"], float),
                   stop_points=rest[stop["part"]], stop_w=w[stop["part"]])
    return out


def observed_anchors(rest: np.ndarray, frames: np.ndarray, w: np.ndarray, fixed: np.ndarray, diag: float,
                     still: float = 0.02, detection: str = "kinematic") -> tuple[dict | None, str]:
    """:func:`detect_joint` + :func:`model_anchors`: (the model's anchors + "kind", "n_still"
    or None, reason)."""
    joint, why = detect_joint(rest, frames, fixed, diag, still, detection)
    if joint is None:
        return None, why
    return dict(model_anchors(joint, rest, w), kind=joint["kind"], n_still=int(joint["still"].sum())), why


def observed_stop(rest: np.ndarray, frames: np.ndarray, part: np.ndarray, fast: float = 0.7, halt: float = 0.25,
                  hold: float = 0.2, quiet: float = 0.02) -> dict | None:
    """A joint stop the observation shows: the part (``part`` (N,) bool) moving at more than
    ``fast`` x its peak centroid speed loses more than 1 - ``halt`` of that speed within 2
    frames (an impact: a smooth turnaround or a damped settling decelerates over many frames),
    and it ends at rest (speed < ``quiet`` x peak over the last ``hold`` of the frames) at 90 %
    or more of its largest travel. Returns {"direction" (3,): the unit vector from the rest
    centroid to the final one, "range" (2,) m: [min(0, least travel along it), final travel],
    "part"} or None. The stop is linear in the part's centroid: exact for a slide; for a hinge
    the travel along the chord grows monotonically with the angle up to half the final angle +
    90 deg, so it stops the swing at the observed angle."""
    part = np.asarray(part, bool)
    c = np.asarray(frames, float)[:, part].mean(1)
    u = c - np.asarray(rest, float)[part].mean(0)
    if len(c) < 6:
        return None
    v = np.linalg.norm(np.diff(c, axis=0), axis=1)
    peak = float(v.max())
    n_hold = max(2, int(np.ceil(hold * len(v))))
    end = np.linalg.norm(u[-1])
    if peak <= 0 or end < 0.9 * np.linalg.norm(u, axis=1).max() or v[-n_hold:].max() > quiet * peak:
        return None
    if not np.any((v[:-2] > fast * peak) & (v[2:] < halt * v[:-2])):
        return None
    e = u[-1] / end
    s = u @ e
    return {"direction": e, "range": np.array([min(0.0, float(s.min())), float(end)]), "part": part}
