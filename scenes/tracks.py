"""Observations from tracked points: a geometry file plus a trajectory array of tracked 3D points
(the output of a 3D point tracker) -> an observation file (:mod:`scenes.observation`).

Inputs (every failure is one line naming the file, the field and what was expected,
:class:`scenes.errors.SceneError`):

- the geometry (any file :func:`scenes.loaders.load_geometry` reads). Its *trackable points*
  are the mesh vertices of a mesh, the points of a point cloud, the splat centres of a 3DGS PLY;
- the tracks: a ``.npy`` array (T,N,3) m, or a ``.npz`` with the array under ``tracks`` (or
  another key) and optionally ``visibility`` (T,N) bool (False: the tracker lost the point in
  that frame; its coordinates may be NaN), ``index`` (N,) int (which trackable points were
  tracked; default: all of them, in order), ``fixed`` (N,) bool (points attached to the world)
  and a scalar ``dt`` (s);
- dt (s) between frames, unless the ``.npz`` gives one.

The tracked points become the scene's sample points (frame 0 of the tracks is the rest state:
it must lie on them). When every point is visible in every frame the observed segment is
tracked, ``observed/points`` (T,N,3); otherwise it is written untracked (``observed/frames``:
the visible points of each frame, no correspondence), the only form of partial observation
the format has, or, on request, tracked with the hidden positions interpolated in time. A
mesh is kept whole (outputs deform all its vertices); splats outside ``index`` are dropped (a
splat scene's sample points are its splat centres). The total mass is the geometry's
(``density`` x its volume, or the file's masses), shared over the tracked points in proportion
to their spacing volumes; a mesh that is not watertight has no volume, its points get
``density`` x their spacing volume.
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenes.errors import SceneError
from scenes.gaussians import transform_gaussians
from scenes.loaders import load_geometry
from scenes.scene import DEFAULT_DENSITY, MeshData, Scene, Segment, estimate_point_volume, make_scene, validate_points

#: a rest bounding-box diagonal above this (m) suggests the file is in millimetres
MM_HINT_DIAGONAL = 20.0
#: frame 0 farther than this fraction of the diagonal from the rest points: a warning; 0.5: an error
FRAME0_WARN, FRAME0_ERROR = 0.01, 0.5


@dataclass
class Tracks:
    """A tracker's output: points (T,N,3) m (NaN allowed where not visible), visibility (T,N)
    bool, index (N,) int into the geometry's trackable points or None (all), fixed (N,) bool
    or None, dt (s) or None."""

    points: np.ndarray
    visibility: np.ndarray
    index: np.ndarray | None = None
    fixed: np.ndarray | None = None
    dt: float | None = None


def read_tracks(path: str | os.PathLike, *, key: str = "tracks", visibility_key: str = "visibility",
                index_key: str = "index", fixed_key: str = "fixed") -> Tracks:
    """Read a ``.npy`` (T,N,3) or ``.npz`` tracks file (module docstring); checks shapes and that
    every visible coordinate is finite."""
    path = str(path)
    if not os.path.isfile(path):
        raise SceneError(path, "<file>", "an existing tracks file (.npy or .npz)", "no such file")
    ext = Path(path).suffix.lower()
    extra: dict[str, np.ndarray] = {}
    try:
        if ext == ".npy":
            arr = np.load(path, allow_pickle=False)
            key = "<array>"
        elif ext == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if key not in z.files:
                    raise SceneError(path, key, f"an array '{key}' (T,N,3) m of tracked points (--tracks-key)",
                                     f"keys {z.files}")
                arr = z[key]
                for k in (visibility_key, index_key, fixed_key, "dt"):
                    if k and k in z.files:
                        extra[k] = z[k]
        else:
            raise SceneError(path, "<extension>", "a tracks array .npy (T,N,3) or .npz", ext or "none")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        if isinstance(e, SceneError):
            raise
        raise SceneError(path, "<file>", f"a readable {ext} file", f"{type(e).__name__}: {e}") from None
    if arr.dtype.kind not in "fiu" or arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] < 1 or arr.shape[1] < 2:
        raise SceneError(path, key, "a numeric array (T,N,3) m with T >= 1 frames of N >= 2 points",
                         f"shape {arr.shape} dtype {arr.dtype}")
    pts = arr.astype(np.float64)
    T, N = pts.shape[:2]
    vis = np.ones((T, N), bool)
    if visibility_key in extra:
        v = extra[visibility_key]
        if v.shape != (T, N) or v.dtype.kind not in "biu":
            raise SceneError(path, visibility_key, f"a boolean mask ({T},{N}) (frames, points)",
                             f"shape {v.shape} dtype {v.dtype}")
        vis = v.astype(bool)
    bad = vis & ~np.isfinite(pts).all(2)
    if bad.any():
        t, n = map(int, np.argwhere(bad)[0])
        raise SceneError(path, key, f"finite positions (m) wherever '{visibility_key}' is true",
                         f"{int(bad.sum())} visible NaN/inf points, the first at frame {t} point {n}")
    index = fixed = None
    if index_key in extra:
        ix = extra[index_key]
        if ix.shape != (N,) or ix.dtype.kind not in "iu":
            raise SceneError(path, index_key, f"an integer array ({N},) of geometry point indices",
                             f"shape {ix.shape} dtype {ix.dtype}")
        index = ix.astype(np.int64)
        if len(np.unique(index)) < N:
            raise SceneError(path, index_key, "distinct geometry point indices", f"{N - len(np.unique(index))} repeated")
    if fixed_key in extra:
        fx = extra[fixed_key]
        if fx.shape != (N,) or fx.dtype.kind not in "biu":
            raise SceneError(path, fixed_key, f"a boolean mask ({N},) of points attached to the world",
                             f"shape {fx.shape} dtype {fx.dtype}")
        fixed = fx.astype(bool)
    dt = None
    if "dt" in extra:
        d = np.asarray(extra["dt"])
        if d.size != 1 or d.dtype.kind not in "fiu":
            raise SceneError(path, "dt", "a scalar time step (s)", f"shape {d.shape} dtype {d.dtype}")
        dt = float(d.reshape(-1)[0])
    return Tracks(points=pts, visibility=vis, index=index, fixed=fixed, dt=dt)


def trackable_points(geo: Scene) -> np.ndarray:
    """The points a tracker's output refers to (N,3) m: mesh vertices, cloud points or splat centres."""
    if geo.representation == "mesh" and geo.mesh is not None:
        return np.asarray(geo.mesh.vertices, float)
    return np.asarray(geo.rest_points, float)


