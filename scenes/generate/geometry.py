"""Geometry helpers for the built-in scene generators (deterministic given a seed).

All lengths in metres, z up. Nothing here touches MuJoCo.
"""
from __future__ import annotations

import itertools
import os

import numpy as np


# ----------------------------------------------------------------------------- meshes
def pybullet_mesh(rel_path: str, *, size: float, up: str = "y"):
    """Load a mesh shipped by ``pybullet_data`` (no network), rotate its ``up`` axis to +z,
    scale its largest extent to ``size`` m and centre it at the origin (x,y) with min z = 0.

    Returns a ``trimesh.Trimesh``.
    """
    import pybullet_data
    import trimesh

    path = os.path.join(pybullet_data.getDataPath(), rel_path)
    m = trimesh.load(path, force="mesh", process=True)
    m.merge_vertices(merge_tex=True, merge_norm=True)
    if up == "y":  # (x, y, z) -> (x, -z, y): y becomes z, right-handed
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    m.apply_scale(size / float(m.extents.max()))
    lo, hi = m.bounds
    m.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return m


def sample_solid(mesh, n_surface: int, n_interior: int, rng: np.random.Generator, *, pitch: float | None = None):
    """Surface samples plus interior samples of a (possibly not watertight) mesh.

    Interior samples are uniform in the voxels of the filled voxelisation (pitch m) that are
    not surface voxels, so they never poke out of an open mesh. Returns
    (points (n,3) m, normals (n,3) unit or zero for interior points, enclosed volume m^3
    estimated as the filled voxel count x pitch^3).
    """
    import trimesh

    surf, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=int(rng.integers(2**31)))
    normals = mesh.face_normals[fid]
    pitch = pitch or float(mesh.extents.max()) / 24
    vox = mesh.voxelized(pitch)
    shell = {tuple(i) for i in vox.sparse_indices}
    filled = vox.copy().fill()
    idx = np.array([i for i in filled.sparse_indices if tuple(i) not in shell])
    volume = float(len(filled.sparse_indices)) * filled.pitch[0] ** 3 if np.ndim(filled.pitch) else \
        float(len(filled.sparse_indices)) * float(filled.pitch) ** 3
    if len(idx) == 0 or n_interior == 0:
        return np.asarray(surf, float), np.asarray(normals, float), volume
    centres = filled.indices_to_points(idx)
    pick = rng.integers(0, len(centres), n_interior)
    inner = centres[pick] + (rng.random((n_interior, 3)) - 0.5) * filled.pitch
    pts = np.concatenate([surf, inner])
    nrm = np.concatenate([normals, np.zeros((n_interior, 3))])
    return pts, nrm, volume


def sample_watertight(mesh, n_surface: int, n_interior: int, rng: np.random.Generator):
    """Surface samples + interior samples by rejection with ``mesh.contains`` (watertight
    meshes only). Returns (points (n,3) m, normals (n,3); zero normals for interior)."""
    import trimesh

    surf, fid = trimesh.sample.sample_surface(mesh, n_surface, seed=int(rng.integers(2**31)))
    normals = mesh.face_normals[fid]
    lo, hi = mesh.bounds
    inner = np.zeros((0, 3))
    while len(inner) < n_interior:
        cand = lo + rng.random((max(64, 3 * n_interior), 3)) * (hi - lo)
        inner = np.concatenate([inner, cand[mesh.contains(cand)]])
    inner = inner[:n_interior]
    return (np.concatenate([surf, inner]), np.concatenate([normals, np.zeros((n_interior, 3))]))


def split_counts(total: int, weights) -> list[int]:
    """Integer split of ``total`` proportional to ``weights`` (largest remainder), each >= 1."""
    w = np.asarray(weights, float)
    raw = total * w / w.sum()
    n = np.maximum(1, np.floor(raw).astype(int))
    rem = total - n.sum()
    order = np.argsort(-(raw - np.floor(raw)))
    for i in range(max(0, rem)):
        n[order[i % len(n)]] += 1
    return [int(x) for x in n]


# ----------------------------------------------------------------------------- lattice
_CORNERS = np.array(list(itertools.product((0, 1), repeat=3)))  # bit order (a,b,c) -> a*4+b*2+c


def lattice_tets(points: np.ndarray, pitch: float, origin=None):
    """A hexahedral lattice (cells of edge ``pitch`` m) covering every point, each cell split
    into the 6 Kuhn tetrahedra (conforming across neighbouring cells), plus the trilinear
    embedding of the points in it.

    ``origin`` (3,) m is the lattice corner (default: just below the points' minimum).
    Returns (vertices (V,3) m, tets (E,4) int, vert_ids (N,8) int, weights (N,8)) with
    points == sum_k weights[:,k,None] * vertices[vert_ids[:,k]].
    """
    pts = np.asarray(points, float)
    origin = pts.min(0) - 1e-6 if origin is None else np.asarray(origin, float)
    rel = (pts - origin) / pitch
    cell = np.floor(rel).astype(int)
    frac = rel - cell
    cells = np.unique(cell, axis=0)
    corner_keys = (cells[:, None, :] + _CORNERS[None]).reshape(-1, 3)
    vkeys, inv = np.unique(corner_keys, axis=0, return_inverse=True)
    inv = inv.reshape(len(cells), 8)
    vertices = origin + vkeys * pitch
    tets = []
    for c in range(len(cells)):
        for perm in itertools.permutations(range(3)):
            cur = [0, 0, 0]
            path = [inv[c, 0]]
            for ax in perm:
                cur[ax] = 1
                path.append(inv[c, cur[0] * 4 + cur[1] * 2 + cur[2]])
            # orient positively (MuJoCo elasticity wants consistent orientation)
            a, b, cc, d = (vertices[i] for i in path)
            if np.dot(np.cross(b - a, cc - a), d - a) < 0:
                path[2], path[3] = path[3], path[2]
            tets.append(path)
    cell_index = {tuple(k): i for i, k in enumerate(cells)}
    ci = np.array([cell_index[tuple(k)] for k in cell])
    vert_ids = inv[ci]
    w = np.ones((len(pts), 8))
    for k, (a, b, c) in enumerate(_CORNERS):
        w[:, k] = (frac[:, 0] if a else 1 - frac[:, 0]) * (frac[:, 1] if b else 1 - frac[:, 1]) * \
                  (frac[:, 2] if c else 1 - frac[:, 2])
    return vertices, np.asarray(tets, int), vert_ids, w
