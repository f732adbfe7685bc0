"""The hand-off between fitting (Torch) and the reduced-order simulator (Taichi).

Deformation map (displacement form), with handle 0 the constant handle w_0 = 1:

    phi(x) = x + sum_{j=0..J} w_j(x) (T_j x - x),     T_j = [A_j | b_j] in R^{3x4}

Identity handles (A_j = I, b_j = 0) give the rest shape exactly whatever the weights; the
paper's sum_j w_j T_j x is the identity at T = I only where sum_j w_j = 1. The constant
handle makes a rigid motion of the whole body exact (T_0 rigid, others identity; Simplicits
appends the same constant column). With z_j = (A_j - I, b_j) the map is linear in z:

    phi(x)  = x + sum_j w_j(x) (D_j x + b_j),            D_j = A_j - I
    F(x)    = I + sum_j [ w_j(x) D_j + (D_j x + b_j) grad w_j(x)^T ]

so dF/dz is a constant per point, precomputed once per model.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ReducedModel:
    """Everything the reduced simulator needs, as numpy arrays on the rest sample points.

    rest_points (N,3) m; w (N,J+1) eigenmode weights incl. the constant column 0;
    grad_w (N,J+1,3) 1/m, d w / d x (column 0 is zero); volume (N,) m^3; mass (N,) kg;
    E (N,4) Pa = [E_iso, E_aniso_1..3] (zeros for isotropic-only models); nu Poisson ratio;
    axes (3,3) rows a_k of the anisotropy directions (world axes by default);
    joint_anchors: None or {"points" (k,3) m, "w" (k,J+1)}: points pinned in simulation like fixed
    points (joint anchors inferred from an observation, :mod:`gdgen.fit.anchors`), and for a
    prismatic joint "slide_direction" (3,), "slide_points" (P,3) m, "slide_w" (P,J+1): points
    whose motion off the direction is penalised (:func:`gdgen.sim.system.slide_penalty`); with
    an observed stop "stop_direction", "stop_range", "stop_points", "stop_w"
    (:class:`gdgen.sim.potential.JointStop`).
    """

    rest_points: np.ndarray
    w: np.ndarray
    grad_w: np.ndarray
    volume: np.ndarray
    mass: np.ndarray
    E: np.ndarray
    nu: float = 0.3
    axes: np.ndarray = field(default_factory=lambda: np.eye(3))
    info: dict = field(default_factory=dict)
    joint_anchors: dict | None = None

    @property
    def n_handles(self) -> int:
        """J + 1 (including the constant handle)."""
        return int(self.w.shape[1])

    def positions(self, z: np.ndarray, points: np.ndarray | None = None, w: np.ndarray | None = None) -> np.ndarray:
        """phi(x) for DOFs z (J+1,3,4) = [D_j | b_j]; default on the rest sample points."""
        x = self.rest_points if points is None else points
        w = self.w if w is None else w
        disp = np.einsum("jab,nb->nja", z[:, :, :3], x) + z[None, :, :, 3]
        return x + np.einsum("nj,nja->na", w, disp)

    def deformation_gradient(self, z: np.ndarray) -> np.ndarray:
        """F (N,3,3) at the sample points for DOFs z (J+1,3,4)."""
        x = self.rest_points
        disp = np.einsum("jab,nb->nja", z[:, :, :3], x) + z[None, :, :, 3]
        F = np.eye(3)[None] + np.einsum("nj,jab->nab", self.w, z[:, :, :3])
        return F + np.einsum("nja,njb->nab", disp, self.grad_w)