def scene_from_tracks(geometry: str | os.PathLike, tracks: str | os.PathLike | Tracks, *, dt: float | None = None,
                      gravity=(0.0, 0.0, -9.81), scale: float = 1.0, density: float = DEFAULT_DENSITY,
                      name: str | None = None, hidden_points: str = "untracked", warn=None, **keys) -> Scene:
    """The observation Scene of ``geometry`` (a file path) tracked by ``tracks`` (a file path for
    :func:`read_tracks`, which takes ``keys``, or a :class:`Tracks`), ``dt`` s between frames
    (default: the tracks file's ``dt``), ``gravity`` m/s^2 during the recording. ``scale``
    multiplies geometry and tracks coordinates (0.001 for files in millimetres). Hidden points
    (``visibility`` false): ``hidden_points="untracked"`` writes the visible points of each frame
    without correspondence, ``"interpolate"`` keeps the tracked segment with each hidden position
    interpolated linearly in time (:func:`interpolate_hidden`). ``warn(msg)``
    receives the one-line warnings (a size that suggests millimetres, a frame 0 off the rest
    points, hidden points written untracked)."""
    warn = warn or (lambda msg: None)
    gpath = str(geometry)
    tpath = str(tracks) if not isinstance(tracks, Tracks) else "<tracks>"
    tr = tracks if isinstance(tracks, Tracks) else read_tracks(tracks, **keys)
    if dt is None:
        dt = tr.dt
    if dt is None:
        raise SceneError(tpath, "dt", "the time between frames: --dt SECONDS or a scalar 'dt' in the .npz", "neither")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"--dt: expected a finite time step > 0 s, got {dt}")
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"--scale: expected a finite factor > 0 (0.001 for millimetres), got {scale}")
    geo = load_geometry(gpath, n_samples=2, density=density)  # mesh samples are not used: tracks refer to vertices
    cand = trackable_points(geo) * scale
    what = {"mesh": "mesh vertices", "points": "points", "gaussians": "splats"}[geo.representation]
    T, N = tr.points.shape[:2]
    if tr.index is None:
        if N != len(cand):
            raise SceneError(tpath, keys.get("key", "tracks"),
                             f"{len(cand)} tracked points, one per {what[:-1]} of {Path(gpath).name} "
                             f"(or an index array '{keys.get('index_key', 'index')}' in the .npz naming which were tracked)",
                             f"{N} points")
        idx = np.arange(N)
    else:
        idx = tr.index
        if idx.min() < 0 or idx.max() >= len(cand):
            raise SceneError(tpath, keys.get("index_key", "index"), f"indices of {what} in [0,{len(cand)})",
                             f"range [{idx.min()},{idx.max()}]")
    rest = cand[idx]
    validate_points(gpath, rest, f"{what} (the tracked points)")  # distinct, not collinear: before anything is written
    pts = tr.points * scale
    diag = float(np.linalg.norm(rest.max(0) - rest.min(0)))
    if diag > MM_HINT_DIAGONAL:
        warn(f"{gpath}: bounding-box diagonal {diag:.4g} m: coordinates are read as metres; if the files are in "
             "millimetres pass --scale 0.001")
    vis0 = tr.visibility[0]
    if vis0.any():
        dev = float(np.linalg.norm(pts[0][vis0] - rest[vis0], axis=1).max())
        if dev > FRAME0_ERROR * diag:
            raise SceneError(tpath, f"{keys.get('key', 'tracks')}[0]",
                             f"frame 0 on the rest {what} of {Path(gpath).name} (same units and coordinate frame)",
                             f"a point {dev:.4g} m away, {dev / diag:.3g} x the bounding-box diagonal")
        if dev > FRAME0_WARN * diag:
            warn(f"{tpath}: frame 0 is up to {dev:.4g} m ({100 * dev / diag:.2g} % of the diagonal) from the rest "
                 f"{what}; frame 0 of an observation is the rest state")
    time = np.arange(T) * float(dt)
    g = np.asarray(gravity, float)
    if tr.visibility.all():
        seg = Segment(time=time, gravity=g, points=pts)
    else:
        vkey = keys.get("visibility_key", "visibility")
        hidden = int((~tr.visibility).sum())
        if hidden_points == "interpolate":
            never = np.flatnonzero(~tr.visibility.any(0))
            if len(never):
                raise SceneError(tpath, vkey, "every point visible in at least one frame to interpolate it",
                                 f"point {int(never[0])} is never visible ({len(never)} such points)")
            warn(f"{tpath}: {hidden} of {T * N} point-frames are hidden: filled by linear interpolation in time "
                 "between the visible frames (held at the ends)")
            seg = Segment(time=time, gravity=g, points=interpolate_hidden(pts, tr.visibility))
        elif hidden_points == "untracked":
            empty = np.flatnonzero(~tr.visibility.any(1))
            if len(empty):
                raise SceneError(tpath, vkey, "at least one visible point in every frame", f"none in frame {int(empty[0])}")
            warn(f"{tpath}: {hidden} of {T * N} point-frames are hidden: the observed frames are written untracked "
                 "(the visible points of each frame, without correspondence; --hidden interpolate keeps it)")
            seg = Segment(time=time, gravity=g, frames=[pts[t][tr.visibility[t]] for t in range(T)])
        else:
            raise ValueError(f"--hidden: expected untracked or interpolate, got {hidden_points!r}")
    volume, mass = _share_mass(geo, rest, idx, len(cand), scale, density)
    mesh = gaussians = None
    if geo.mesh is not None:
        mesh = MeshData(np.asarray(geo.mesh.vertices, float) * scale, np.asarray(geo.mesh.faces),
                        observed_vertices=pts if (tr.index is None and tr.visibility.all()) else None)
    if geo.gaussians is not None:
        s = geo.gaussians
        if len(idx) < len(cand):
            warn(f"{gpath}: {len(cand) - len(idx)} splats were not tracked and are left out of the scene")
        gaussians = s.select(idx)
        if scale != 1.0:  # a uniform scaling: F = scale I
            gaussians = transform_gaussians(gaussians, gaussians.centres * scale, scale * np.eye(3))
    sc = make_scene(name or Path(tpath).stem, geo.representation, rest, mass=mass, volume=volume, fixed=tr.fixed,
                    gravity=g, dt=float(dt), observed=seg, mesh=mesh, gaussians=gaussians,
                    kind=f"tracked {geo.kind or geo.representation}".strip(),
                    description=f"{Path(gpath).name} tracked by {Path(tpath).name}: {T} frames of {N} points, "
                                f"dt {float(dt):.6g} s", source=tpath)
    return sc


