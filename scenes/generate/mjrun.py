"""Generic MuJoCo runner: step a model and map its state to the scene's sample points.

Two kinds of attachment of sample points to MuJoCo state (rigid bodies, flex vertices):

* rigid: point i is fixed in the frame of body ``b_i``: p = x_b + R_b @ l_i (l_i from rest);
* flex: point i is a trilinear combination of flex vertices: p = sum_k w_ik v_{id_ik}
  (a sample point embedded in its lattice cell of a MuJoCo ``flexcomp``).

A segment is recorded every ``dt`` s by substepping MuJoCo's own (smaller) time step.
External forces (the ``novel`` influence) are applied exactly as :meth:`Segment.external_force`
defines them: total force F split equally over the masked points, each share acting AT its
point (so a rigid body also gets the matching torque), through ``xfrc_applied``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RigidAttachment:
    """Points attached to named bodies; ``body_index`` (N,) indexes ``body_names``."""

    body_names: list[str]
    body_index: np.ndarray

    def resolve(self, model, data, rest: np.ndarray):
        import mujoco

        ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in self.body_names])
        if (ids < 0).any():
            raise KeyError(f"bodies not in model: {[n for n, i in zip(self.body_names, ids) if i < 0]}")
        self.bid = ids[self.body_index]
        R = data.xmat[self.bid].reshape(-1, 3, 3)
        self.local = np.einsum("nji,nj->ni", R, rest - data.xpos[self.bid])  # R^T (p - x)
        return self

    def positions(self, data) -> np.ndarray:
        R = data.xmat[self.bid].reshape(-1, 3, 3)
        return data.xpos[self.bid] + np.einsum("nij,nj->ni", R, self.local)

    def force_targets(self, model, mask: np.ndarray):
        """Per body: (body id, number of masked points on it, their local centroid)."""
        out = []
        for b in np.unique(self.bid[mask]):
            sel = mask & (self.bid == b)
            out.append((int(b), int(sel.sum()), self.local[sel].mean(0)))
        return out


@dataclass
class FlexEmbedding:
    """Points embedded in flex ``flex_name``: vert_ids (N,8) into its vertices, weights (N,8)."""

    flex_name: str
    vert_ids: np.ndarray
    weights: np.ndarray

    def resolve(self, model, data, rest: np.ndarray):
        import mujoco

        fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, self.flex_name)
        if fid < 0:
            raise KeyError(f"flex {self.flex_name!r} not in model")
        self.adr = int(model.flex_vertadr[fid])
        self.nv = int(model.flex_vertnum[fid])
        return self

    def vertices(self, data) -> np.ndarray:
        return data.flexvert_xpos[self.adr:self.adr + self.nv]

    def positions(self, data) -> np.ndarray:
        v = self.vertices(data)
        return np.einsum("nk,nkj->nj", self.weights, v[self.vert_ids])

    def force_targets(self, model, mask: np.ndarray):
        """Per vertex body: (body id, share of masked points (weights summed), zero offset)."""
        share = np.zeros(self.nv)
        np.add.at(share, self.vert_ids[mask].ravel(), self.weights[mask].ravel())
        bodies = model.flex_vertbodyid[self.adr:self.adr + self.nv]
        return [(int(bodies[v]), float(share[v]), None) for v in np.nonzero(share > 0)[0]]


def _apply_force(data, targets, force: np.ndarray, n_masked: int) -> None:
    data.xfrc_applied[:] = 0.0
    per_point = force / n_masked
    for b, count, local in targets:
        f = per_point * count
        data.xfrc_applied[b, :3] = f
        if local is not None:  # force acts at the points' centroid, not at the body's COM
            p = data.xpos[b] + data.xmat[b].reshape(3, 3) @ local
            data.xfrc_applied[b, 3:] = np.cross(p - data.xipos[b], f)


def run_segment(model, data, attachments, n_frames: int, substeps: int, *, gravity=None, force=None,
                mask=None, reset: bool = True, progress=None) -> list[np.ndarray]:
    """Record ``n_frames`` frames (frame 0 = current/reset state) for each attachment.

    Returns one (n_frames, N_b, 3) array per attachment. ``force`` (3,) N total over the points
    ``mask`` (N,) of the FIRST attachment.
    """
    import mujoco

    if reset:
        mujoco.mj_resetData(model, data)
    if gravity is not None:
        model.opt.gravity[:] = gravity
    mujoco.mj_forward(model, data)
    targets = None
    if force is not None and mask is not None and mask.any() and np.any(force):
        targets = attachments[0].force_targets(model, mask)
        n_masked = int(mask.sum())
    out = [np.empty((n_frames, len(b.positions(data)), 3)) for b in attachments]
    for t in range(n_frames):
        if t > 0:
            for _ in range(substeps):
                if targets is not None:
                    mujoco.mj_step1(model, data)
                    _apply_force(data, targets, np.asarray(force, float), n_masked)
                    mujoco.mj_step2(model, data)
                else:
                    mujoco.mj_step(model, data)
            mujoco.mj_kinematics(model, data)  # positions of the state just reached
            if model.nflex:
                mujoco.mj_flex(model, data)
        for o, b in zip(out, attachments):
            o[t] = b.positions(data)
        if progress is not None:
            progress()
    bad = int(data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number)
    if bad or not all(np.isfinite(o).all() for o in out):
        # MuJoCo resets the state after a blow-up; such a run is no reference motion
        raise FloatingPointError(f"MuJoCo run went unstable ({bad} bad-acceleration warnings)")
    return out
