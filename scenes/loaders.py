"""Geometry loaders: point clouds, meshes and 3D Gaussian splats -> :class:`Scene`.

``load_geometry`` dispatches by extension and returns a Scene with no trajectories (rest
state only, default gravity (0,0,-9.81) m/s^2, dt 1/30 s, no floor):

======================  ====================================================================
``.ply`` (3DGS attrs)    3D Gaussian splats (:mod:`scenes.gaussians`); sample points = centres
``.ply`` (no faces)      point cloud: vertex x y z [nx ny nz]
``.ply`` (faces)         mesh (trimesh)
``.npz``                 key ``points`` (N,3) m, optional ``normals`` (N,3), ``mass`` (N,) kg
``.npy``                 (N,3) m
``.xyz``                 text, one point per line: ``x y z [nx ny nz]`` (m)
``.obj .stl .glb .off``  mesh (trimesh): surface samples + interior samples when watertight
======================  ====================================================================

Mass: ``mass`` from the file if given, else ``density`` (kg/m^3) x per-point volume. Point
volume: for watertight meshes the mesh volume / N (so the total mass is density x mesh
volume), otherwise the median nearest-neighbour spacing cubed
(:func:`scenes.scene.estimate_point_volume`).

Every failure is a :class:`SceneError` naming file, field and expectation.
"""
from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from scenes.errors import SceneError
from scenes.gaussians import is_gs_ply, read_gs_ply, read_ply_header, read_ply_vertices
from scenes.scene import DEFAULT_DENSITY, Gaussians, MeshData, Scene, make_scene, validate_points

POINT_EXTS = (".npz", ".npy", ".xyz")
MESH_EXTS = (".obj", ".stl", ".glb", ".gltf", ".off")
OBS_EXTS = (".h5", ".hdf5")
GEOMETRY_EXTS = (".ply",) + POINT_EXTS + MESH_EXTS


# ---------------------------------------------------------------------------- validation
def _as_points(path, field, arr, *, cols=3) -> np.ndarray:
    a = np.asarray(arr)
    if a.dtype.kind not in "fiu":
        raise SceneError(path, field, f"a numeric array (N,{cols}) m", f"dtype {a.dtype}")
    if a.ndim != 2 or a.shape[1] != cols:
        raise SceneError(path, field, f"shape (N,{cols}) m", f"shape {a.shape}")
    a = a.astype(np.float64)
    bad = ~np.isfinite(a).all(1)
    if bad.any():
        raise SceneError(path, field, "finite coordinates (m)", f"{int(bad.sum())} rows with NaN/inf")
    return a


def _scene(path, rep, pts, *, density, mass=None, volume=None, normals=None, mesh=None, gaussians=None,
           kind="") -> Scene:
    validate_points(path, pts)
    if normals is not None:
        normals = _as_points(path, "normals", normals)
        if len(normals) != len(pts):
            raise SceneError(path, "normals", f"shape ({len(pts)},3)", f"shape {normals.shape}")
    if mass is not None:
        mass = np.asarray(mass)
        if mass.dtype.kind not in "fiu" or mass.shape != (len(pts),):
            raise SceneError(path, "mass", f"a numeric array ({len(pts)},) kg", f"shape {mass.shape} dtype {mass.dtype}")
        mass = mass.astype(float)
        if not (np.isfinite(mass).all() and (mass > 0).all()):
            raise SceneError(path, "mass", "finite positive masses (kg)")
    if not (np.isfinite(density) and density > 0):
        raise SceneError(path, "density", "a finite density > 0 kg/m^3", f"{density}")
    return make_scene(Path(path).stem, rep, pts, mass=mass, volume=volume, density=density, normals=normals,
                      mesh=mesh, gaussians=gaussians, kind=kind, source=str(path),
                      description=f"loaded from {Path(path).name}")


def _subsample(n, max_points, seed):
    if max_points is None or n <= max_points:
        return None
    return np.sort(np.random.default_rng(seed).choice(n, int(max_points), replace=False))


