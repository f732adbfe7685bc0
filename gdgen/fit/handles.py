"""Rigid handle transforms and the displacement-form deformation map.

A handle transform is 7 numbers, a unit quaternion (w, x, y, z) and a translation. The map is

    phi(x) = x + sum_{j=0..J} w_j(x) (T_j x - x),    T_j x = R_j x + b_j,   w_0 = 1

*Why the displacement form*: the paper writes phi(x) = sum_j w_j T_j x, which reproduces the
rest shape at T = I only where sum_j w_j(x) = 1, a constraint a free MLP does not satisfy
(Simplicits works with displacements for the same reason). In displacement form identity
handles give phi = x exactly for any weights, and the constant handle 0 carries rigid motion
of the whole body exactly (T_0 rigid, others identity => F = R_0, W_total = 0).

Inside the fit the handles act on normalised coordinates x~ = (x - c)/s (c the rest bbox
centre, s its half diagonal) with translation t~; in world units (m) the same transform is
R x + b with b = c - R c + s t~ (see :func:`to_world`). Its deformation gradient is

    F = I + sum_j [ w_j (R_j - I) + (R_j x~ + t~_j - x~) (d w_j / d x~)^T ]

which is dimensionless and the same in either frame.
"""
from __future__ import annotations

import numpy as np
import torch


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (...,3,3) from quaternions (...,4) wxyz (normalised here)."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], -1).reshape(q.shape[:-1] + (3, 3))


def deform(x: torch.Tensor, w: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """phi(x) (B,M,3) for points x (M,3), weights w (M,H) (incl. constant column),
    rotations R (B,H,3,3), translations t (B,H,3) (all in one consistent frame).

    Evaluated as phi = (1 - sum_h w_h) x + sum_(h,j) (w_h x_j) R_h[:, j] + sum_h w_h t_h: two
    GEMMs with (M, 3H) and (M, H) operands, never the (B,M,H,3) per-handle displacements (4x
    less time forward and backward at B = 32, M = 512, H = 9; :func:`deform_with_F` forms those
    displacements, which F needs, and gives the same phi to round-off)."""
    B, H = R.shape[:2]
    xw = (w[:, :, None] * x[:, None, :]).reshape(len(x), 3 * H)         # [m, (h, j)] = w_mh x_mj
    Rt = R.transpose(-1, -2).reshape(B, 3 * H, 3)                       # [b, (h, j), i] = R_bhij
    return x * (1 - w.sum(1, keepdim=True)) + xw @ Rt + w @ t


def deform_with_F(x, w, gw, R, t):
    """(phi (B,M,3), F (B,M,3,3)); gw (M,H,3) is d w / d x in the frame of x."""
    d = torch.einsum("bhij,mj->bmhi", R, x) + t[:, None] - x[None, :, None]
    pos = x[None] + torch.einsum("mh,bmhi->bmi", w, d)
    eye = torch.eye(3, dtype=x.dtype, device=x.device)
    F = eye + torch.einsum("mh,bhij->bmij", w, R - eye) + torch.einsum("bmhi,mhj->bmij", d, gw)
    return pos, F


def to_world(q: np.ndarray, t_norm: np.ndarray, centre: np.ndarray, scale: float) -> np.ndarray:
    """Handles (...,7) = [unit quaternion wxyz, b (m)] in world units from normalised
    quaternions q (...,4) and translations t~ (...,3): b = c - R c + s t~."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    R = quat_to_matrix(torch.as_tensor(q)).numpy()
    c = np.asarray(centre, float)
    b = c - np.einsum("...ij,j->...i", R, c) + scale * np.asarray(t_norm, float)
    return np.concatenate([q, b], -1)


def handles_to_z(handles: np.ndarray) -> np.ndarray:
    """ReducedModel DOFs z (...,H,3,4) = [R_j - I | b_j] from world handles (...,H,7)."""
    h = np.asarray(handles, float)
    R = quat_to_matrix(torch.as_tensor(h[..., :4])).numpy()
    z = np.concatenate([R - np.eye(3), h[..., 4:, None]], -1)
    return z
