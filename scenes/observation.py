"""Observation HDF5: the interchange format (documented in docs/observation_format.md).

Units SI, z up. Layout (``?`` = optional)::

    attrs: dt (s), gravity (3,) m/s^2, has_floor?, floor_z?, floor_friction?, scene?, kind?,
           description?, total_mass? (kg), representation? ('points'|'mesh'|'gaussians');
           any other attribute is kept in Scene.attrs and otherwise ignored
    rest/points (N,3)   rest/mass? (N,) kg   rest/normals? (N,3)   rest/part? (N,) int
    rest/volume? (N,) m^3 (this project's extension)
    fixed? (N,) bool
    observed/points (T,N,3)  | observed/frames/<t> (M_t,3) dataset or group with 'points'
    observed/time? (T,) s
    future/points? (T2,N,3)  future/time? (T2,) s
    novel/points? (T3,N,3), attrs novel/gravity (3,), novel/force (3,) N, novel/force_desc?
    novel/force_mask? (N,) bool
    mesh/vertices? (V,3)  mesh/faces? (F,3)  mesh/observed_vertices? (T,V,3)  mesh/part? (V,)

When ``rest/mass`` is absent, mass = 1000 kg/m^3 (water) x the per-point volume estimated
from the point spacing (:func:`scenes.scene.estimate_point_volume`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from gdcore.io import atomic_path
from scenes.errors import SceneError
from scenes.scene import DEFAULT_DENSITY, Floor, MeshData, Scene, Segment, estimate_point_volume, validate_points

_KNOWN_ATTRS = {
    "dt", "gravity", "has_floor", "floor_z", "floor_friction", "scene", "kind",
    "description", "total_mass", "representation",
}


def _attr_str(v) -> str:
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.ndarray) and v.dtype.kind in "SO":
        return " ".join(x.decode() if isinstance(x, bytes) else str(x) for x in v.ravel())
    return str(v)


def _finite_array(path, name, value, shape, dtype_kind="f") -> np.ndarray:
    """Check shape (None = any size) and finiteness; return float64/int/bool array."""
    arr = np.asarray(value)
    want = "(" + ",".join("*" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and a != s for a, s in zip(arr.shape, shape)):
        raise SceneError(path, name, f"shape {want}", f"shape {arr.shape}")
    if dtype_kind == "f":
        if arr.dtype.kind not in "fiu":
            raise SceneError(path, name, "a numeric array", f"dtype {arr.dtype}")
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            raise SceneError(path, name, "finite values", f"{int((~np.isfinite(arr)).sum())} NaN/inf")
    elif dtype_kind == "b":
        if arr.dtype.kind not in "biu":
            raise SceneError(path, name, "a boolean mask", f"dtype {arr.dtype}")
        arr = arr.astype(bool)
    elif dtype_kind == "i":
        if arr.dtype.kind not in "iu":
            raise SceneError(path, name, "an integer array", f"dtype {arr.dtype}")
        arr = arr.astype(np.int64)
    return arr


def _scalar(path, name, value) -> float:
    try:
        return float(np.asarray(value, dtype=float).reshape(-1)[0])
    except (TypeError, ValueError, IndexError):
        raise SceneError(path, name, "a number", repr(value)[:40]) from None


def _vec3(path, name, value) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise SceneError(path, name, "3 numbers", repr(value)[:40]) from None
    return _finite_array(path, name, arr, (3,))


def _dataset(path, f, key):
    """f[key][()] for a dataset; a group or link under that name is a clear error."""
    import h5py

    obj = f[key]
    if not isinstance(obj, h5py.Dataset):
        raise SceneError(path, key, "a dataset", type(obj).__name__)
    return obj[()]


def validate_rest_points(path, pts: np.ndarray, name="rest/points") -> None:
    """Reject point sets no method can simulate: <2 points, all identical, exact duplicates,
    collinear (a coplanar thin shell is accepted); see :func:`scenes.scene.validate_points`."""
    if len(pts) < 2:
        raise SceneError(path, name, "at least 2 points", f"{len(pts)}")
    extent = pts.max(0) - pts.min(0)
    if not (extent > 0).any():
        raise SceneError(path, name, "points that are not all identical")
    validate_points(path, pts, name)  # the geometry loaders' rules: no exact duplicates, not collinear


def _read_segment(f, path, key, n, default_gravity, dt, t0=0.0) -> Segment | None:
    if key not in f:
        return None
    g = f[key]
    gravity = _vec3(path, f"{key}.attrs['gravity']", g.attrs["gravity"]) if "gravity" in g.attrs else default_gravity
    points = frames = None
    if "points" in g:
        points = _finite_array(path, f"{key}/points", _dataset(path, g, "points"), (None, n, 3))
        T = points.shape[0]
    elif "frames" in g:
        fr = g["frames"]
        keys = sorted(fr.keys(), key=lambda s: int(s) if s.isdigit() else s)
        frames = []
        for k in keys:
            item = fr[k]
            data = item["points"][()] if hasattr(item, "keys") else item[()]
            frames.append(_finite_array(path, f"{key}/frames/{k}", data, (None, 3)))
        T = len(frames)
    else:
        raise SceneError(path, key, f"a dataset '{key}/points' (T,N,3) or a group '{key}/frames'")
    if T == 0:
        raise SceneError(path, f"{key}/points", "at least one frame", "0 frames")
    if "time" in g:
        time = _finite_array(path, f"{key}/time", _dataset(path, g, "time"), (T,))
    else:
        time = t0 + dt * np.arange(T)
    force = _vec3(path, f"{key}.attrs['force']", g.attrs["force"]) if "force" in g.attrs else None
    mask = _finite_array(path, f"{key}/force_mask", _dataset(path, g, "force_mask"), (n,), "b") if "force_mask" in g else None
    if force is not None and mask is None:
        mask = np.ones(n, bool)  # a total force with no mask is spread over every point
    desc = _attr_str(g.attrs.get("force_desc", g.attrs.get("description", "")))
    return Segment(time=time, gravity=default_gravity if gravity is None else gravity, points=points,
                   frames=frames, force=force, force_mask=mask, description=desc)


def read_observation(path: str | os.PathLike, representation: str | None = None) -> Scene:
    """Read an observation HDF5 file into a :class:`Scene` (validated)."""
    import h5py

    path = str(path)
    if not os.path.exists(path):
        raise SceneError(path, "<file>", "an existing observation file (.h5/.hdf5)", "no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SceneError(path, "<file>", "a readable HDF5 file", f"{e.__class__.__name__}: {e}") from None
    with f:
        for a in ("dt", "gravity"):
            if a not in f.attrs:
                raise SceneError(path, f"attrs['{a}']", "a root attribute" + (" (s)" if a == "dt" else " (3,) m/s^2"), "missing")
        dt = _scalar(path, "attrs['dt']", f.attrs["dt"])
        if not np.isfinite(dt) or dt <= 0:
            raise SceneError(path, "attrs['dt']", "a finite time step > 0 s", f"{dt}")
        gravity = _vec3(path, "attrs['gravity']", f.attrs["gravity"])
        if "rest/points" not in f:
            raise SceneError(path, "rest/points", "a dataset (N,3) m", "missing")
        pts = _finite_array(path, "rest/points", _dataset(path, f, "rest/points"), (None, 3))
        validate_rest_points(path, pts)
        n = len(pts)
        opt = lambda k, shape, kind="f": _finite_array(path, k, _dataset(path, f, k), shape, kind) if k in f else None  # noqa: E731
        volume = opt("rest/volume", (n,))
        mass = opt("rest/mass", (n,))
        if mass is not None and (mass <= 0).any():
            raise SceneError(path, "rest/mass", "positive masses (kg)", f"min {mass.min()}")
        if volume is None:
            volume = estimate_point_volume(pts)
        if mass is None:
            mass = DEFAULT_DENSITY * volume
        fixed = opt("fixed", (n,), "b")
        if fixed is None:
            fixed = np.zeros(n, bool)
        floor = None
        if bool(np.asarray(f.attrs.get("has_floor", False))):
            fz = _scalar(path, "attrs['floor_z']", f.attrs.get("floor_z", 0.0))
            mu = _scalar(path, "attrs['floor_friction']", f.attrs.get("floor_friction", 0.5))
            if not (np.isfinite(fz) and np.isfinite(mu) and mu >= 0):
                raise SceneError(path, "attrs['floor_z'/'floor_friction']", "finite floor height (m) and friction >= 0")
            floor = Floor(z=fz, friction=mu)
        observed = _read_segment(f, path, "observed", n, gravity, dt)
        future = None
        if "future" in f:
            t0 = observed.time[-1] + dt if observed is not None else 0.0
            future = _read_segment(f, path, "future", n, gravity, dt, t0)
        novel = _read_segment(f, path, "novel", n, gravity, dt)
        mesh = None
        if "mesh/vertices" in f and "mesh/faces" in f:
            verts = _finite_array(path, "mesh/vertices", _dataset(path, f, "mesh/vertices"), (None, 3))
            faces = _finite_array(path, "mesh/faces", _dataset(path, f, "mesh/faces"), (None, 3), "i")
            if len(faces) == 0:
                raise SceneError(path, "mesh/faces", "at least one face (F,3)", "0 faces")
            if faces.min() < 0 or faces.max() >= len(verts):
                raise SceneError(path, "mesh/faces", f"vertex indices in [0,{len(verts)})", f"range [{faces.min()},{faces.max()}]")
            ov = opt("mesh/observed_vertices", (None, len(verts), 3))
            mp = opt("mesh/part", (len(verts),), "i")
            mesh = MeshData(verts, faces, ov, mp)
        attrs = {k: f.attrs[k] for k in f.attrs.keys() if k not in _KNOWN_ATTRS}
        rep = representation or _attr_str(f.attrs.get("representation", "mesh" if mesh is not None else "points"))
        if rep not in ("points", "mesh", "gaussians"):
            raise SceneError(path, "attrs['representation']", "'points', 'mesh' or 'gaussians'", rep)
        scene = Scene(
            name=_attr_str(f.attrs.get("scene", Path(path).stem)),
            representation=rep,
            rest_points=pts,
            volume=volume,
            mass=mass,
            fixed=fixed,
            gravity=gravity,
            dt=dt,
            floor=floor,
            observed=observed,
            future=future,
            novel=novel,
            normals=opt("rest/normals", (n, 3)),
            part=opt("rest/part", (n,), "i"),
            mesh=mesh,
            kind=_attr_str(f.attrs.get("kind", "")),
            description=_attr_str(f.attrs.get("description", "")),
            attrs=attrs,
            source=path,
        )
    return scene


def _write_segment(f, key: str, seg: Segment, compression) -> None:
    g = f.create_group(key)
    if seg.points is not None:
        g.create_dataset("points", data=np.asarray(seg.points, np.float32), compression=compression)
    else:
        fr = g.create_group("frames")
        for t, pts in enumerate(seg.frames):
            fr.create_group(f"{t:05d}").create_dataset("points", data=np.asarray(pts, np.float32))
    g.create_dataset("time", data=np.asarray(seg.time, np.float64))
    g.attrs["gravity"] = np.asarray(seg.gravity, float)
    if seg.force is not None:
        g.attrs["force"] = np.asarray(seg.force, float)
        g.create_dataset("force_mask", data=np.asarray(seg.force_mask, bool))
    if seg.description:
        g.attrs["force_desc"] = seg.description


def write_observation(path: str | os.PathLike, scene: Scene, *, segments: dict[str, Segment] | None = None,
                      compression: str | None = "gzip") -> None:
    """Write ``scene`` (or the given ``segments`` on its rest state) atomically."""
    import h5py

    tmp, commit = atomic_path(path)
    try:
        with h5py.File(tmp, "w") as f:
            f.attrs["dt"] = float(scene.dt)
            f.attrs["gravity"] = np.asarray(scene.gravity, float)
            f.attrs["scene"] = scene.name
            f.attrs["representation"] = scene.representation
            f.attrs["units"] = "meters, seconds, kilograms, newtons; z up"
            f.attrs["total_mass"] = scene.total_mass
            if scene.kind:
                f.attrs["kind"] = scene.kind
            if scene.description:
                f.attrs["description"] = scene.description
            f.attrs["has_floor"] = scene.floor is not None
            if scene.floor is not None:
                f.attrs["floor_z"] = scene.floor.z
                f.attrs["floor_friction"] = scene.floor.friction
            for k, v in scene.attrs.items():
                if k not in f.attrs:
                    try:
                        f.attrs[k] = v
                    except TypeError:
                        f.attrs[k] = str(v)
            f.create_dataset("rest/points", data=np.asarray(scene.rest_points, np.float32))
            f.create_dataset("rest/mass", data=np.asarray(scene.mass, np.float64)).attrs["units"] = "kg"
            f.create_dataset("rest/volume", data=np.asarray(scene.volume, np.float64)).attrs["units"] = "m^3"
            if scene.normals is not None:
                f.create_dataset("rest/normals", data=np.asarray(scene.normals, np.float32))
            if scene.part is not None:
                f.create_dataset("rest/part", data=np.asarray(scene.part, np.int32))
            f.create_dataset("fixed", data=np.asarray(scene.fixed, bool))
            segs = scene.segments() if segments is None else segments
            for key, seg in segs.items():
                _write_segment(f, key, seg, compression)
            if scene.mesh is not None:
                f.create_dataset("mesh/vertices", data=np.asarray(scene.mesh.vertices, np.float32))
                f.create_dataset("mesh/faces", data=np.asarray(scene.mesh.faces, np.int32))
                if scene.mesh.observed_vertices is not None and segments is None:
                    f.create_dataset("mesh/observed_vertices", data=np.asarray(scene.mesh.observed_vertices, np.float32),
                                     compression=compression)
                if scene.mesh.part is not None:
                    f.create_dataset("mesh/part", data=np.asarray(scene.mesh.part, np.int32))
        commit()
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