# ---------------------------------------------------------------------------- loaders
def load_points_file(path, *, density=DEFAULT_DENSITY, max_points=None, seed=0) -> Scene:
    """.npz / .npy / .xyz / vertex-only .ply point cloud -> Scene (representation 'points')."""
    path = str(path)
    ext = Path(path).suffix.lower()
    normals = mass = None
    if ext == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "points" not in z.files:
                    raise SceneError(path, "points", "an array 'points' (N,3) m in the .npz", f"keys {z.files}")
                pts = _as_points(path, "points", z["points"])
                normals = z["normals"] if "normals" in z.files else None
                mass = z["mass"] if "mass" in z.files else None
        except SceneError:
            raise
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
            raise SceneError(path, "<file>", "a readable .npz archive", f"{type(e).__name__}: {e}") from None
    elif ext == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise SceneError(path, "<file>", "a readable .npy array (N,3) m", f"{type(e).__name__}: {e}") from None
        pts = _as_points(path, "points", arr)
    elif ext == ".xyz":
        try:
            with open(path, "rb") as f:
                raw = f.read().decode("utf-8", errors="replace")
            rows = [ln.replace(",", " ").split() for ln in raw.splitlines()]
            rows = [r for r in rows if r and not r[0].startswith("#")]
            widths = {len(r) for r in rows}
            if len(widths) > 1 or (widths and widths.pop() not in (3, 6)):
                raise SceneError(path, "points", "lines of 3 (x y z) or 6 (x y z nx ny nz) numbers",
                                 f"column counts {sorted({len(r) for r in rows})[:5]}")
            table = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
        except ValueError as e:
            if isinstance(e, SceneError):
                raise
            raise SceneError(path, "points", "numeric x y z [nx ny nz] lines", str(e)[:80]) from None
        if table.shape[0] == 0:
            raise SceneError(path, "points", "at least 2 points", "0")
        pts = _as_points(path, "points", table[:, :3])
        if table.shape[1] == 6:
            normals = table[:, 3:]
    elif ext == ".ply":
        d = read_ply_vertices(path)
        if not all(k in d for k in "xyz"):
            raise SceneError(path, "vertex", "vertex properties x y z", f"properties {list(d)[:8]}")
        pts = _as_points(path, "vertex.x,y,z", np.stack([d["x"], d["y"], d["z"]], 1))
        if all(k in d for k in ("nx", "ny", "nz")):
            normals = np.stack([d["nx"], d["ny"], d["nz"]], 1)
    else:
        raise SceneError(path, "<extension>", "a point cloud (.ply .npz .npy .xyz)", ext or "none")
    keep = _subsample(len(pts), max_points, seed)
    if keep is not None:
        pts = pts[keep]
        normals = None if normals is None else np.asarray(normals)[keep]
        mass = None if mass is None else np.asarray(mass)[keep]
    return _scene(path, "points", pts, density=density, mass=mass, normals=normals)


def load_gaussians_file(path, *, min_opacity=None, density=DEFAULT_DENSITY, max_points=None, seed=0) -> Scene:
    """3DGS PLY -> Scene (representation 'gaussians', sample points = splat centres)."""
    g = read_gs_ply(path, min_opacity=min_opacity)
    keep = _subsample(len(g.centres), max_points, seed)
    if keep is not None:
        g = g.select(keep)
    return _scene(path, "gaussians", np.asarray(g.centres, float), density=density, gaussians=g)


def _load_trimesh(path):
    import trimesh

    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt files; report them all as one line
        raise SceneError(path, "mesh", "a readable mesh file", f"{type(e).__name__}: {str(e)[:100]}") from None
    if not isinstance(m, trimesh.Trimesh):
        raise SceneError(path, "mesh", "a triangle mesh", type(m).__name__)
    verts = np.asarray(m.vertices)
    faces = np.asarray(m.faces)
    if faces.ndim != 2 or len(faces) == 0:
        raise SceneError(path, "mesh.faces", "at least one triangle face (F,3)", "0 faces")
    if verts.ndim != 2 or verts.shape[1] != 3 or len(verts) < 3:
        raise SceneError(path, "mesh.vertices", "at least 3 vertices (V,3) m", f"shape {verts.shape}")
    if not np.isfinite(verts).all():
        raise SceneError(path, "mesh.vertices", "finite coordinates (m)", "NaN/inf")
    if faces.min() < 0 or faces.max() >= len(verts):
        raise SceneError(path, "mesh.faces", f"vertex indices in [0,{len(verts)})")
    if not (m.area_faces > 0).any():
        raise SceneError(path, "mesh.faces", "faces with non-zero area", "all faces degenerate")
    return m


