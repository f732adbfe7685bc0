"""The bad-input battery as data: each case writes one bad (or borderline) file.

A case is ``Case(id, kind, build, field, status)``: ``build(dir) -> path`` writes the file,
``field`` is a substring the one-line error must contain (the field it names), ``kind`` says
which entry points read that file type (``"obs"``: observation HDF5, read by every entry
point; ``"geom"``: geometry files, read by the loaders and ``gdgen validate``). ``status`` is
``"error"`` (must be rejected with a :class:`scenes.errors.SceneError`) or ``"accept"``
(valid input that must load, e.g. a coplanar thin shell).

Decisions (documented in docs/stability.md, "Input validation"):

- errors: missing file, unknown extension, truncated/corrupt files, missing required
  datasets/attributes, wrong shapes or dtypes, NaN/inf anywhere numeric, dt <= 0, fewer than
  2 points, all points identical, exact duplicate points, collinear points (a 3D affine /
  deformation-gradient fit is singular on a line), masks of the wrong length, meshes with no
  faces or only zero-area faces, splat files missing or with non-finite scales / rotations /
  opacities or zero quaternions;
- accepted: coplanar points (a thin shell or cloth: point and reduced methods handle it, the
  per-point volume comes from the point spacing) and open / zero-volume meshes (sampled on
  the surface only, ``kind = 'surface mesh'``).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable

import numpy as np

N = 64  # points of the base scene
T = 5  # observed frames


@dataclass
class Case:
    id: str
    kind: str  # "obs" | "geom"
    build: Callable[[str], str]
    field: str
    status: str = "error"  # "error" | "accept"


# ---------------------------------------------------------------------------- base files
def base_points(seed: int = 0) -> np.ndarray:
    """(N,3) m: a jittered 4x4x4 lattice in a 0.1 m box 1 m above the origin (distinct, 3D)."""
    rng = np.random.default_rng(seed)
    g = np.stack(np.meshgrid(*[np.arange(4)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.033
    return g + rng.uniform(-0.003, 0.003, g.shape) + [0.0, 0.0, 1.0]


def base_scene(points: np.ndarray | None = None):
    """A valid free-fall scene: observed T frames, future 3, novel with a force on half the points."""
    from scenes.scene import Segment, make_scene

    pts = base_points() if points is None else points
    n = len(pts)
    dt, g = 1 / 30, np.array([0.0, 0.0, -9.81])
    t = np.arange(T) * dt
    fall = pts[None] + 0.5 * g * t[:, None, None] ** 2
    t2 = (T + np.arange(3)) * dt
    fut = pts[None] + 0.5 * g * t2[:, None, None] ** 2
    mask = np.arange(n) < n // 2
    return make_scene("bad_base", "points", pts, dt=dt,
                      observed=Segment(time=t, gravity=g, points=fall),
                      future=Segment(time=t2, gravity=g, points=fut),
                      novel=Segment(time=t, gravity=g, points=fall, force=np.array([1.0, 0, 0]), force_mask=mask))


def write_base_h5(path: str, points: np.ndarray | None = None) -> str:
    from scenes.observation import write_observation

    write_observation(path, base_scene(points))
    return path


def _h5_edit(name: str, edit: Callable) -> Callable[[str], str]:
    """Case builder: write the base observation, then ``edit(h5py.File)`` it in place."""
    def build(d: str) -> str:
        import h5py

        p = write_base_h5(os.path.join(d, name + ".h5"))
        with h5py.File(p, "r+") as f:
            edit(f)
        return p
    return build


def _replace(key, value):
    def edit(f):
        del f[key]
        f.create_dataset(key, data=value)
    return edit


def _setattr(key, value, group=None):
    def edit(f):
        (f if group is None else f[group]).attrs[key] = value
    return edit


def _delete(key, attr=False):
    def edit(f):
        if attr:
            del f.attrs[key]
        else:
            del f[key]
    return edit


def _points_h5(name: str, pts: np.ndarray) -> Callable[[str], str]:
    """An observation whose rest points (and hence every frame) are ``pts``; written raw
    with h5py so that inputs the Scene constructor would refuse can still be written."""
    def build(d: str) -> str:
        import h5py

        p = os.path.join(d, name + ".h5")
        with h5py.File(p, "w") as f:
            f.attrs["dt"] = 1 / 30
            f.attrs["gravity"] = [0.0, 0.0, -9.81]
            f.create_dataset("rest/points", data=np.asarray(pts, float).reshape(-1, 3))
            f.create_dataset("observed/points", data=np.repeat(np.asarray(pts, float).reshape(1, -1, 3), 3, 0))
        return p
    return build


def _raw(name: str, data: bytes) -> Callable[[str], str]:
    def build(d: str) -> str:
        p = os.path.join(d, name)
        with open(p, "wb") as f:
            f.write(data)
        return p
    return build


def _truncated_h5(d: str) -> str:
    p = write_base_h5(os.path.join(d, "truncated.h5"))
    size = os.path.getsize(p)
    with open(p, "r+b") as f:
        f.truncate(size // 2)
    return p


def _missing(d: str) -> str:
    return os.path.join(d, "does_not_exist.h5")


# ---------------------------------------------------------------------------- geometry files
def _npy(name: str, arr) -> Callable[[str], str]:
    def build(d: str) -> str:
        p = os.path.join(d, name + ".npy")
        np.save(p, arr)
        return p
    return build


def _ply_points(name: str, pts: np.ndarray, truncate: bool = False) -> Callable[[str], str]:
    def build(d: str) -> str:
        p = os.path.join(d, name + ".ply")
        pts32 = np.asarray(pts, "<f4")
        hdr = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts32)}\n" \
              "property float x\nproperty float y\nproperty float z\nend_header\n"
        body = pts32.tobytes()
        with open(p, "wb") as f:
            f.write(hdr.encode() + (body[: len(body) // 2] if truncate else body))
        return p
    return build


def _gs_ply(name: str, edit=None, drop=None) -> Callable[[str], str]:
    """A 3DGS PLY of the base points; ``edit(arr)`` mutates the structured array, ``drop``
    removes properties (e.g. the scales) from the file."""
    def build(d: str) -> str:
        pts = base_points()
        cols = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                "rot_0", "rot_1", "rot_2", "rot_3"]
        cols = [c for c in cols if c not in (drop or [])]
        arr = np.zeros(len(pts), dtype=[(c, "<f4") for c in cols])
        for i, c in enumerate("xyz"):
            arr[c] = pts[:, i]
        for c in cols:
            if c.startswith("scale_"):
                arr[c] = np.log(0.005)
        if "rot_0" in cols:
            arr["rot_0"] = 1.0
        if "opacity" in cols:
            arr["opacity"] = 2.0
        if edit is not None:
            edit(arr)
        hdr = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(arr)}\n" + \
              "".join(f"property float {c}\n" for c in cols) + "end_header\n"
        p = os.path.join(d, name + ".ply")
        with open(p, "wb") as f:
            f.write(hdr.encode() + arr.tobytes())
        return p
    return build


def _set_first(col, value):
    def edit(arr):
        arr[col][0] = value
    return edit


def _zero_quat(arr):
    for c in ("rot_0", "rot_1", "rot_2", "rot_3"):
        arr[c][3] = 0.0


def _obj(name: str, text: str) -> Callable[[str], str]:
    return _raw(name + ".obj", text.encode())


_CUBE_V = "".join(f"v {x} {y} {z}\n" for x in (0, 1) for y in (0, 1) for z in (0, 1))
_TRI = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n"  # open flat square (no volume)
_DEGENERATE = "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n"  # one zero-area face


def cases() -> list[Case]:
    pts = base_points()
    line = np.stack([np.linspace(0, 1, N), np.zeros(N), np.zeros(N)], 1)
    plane = np.concatenate([base_points()[:, :2], np.zeros((N, 1))], 1)
    dup = pts.copy()
    dup[1] = dup[0]
    nan_pts = pts.copy()
    nan_pts[3, 1] = np.nan
    return [
        # --- files
        Case("missing_file", "obs", _missing, "no such file"),
        Case("wrong_extension", "obs", _raw("scene.txt", b"0 0 0\n1 1 1\n"), "<extension>"),
        Case("corrupt_h5", "obs", _raw("corrupt.h5", b"\x89HDF\r\n\x1a\n" + os.urandom(512)), "<file>"),
        Case("truncated_h5", "obs", _truncated_h5, "<file>"),
        Case("empty_h5", "obs", _raw("empty.h5", b""), "<file>"),
        # --- missing datasets / attributes
        Case("missing_rest_points", "obs", _h5_edit("no_rest", _delete("rest/points")), "rest/points"),
        Case("missing_dt", "obs", _h5_edit("no_dt", _delete("dt", attr=True)), "dt"),
        Case("missing_gravity", "obs", _h5_edit("no_gravity", _delete("gravity", attr=True)), "gravity"),
        Case("observed_no_points", "obs", _h5_edit("obs_empty", _delete("observed/points")), "observed"),
        # --- shapes and dtypes
        Case("observed_NxN3", "obs", _h5_edit("obs_n3", _replace("observed/points", pts)), "observed/points"),
        Case("observed_N_mismatch", "obs",
             _h5_edit("obs_nmis", _replace("observed/points", np.zeros((T, N + 1, 3)))), "observed/points"),
        Case("rest_points_N2", "obs", _h5_edit("rest_n2", _replace("rest/points", pts[:, :2])), "rest/points"),
        Case("rest_points_strings", "obs",
             _h5_edit("rest_str", _replace("rest/points", np.full((N, 3), b"x", dtype="S1"))), "rest/points"),
        Case("mass_wrong_length", "obs", _h5_edit("mass_len", _replace("rest/mass", np.ones(N - 1))), "rest/mass"),
        Case("mass_negative", "obs", _h5_edit("mass_neg", _replace("rest/mass", -np.ones(N))), "rest/mass"),
        Case("time_wrong_length", "obs", _h5_edit("time_len", _replace("observed/time", np.arange(T + 2.0))),
             "observed/time"),
        Case("gravity_wrong_shape", "obs", _h5_edit("grav2", _setattr("gravity", [0.0, -9.81])), "gravity"),
        # --- masks
        Case("force_mask_wrong_length", "obs",
             _h5_edit("mask_len", _replace("novel/force_mask", np.ones(N + 3, bool))), "novel/force_mask"),
        Case("fixed_wrong_length", "obs", _h5_edit("fixed_len", _replace("fixed", np.zeros(N - 1, bool))), "fixed"),
        Case("fixed_float_mask", "obs", _h5_edit("fixed_str", _replace("fixed", np.full(N, b"y", "S1"))), "fixed"),
        # --- non-finite values
        Case("rest_nan", "obs", _h5_edit("rest_nan", _replace("rest/points", nan_pts)), "rest/points"),
        Case("observed_inf", "obs", _h5_edit("obs_inf", lambda f: _obs_inf(f)), "observed/points"),
        Case("dt_nan", "obs", _h5_edit("dt_nan", _setattr("dt", np.nan)), "dt"),
        Case("dt_inf", "obs", _h5_edit("dt_inf", _setattr("dt", np.inf)), "dt"),
        Case("dt_zero", "obs", _h5_edit("dt_zero", _setattr("dt", 0.0)), "dt"),
        Case("dt_negative", "obs", _h5_edit("dt_neg", _setattr("dt", -0.01)), "dt"),
        Case("gravity_nan", "obs", _h5_edit("g_nan", _setattr("gravity", [0.0, np.nan, -9.81])), "gravity"),
        Case("novel_gravity_inf", "obs", _h5_edit("ng_inf", _setattr("gravity", [0, 0, np.inf], "novel")), "gravity"),
        Case("novel_force_nan", "obs", _h5_edit("nf_nan", _setattr("force", [np.nan, 0, 0], "novel")), "force"),
        Case("floor_z_nan", "obs", _h5_edit("floor_nan", lambda f: _floor_nan(f)), "floor"),
        # --- degenerate point sets
        Case("zero_points", "obs", _points_h5("zero_pts", np.zeros((0, 3))), "rest/points"),
        Case("one_point", "obs", _points_h5("one_pt", np.zeros((1, 3))), "rest/points"),
        Case("identical_points", "obs", _points_h5("ident", np.ones((N, 3))), "rest/points"),
        Case("duplicate_points", "obs", _points_h5("dup", dup), "rest/points"),
        Case("collinear_points", "obs", _points_h5("line", line), "rest/points"),
        Case("coplanar_points", "obs", _points_h5("plane", plane), "", status="accept"),
        # --- geometry: point clouds
        Case("npy_wrong_shape", "geom", _npy("pts_n2", pts[:, :2]), "points"),
        Case("npy_strings", "geom", _npy("pts_str", np.full((N, 3), "a")), "points"),
        Case("npy_corrupt", "geom", _raw("garbage.npy", b"\x93NUMPY garbage"), "<file>"),
        Case("npy_nan", "geom", _npy("pts_nan", nan_pts), "points"),
        Case("npy_one_point", "geom", _npy("pts_one", pts[:1]), "points"),
        Case("npy_identical", "geom", _npy("pts_ident", np.ones((N, 3))), "points"),
        Case("npy_duplicates", "geom", _npy("pts_dup", dup), "points"),
        Case("npy_collinear", "geom", _npy("pts_line", line), "points"),
        Case("npy_coplanar", "geom", _npy("pts_plane", plane), "", status="accept"),
        Case("npz_missing_key", "geom", lambda d: _npz(d, "nokey", pos=pts), "points"),
        Case("npz_mass_wrong_length", "geom", lambda d: _npz(d, "mass_len", points=pts, mass=np.ones(N - 2)), "mass"),
        Case("xyz_bad_text", "geom", _raw("bad.xyz", b"1 2 3\n4 five 6\n"), "points"),
        Case("xyz_ragged", "geom", _raw("ragged.xyz", b"1 2 3\n4 5\n"), "points"),
        Case("ply_truncated", "geom", _ply_points("trunc", pts, truncate=True), "vertex"),
        Case("ply_bad_header", "geom", _raw("bad.ply", b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n"),
             "header"),
        Case("ply_nan", "geom", _ply_points("ply_nan", nan_pts), "x"),
        # --- geometry: meshes
        Case("obj_garbage", "geom", _raw("garbage.obj", os.urandom(256)), "mesh"),
        Case("obj_no_faces", "geom", _obj("nofaces", _CUBE_V), "mesh"),
        Case("obj_degenerate_faces", "geom", _obj("degenerate", _DEGENERATE), "mesh.faces"),
        Case("obj_no_volume", "geom", _obj("flat", _TRI), "", status="accept"),
        Case("stl_truncated", "geom", _raw("trunc.stl", b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0"),
             "mesh"),
        # --- geometry: 3DGS splats
        Case("gs_missing_scales", "geom", _gs_ply("gs_noscale", drop=["scale_0", "scale_1", "scale_2"]), "vertex"),
        Case("gs_missing_opacity", "geom", _gs_ply("gs_noopac", drop=["opacity"]), "vertex"),
        Case("gs_nan_scale", "geom", _gs_ply("gs_nanscale", _set_first("scale_1", np.nan)), "scale"),
        Case("gs_huge_scale", "geom", _gs_ply("gs_bigscale", _set_first("scale_0", 1e4)), "scale"),
        Case("gs_inf_rotation", "geom", _gs_ply("gs_infrot", _set_first("rot_2", np.inf)), "rot"),
        Case("gs_zero_quaternion", "geom", _gs_ply("gs_zeroq", _zero_quat), "rot"),
        Case("gs_nan_opacity", "geom", _gs_ply("gs_nanop", _set_first("opacity", np.nan)), "opacity"),
    ]


def _obs_inf(f):
    a = f["observed/points"][()]
    a[2, 5, 0] = np.inf
    del f["observed/points"]
    f.create_dataset("observed/points", data=a)


def _floor_nan(f):
    f.attrs["has_floor"] = True
    f.attrs["floor_z"] = np.nan


def _npz(d, name, **arrays):
    p = os.path.join(d, name + ".npz")
    np.savez(p, **arrays)
    return p


CASES = cases()
ERROR_CASES = [c for c in CASES if c.status == "error"]
OBS_ERROR_CASES = [c for c in ERROR_CASES if c.kind == "obs"]
ACCEPT_CASES = [c for c in CASES if c.status == "accept"]
