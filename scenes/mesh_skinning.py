"""Skin mesh vertices to simulation sample points, so methods can output deformed meshes.

Each vertex v follows a weighted least-squares fit of the motion of its k nearest rest
sample points x_i (weights w_i = 1 / (|v - x_i|^2 + h^2), h = half the median sample
spacing, so the nearest samples dominate without a singular weight at d = 0):

* ``affine``: displacement u(x) = B (x - xbar) + ubar with xbar, ubar the weighted means and
  B = U^T W X M^+, M = X^T W X (X, U the centred rest positions / displacements). The vertex
  moves to v + ubar + B (v - xbar), which is linear in the sample displacements:
  v' = v + sum_i c_vi u_i with fixed coefficients c (V,k). Exact for every global affine motion
  x -> A x + b whenever v - xbar lies in the span of the neighbourhood (always for a
  non-coplanar neighbourhood; M^+ handles flat neighbourhoods on a planar patch).
* ``rigid``: the weighted Kabsch rotation R of the neighbourhood, v' = R (v - xbar) + ybar.
  Exact for every rigid motion; never shears or scales the mesh locally.

:meth:`MeshSkinning.gradients` gives the affine fit's deformation gradient F = I + B at each
vertex (what a splat's covariance follows: Sigma' = F Sigma F^T).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gdcore.geometry import knn, median_spacing


@dataclass
class MeshSkinning:
    """Precomputed vertex -> sample-point skinning (see module docstring).

    vertices (V,3) m rest vertices, rest_points (N,3) m, idx (V,k) neighbour indices,
    weights (V,k) normalised weights, coeffs (V,k) affine coefficients, mode 'affine'|'rigid',
    moment (V,3,3) m^2 the weighted second moment M of each neighbourhood.
    """

    vertices: np.ndarray
    rest_points: np.ndarray
    idx: np.ndarray
    weights: np.ndarray
    coeffs: np.ndarray
    mode: str = "affine"
    moment: np.ndarray | None = None

    @classmethod
    def fit(cls, rest_points: np.ndarray, vertices: np.ndarray, k: int = 8, mode: str = "affine", *,
            point_part: np.ndarray | None = None, vertex_part: np.ndarray | None = None) -> "MeshSkinning":
        """Skin ``vertices`` (V,3) m to ``rest_points`` (N,3) m via their k nearest samples.

        ``point_part`` (N,) / ``vertex_part`` (V,) int: part ids (e.g. the bodies of an
        articulated object); given both, a vertex's neighbours are the k nearest samples of its
        own part (all samples where its part has fewer than k), so a vertex by a hinge does not
        blend the motion of the two bodies."""
        x = np.asarray(rest_points, float)
        v = np.asarray(vertices, float)
        if x.ndim != 2 or x.shape[1] != 3 or len(x) < 2:
            raise ValueError(f"MeshSkinning.fit: rest_points must be (N>=2,3), got {x.shape}")
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"MeshSkinning.fit: vertices must be (V,3), got {v.shape}")
        if mode not in ("affine", "rigid"):
            raise ValueError(f"MeshSkinning.fit: mode must be 'affine' or 'rigid', got {mode!r}")
        k = int(min(max(k, 1), len(x)))
        d, idx = knn(v, x, k)
        if point_part is not None and vertex_part is not None:
            pp, vp = np.asarray(point_part).reshape(-1), np.asarray(vertex_part).reshape(-1)
            if pp.shape != (len(x),) or vp.shape != (len(v),):
                raise ValueError(f"MeshSkinning.fit: point_part must be ({len(x)},) and vertex_part ({len(v)},), "
                                 f"got {pp.shape} and {vp.shape}")
            for part in np.unique(vp):
                own = np.flatnonzero(pp == part)
                sel = vp == part
                if len(own) >= k:
                    d_p, i_p = knn(v[sel], x[own], k)
                    d[sel], idx[sel] = d_p, own[i_p]
        spacing = median_spacing(x)
        spacing = spacing if np.isfinite(spacing) else 1.0
        h = 0.5 * spacing
        w = 1.0 / (d**2 + h**2)
        w /= w.sum(1, keepdims=True)
        X = x[idx]  # (V,k,3)
        xbar = np.einsum("vk,vkc->vc", w, X)
        Xc = X - xbar[:, None, :]
        M = np.einsum("vk,vka,vkb->vab", w, Xc, Xc)
        Mp = np.linalg.pinv(M, rcond=1e-8, hermitian=True)
        # c_i = w_i + w_i X_i^T M^+ (v - xbar)
        coeffs = w + w * np.einsum("vka,vab,vb->vk", Xc, Mp, v - xbar)
        return cls(v.copy(), x.copy(), idx, w, coeffs, mode, M)

    def deform(self, points: np.ndarray) -> np.ndarray:
        """Deformed vertices for sample positions ``points`` (T,N,3) -> (T,V,3), or (N,3) -> (V,3)."""
        p = np.asarray(points, float)
        single = p.ndim == 2
        if single:
            p = p[None]
        if p.ndim != 3 or p.shape[1:] != self.rest_points.shape:
            raise ValueError(f"MeshSkinning.deform: points must be (T,{len(self.rest_points)},3), got {np.shape(points)}")
        Y = p[:, self.idx]  # (T,V,k,3)
        if self.mode == "affine":
            U = Y - self.rest_points[self.idx][None]
            out = self.vertices[None] + np.einsum("vk,tvkc->tvc", self.coeffs, U)
        else:
            X = self.rest_points[self.idx]
            w = self.weights
            xbar = np.einsum("vk,vkc->vc", w, X)
            ybar = np.einsum("vk,tvkc->tvc", w, Y)
            Xc = X - xbar[:, None]
            Yc = Y - ybar[:, :, None]
            H = np.einsum("vk,vka,tvkb->tvab", w, Xc, Yc)  # sum w x y^T
            Us, _, Vt = np.linalg.svd(H)
            D = np.ones(H.shape[:-1])
            D[..., 2] = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(Us, -1, -2)))
            D[D[..., 2] == 0, 2] = 1.0
            R = np.swapaxes(Vt, -1, -2) @ (D[..., :, None] * np.swapaxes(Us, -1, -2))  # R = V D U^T
            out = np.einsum("tvab,vb->tva", R, self.vertices - xbar) + ybar
        return out[0] if single else out

    def gradients(self, points: np.ndarray) -> np.ndarray:
        """Deformation gradients (T,V,3,3) of the affine fit at each vertex for sample positions
        ``points`` (T,N,3) m: F = I + B, B = U^T W X M^+ (module docstring); exact for every global
        affine motion x -> A x + b (F = A).

        Directions a neighbourhood does not span (a flat patch or a line: eigenvalues of M below
        1e-6 of the largest, a stricter cut than the positions' pseudo-inverse because F divides
        by the thickness directly) leave B undetermined; there F carries them by the rotation
        closest to the fitted part (Kabsch), so a rigid motion of a thin shell gives F = R.
        """
        p = np.asarray(points, float)
        if p.ndim != 3 or p.shape[1:] != self.rest_points.shape:
            raise ValueError(f"MeshSkinning.gradients: points must be (T,{len(self.rest_points)},3), got {p.shape}")
        X = self.rest_points[self.idx]                          # (V,k,3)
        w = self.weights
        Xc = X - np.einsum("vk,vkc->vc", w, X)[:, None, :]
        M = self.moment if self.moment is not None else np.einsum("vk,vka,vkb->vab", w, Xc, Xc)
        lam, E = np.linalg.eigh(M)
        keep = lam > 1e-6 * np.maximum(lam[:, -1:], 1e-300)
        inv = np.einsum("vij,vj,vkj->vik", E, np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0), E)
        P_null = np.einsum("vij,vj,vkj->vik", E, (~keep).astype(float), E)
        flat = (~keep).any(1)
        F = np.empty((len(p),) + M.shape)
        for t in range(len(p)):  # one frame at a time: (V,k,3), not (T,V,k,3)
            Y = p[t][self.idx]
            Yc = Y - np.einsum("vk,vkc->vc", w, Y)[:, None, :]
            Ft = np.einsum("vk,vka,vkb->vab", w, Yc, Xc) @ inv  # sum w y x^T M^+ = (I + B) on the spanned part
            if flat.any():
                Us, _, Vt = np.linalg.svd(Ft[flat])
                D = np.ones((int(flat.sum()), 3))
                D[:, 2] = np.sign(np.linalg.det(Us @ Vt))
                D[D[:, 2] == 0, 2] = 1.0
                Ft[flat] += ((Us * D[:, None, :]) @ Vt) @ P_null[flat]
            F[t] = Ft
        return F