def interpolate_hidden(points: np.ndarray, visibility: np.ndarray) -> np.ndarray:
    """points (T,N,3) with each hidden entry (``visibility`` (T,N) false) replaced by linear
    interpolation in time between the point's visible frames, held constant before the first
    and after the last; every point must be visible at least once."""
    out = np.array(points, float)
    t = np.arange(len(out))
    for n in np.flatnonzero(~visibility.all(0)):
        v = visibility[:, n]
        for c in range(3):
            out[~v, n, c] = np.interp(t[~v], t[v], out[v, n, c])
    return out


def _share_mass(geo: Scene, rest: np.ndarray, idx: np.ndarray, n_all: int, scale: float,
                density: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-point volume (m^3) and mass (kg) of the tracked points ``rest``: the geometry's total
    volume and mass (coordinates multiplied by ``scale``: volumes by scale^3, and masses too
    where they came from ``density``, not from the file) shared in proportion to the point
    spacing volumes; a mesh that is not watertight has no volume: density x spacing volume."""
    derived = np.allclose(geo.mass, density * geo.volume, rtol=1e-9)
    m_factor = scale**3 if derived else 1.0
    if geo.representation != "mesh" and len(idx) == n_all:
        return geo.volume[idx] * scale**3, geo.mass[idx] * m_factor
    v = estimate_point_volume(rest)
    if geo.representation == "mesh" and not geo.attrs.get("watertight", False):
        return v, density * v
    share = v / v.sum()
    return share * float(geo.volume.sum()) * scale**3, share * geo.total_mass * m_factor


def write_tracked_observation(out: str | os.PathLike, scene: Scene) -> list[str]:
    """Write ``scene`` (from :func:`scene_from_tracks`) as ``out`` (.h5); a splat scene's splats go
    to ``<out stem>_splats.ply`` beside it, named by the ``gs_ply`` attribute. Atomic files;
    returns the paths written."""
    from scenes.gaussians import write_gs_ply
    from scenes.observation import write_observation

    out = Path(out)
    if out.suffix.lower() not in (".h5", ".hdf5"):
        raise SceneError(str(out), "<extension>", "an observation file name ending in .h5 or .hdf5", out.suffix or "none")
    written = []
    if scene.gaussians is not None:
        ply = out.with_name(out.stem + "_splats.ply")
        write_gs_ply(ply, scene.gaussians)
        scene.attrs["gs_ply"] = ply.name
        written.append(str(ply))
    write_observation(out, scene)
    written.insert(0, str(out))
    return written