def sample_mesh(mesh, n_samples: int, *, seed: int = 0, surface_fraction: float = 0.3):
    """Sample points of a trimesh mesh.

    Returns (points (N,3) m, is_surface (N,) bool, interior). For a watertight mesh
    ``round(surface_fraction * n)`` points are uniform on the surface (area-weighted) and the
    rest uniform in the interior (rejection sampling in the bounding box with
    ``mesh.contains``); otherwise all are surface samples. ``interior`` tells which case.
    """
    rng = np.random.default_rng(seed)
    watertight = bool(mesh.is_watertight) and abs(float(mesh.volume)) > 0
    n_surf = int(round(surface_fraction * n_samples)) if watertight else n_samples
    n_int = n_samples - n_surf
    surf, _ = _sample_surface(mesh, n_surf, rng)
    if n_int <= 0:
        return surf, np.ones(len(surf), bool), False
    lo, hi = mesh.bounds
    fill = min(1.0, abs(float(mesh.volume)) / max(float(np.prod(hi - lo)), 1e-300))
    inside = []
    have = tried = 0
    # Candidate budget: enough for the expected fill ratio (3x margin), at most 3e6 (~10 s with
    # embree). A mesh whose contains() disagrees with its own volume (self-intersecting,
    # corrupt) is detected on the first batch and topped up with surface samples instead.
    # A fill ratio below 1e-4 (a very thin sheet or rod, or a corrupt mesh) is not worth
    # rejection sampling: all samples go on the surface (the mass still uses the volume).
    budget = 0 if fill < 1e-4 else min(3_000_000, max(100_000, int(3 * n_int / fill)))
    while have < n_int and tried < budget:
        m = int(min(2e5, max(2e4, 1.5 * (n_int - have) / fill)))
        cand = rng.uniform(lo, hi, size=(m, 3))
        tried += m
        got = cand[mesh.contains(cand)]
        inside.append(got)
        have += len(got)
        if tried == m and fill * m >= 20 and len(got) < 0.1 * fill * m:
            break
    interior = np.concatenate(inside)[:n_int] if inside else np.zeros((0, 3))
    if len(interior) < n_int:  # pathological mesh: top up with surface samples
        extra, _ = _sample_surface(mesh, n_int - len(interior), rng)
        surf = np.concatenate([surf, extra])
    pts = np.concatenate([surf, interior])
    return pts, np.arange(len(pts)) < len(surf), True


def _sample_surface(mesh, n, rng):
    import trimesh

    if n <= 0:
        return np.zeros((0, 3)), np.zeros(0, int)
    pts, fid = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))
    return np.asarray(pts, float), np.asarray(fid)


def load_mesh_file(path, *, n_samples=1500, seed=0, density=DEFAULT_DENSITY, surface_fraction=0.3) -> Scene:
    """Mesh (trimesh: .obj .ply .stl .glb .off) -> Scene (representation 'mesh'), keeping
    ``Scene.mesh`` (the file's vertices and faces) so outputs can deform the vertices."""
    path = str(path)
    if int(n_samples) < 2:
        raise SceneError(path, "n_samples", "at least 2 sample points", f"{n_samples}")
    m = _load_trimesh(path)
    # Triangle soups (STL, some OBJ/GLB exports) repeat vertices per face; merging them only for
    # the watertightness test and sampling keeps the file's own vertices in Scene.mesh.
    topo = m
    if not m.is_watertight:
        topo = m.copy()
        topo.merge_vertices()
    pts, is_surf, solid = sample_mesh(topo, int(n_samples), seed=seed, surface_fraction=surface_fraction)
    volume = np.full(len(pts), abs(float(topo.volume)) / len(pts)) if solid else None
    sc = _scene(path, "mesh", pts, density=density, volume=volume,
                mesh=MeshData(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)),
                kind="solid mesh" if solid else "surface mesh")
    sc.attrs["surface_samples"] = int(is_surf.sum())
    sc.attrs["watertight"] = bool(solid)
    return sc


def load_geometry(path: str | os.PathLike, *, n_samples: int = 1500, seed: int = 0,
                  density: float = DEFAULT_DENSITY, min_opacity: float | None = None,
                  max_points: int | None = None, surface_fraction: float = 0.3) -> Scene:
    """Load a geometry file (no trajectories) as a Scene; dispatch by extension.

    n_samples: sample points for meshes. min_opacity: drop 3DGS splats below it.
    max_points: random (seeded) subset of a point cloud / splat set larger than this.
    density kg/m^3 when the file gives no mass.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise SceneError(path, "<file>", "an existing geometry file", "no such file")
    ext = Path(path).suffix.lower()
    if ext == ".ply":
        h = read_ply_header(path)
        v = h.element("vertex")
        gs_only = {"opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"}
        if is_gs_ply(h) or (v is not None and gs_only & set(v.names)):
            # some splat attributes but not all: a broken 3DGS file, not a point cloud
            # (read_gs_ply names the missing attributes)
            return load_gaussians_file(path, min_opacity=min_opacity, density=density, max_points=max_points,
                                       seed=seed)
        face = h.element("face")
        if face is not None and face.count > 0:
            return load_mesh_file(path, n_samples=n_samples, seed=seed, density=density,
                                  surface_fraction=surface_fraction)
        return load_points_file(path, density=density, max_points=max_points, seed=seed)
    if ext in POINT_EXTS:
        return load_points_file(path, density=density, max_points=max_points, seed=seed)
    if ext in MESH_EXTS:
        return load_mesh_file(path, n_samples=n_samples, seed=seed, density=density,
                              surface_fraction=surface_fraction)
    raise SceneError(path, "<extension>", "one of " + " ".join(GEOMETRY_EXTS + OBS_EXTS), ext or "none")
