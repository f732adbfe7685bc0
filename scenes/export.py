"""Exports of simulated sequences in formats standard viewers open.

:func:`export_sequence` writes a trajectory of the simulation sample points (and, where the
input has them, its surface mesh and its 3D Gaussian splats) under one folder:

=======  ==========================================  =================================================
format   files                                        contents
=======  ==========================================  =================================================
``ply``  ``ply/<prefix>_<t:05d>.ply``                 point cloud per frame: binary float32 x y z (m)
``obj``  ``obj/<prefix>_<t:05d>.obj``                 surface mesh per frame: ``v`` x y z (m), ``f`` 1-based
``glb``  ``<prefix>.glb``                             one glTF 2.0 binary: the frame-0 mesh (or point
                                                      cloud) with one morph target per later frame and
                                                      an animation of the morph weights (linear in time,
                                                      frame t at t*dt s), under a root node that turns the
                                                      project's z-up into glTF's y-up
``gs``   ``gs/<prefix>_<t:05d>.ply``                  INRIA 3DGS PLY per frame (:mod:`scenes.gaussians`)
=======  ==========================================  =================================================

Splats follow the local deformation: centre x' from the trajectory, covariance
Sigma' = F Sigma F^T with F the deformation gradient at the splat (given, or that of the
weighted least-squares affine fit of its k nearest sample points,
:meth:`scenes.mesh_skinning.MeshSkinning.gradients`), rotation and scales re-derived from F R S by SVD
(:func:`scenes.gaussians.transform_gaussians`); opacity and SH coefficients are copied.

The GLB's animation is plain glTF 2.0 morph-target animation: the Khronos glTF validator
(2.0.0-dev.3.10) reports no error or warning on these files, and three.js's GLTFLoader with an
AnimationMixer (0.187) plays them (influence t-1 is 1 at t*dt, linear in between). trimesh
reads the frame-0 geometry back and ignores the morph targets. Every file is written
atomically (:func:`gdcore.io.atomic_path`).
"""
from __future__ import annotations

import json
import os
import struct
from pathlib import Path

import numpy as np

from gdcore.io import atomic_path
from scenes.gaussians import transform_gaussians, write_gs_ply
from scenes.mesh_skinning import MeshSkinning
from scenes.scene import Gaussians

FORMATS = ("ply", "obj", "glb", "gs")

#: neighbours of the local least-squares fits (:class:`scenes.mesh_skinning.MeshSkinning`)
DEFAULT_K = 12

#: frame spacing of the GLB animation when no dt is given (s)
DEFAULT_DT = 1.0 / 30.0


def parse_formats(text: str) -> tuple[str, ...]:
    """``"ply,obj"`` -> ``("ply", "obj")`` (order kept, duplicates dropped); an unknown or empty
    name is a one-line ``ValueError`` naming ``--export`` and the allowed values."""
    names = [t.strip().lower() for t in str(text).split(",")]
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise ValueError(f"--export {text}: expected a comma-separated subset of {','.join(FORMATS)}, "
                         f"got {', '.join(repr(b) for b in bad) or 'nothing'}")
    return tuple(dict.fromkeys(names))


# ---------------------------------------------------------------------------- writers
def _atomic_write(path: Path, data: bytes) -> None:
    tmp, commit = atomic_path(str(path))
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        commit()
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def point_ply_bytes(points: np.ndarray) -> bytes:
    """A binary little-endian PLY of one point cloud (N,3) m (float32 x y z)."""
    p = np.ascontiguousarray(np.asarray(points, "<f4"))
    head = (f"ply\nformat binary_little_endian 1.0\ncomment gdgen export (m, z up)\nelement vertex {len(p)}\n"
            "property float x\nproperty float y\nproperty float z\nend_header\n")
    return head.encode("ascii") + p.tobytes()


def obj_text(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Wavefront OBJ of one mesh: vertices (V,3) m written at float32 precision (``%.9g``
    round-trips a float32), faces (F,3) 0-based -> 1-based ``f`` lines."""
    v = np.asarray(vertices, np.float32).astype(float)
    f = np.asarray(faces, np.int64) + 1
    lines = ["# gdgen export (m, z up)"]
    lines += [f"v {a:.9g} {b:.9g} {c:.9g}" for a, b, c in v]
    lines += [f"f {a} {b} {c}" for a, b, c in f]
    return "\n".join(lines) + "\n"


#: unit quaternion (x, y, z, w) of -90 deg about x: z-up (project) -> y-up (glTF)
_Z_UP_TO_Y_UP = [-np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]


def glb_bytes(frames: np.ndarray, faces: np.ndarray | None, dt: float) -> bytes:
    """glTF 2.0 binary of an animated mesh (faces (F,3)) or point cloud (faces None).

    frames (T,V,3) m. Frame 0 is the base geometry; frame t >= 1 is morph target t-1
    (displacement frames[t] - frames[0]); the animation sets weight t-1 to 1 at time t*dt s
    (all weights 0 at time 0), linear in between, so playback interpolates positions linearly.
    """
    fr = np.asarray(frames, np.float32)
    T, V = fr.shape[:2]
    blob = bytearray()
    views, accessors = [], []

    def add(arr: np.ndarray, component: int, type_: str, target: int | None = None, minmax: bool = False) -> int:
        while len(blob) % 4:
            blob.append(0)
        data = np.ascontiguousarray(arr).tobytes()
        view = {"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        blob.extend(data)
        acc = {"bufferView": len(views) - 1, "componentType": component, "count": int(len(arr)), "type": type_}
        if minmax:
            a = np.asarray(arr, float).reshape(len(arr), -1)
            acc["min"], acc["max"] = a.min(0).tolist(), a.max(0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    FLOAT, UINT = 5126, 5125
    prim: dict = {"attributes": {"POSITION": add(fr[0], FLOAT, "VEC3", 34962, True)}}
    if faces is not None:
        prim["indices"] = add(np.asarray(faces, "<u4").reshape(-1), UINT, "SCALAR", 34963)
        prim["mode"] = 4  # triangles
    else:
        prim["mode"] = 0  # points
    n_targets = T - 1
    if n_targets:
        prim["targets"] = [{"POSITION": add(fr[t] - fr[0], FLOAT, "VEC3", 34962, True)} for t in range(1, T)]
    mesh = {"name": "gdgen_sequence", "primitives": [prim]}
    gltf: dict = {
        "asset": {"version": "2.0", "generator": "gdgen scenes.export"},
        "scene": 0, "scenes": [{"nodes": [0]}],
        "nodes": [{"name": "z_up", "rotation": _Z_UP_TO_Y_UP, "children": [1]}, {"name": "sequence", "mesh": 0}],
        "meshes": [mesh],
    }
    if n_targets:
        mesh["weights"] = [0.0] * n_targets
        times = (np.arange(T) * float(dt)).astype(np.float32)
        w = np.zeros((T, n_targets), np.float32)
        w[np.arange(1, T), np.arange(n_targets)] = 1.0
        t_acc = add(times, FLOAT, "SCALAR", None, True)
        w_acc = add(w.reshape(-1), FLOAT, "SCALAR")
        gltf["animations"] = [{"name": "simulation",
                               "samplers": [{"input": t_acc, "output": w_acc, "interpolation": "LINEAR"}],
                               "channels": [{"sampler": 0, "target": {"node": 1, "path": "weights"}}]}]
    while len(blob) % 4:
        blob.append(0)
    gltf["buffers"] = [{"byteLength": len(blob)}]
    gltf["bufferViews"] = views
    gltf["accessors"] = accessors
    js = json.dumps(gltf, separators=(",", ":")).encode("utf-8")
    js += b" " * (-len(js) % 4)
    total = 12 + 8 + len(js) + 8 + len(blob)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(blob), 0x004E4942) + bytes(blob))


# ---------------------------------------------------------------------------- export
def _check(name: str, arr, shape: tuple, kind: str = "f") -> np.ndarray:
    a = np.asarray(arr)
    want = "(" + ",".join("*" if s is None else str(s) for s in shape) + ")"
    if a.ndim != len(shape) or any(s is not None and d != s for d, s in zip(a.shape, shape)):
        raise ValueError(f"export: {name}: expected shape {want}, got {a.shape}")
    if kind == "f":
        a = a.astype(float)
        if not np.isfinite(a).all():
            raise ValueError(f"export: {name}: expected finite values (m), got {int((~np.isfinite(a)).sum())} NaN/inf")
    elif a.dtype.kind not in "iu":
        raise ValueError(f"export: {name}: expected integer vertex indices, got dtype {a.dtype}")
    return a


def export_sequence(out_dir: str | os.PathLike, formats, points: np.ndarray, *, faces: np.ndarray | None = None,
                    vertices: np.ndarray | None = None, gaussians: Gaussians | None = None,
                    rest_points: np.ndarray | None = None, dt: float | None = None, prefix: str = "frame",
                    gradients: np.ndarray | None = None, parts: np.ndarray | None = None,
                    k: int = DEFAULT_K) -> dict[str, list[Path]]:
    """Write a simulated sequence in each of ``formats`` (a subset of :data:`FORMATS`, or a
    string for :func:`parse_formats`) under ``out_dir``; returns {format: written paths}.

    points (T,N,3) m: the sample points per frame. vertices (T,V,3) m and faces (F,3) int: the
    surface mesh per frame (``obj``; ``glb`` writes the mesh when given, else the points).
    gaussians: the rest-pose splats (``gs``) with rest_points (N,3) m, the rest positions of
    ``points``; splat centres equal to the rest points (the project's splat scenes) move with
    ``points``, others with the affine skinning of :class:`scenes.mesh_skinning.MeshSkinning`. gradients (T,G,3,3): the deformation
    gradient at each splat if known (else fitted from the k nearest points; ``parts`` (N,) int,
    the sample points' part ids, keeps the fit of a splat centred on a sample point within its
    part). dt (s): frame
    spacing of the GLB animation (default 1/30 s).

    Every format is checked against the input before anything is written: a format the input
    cannot provide is a one-line ``ValueError`` naming ``--export`` and what it needs.
    """
    fmts = parse_formats(formats) if isinstance(formats, str) else tuple(formats)
    for f in fmts:
        if f not in FORMATS:
            raise ValueError(f"--export {f}: expected one of {','.join(FORMATS)}")
    pts = _check("points", points, (None, None, 3))
    T, N = pts.shape[:2]
    if T < 1 or N < 1:
        raise ValueError(f"export: points: expected at least one frame of at least one point, got shape {pts.shape}")
    has_mesh = faces is not None and vertices is not None
    if "obj" in fmts and not has_mesh:
        raise ValueError("--export obj: expected a surface mesh (vertices (T,V,3) and faces (F,3)); "
                         "this input has none (a point cloud or splats: use ply, glb or gs)")
    if has_mesh:
        verts = _check("vertices", vertices, (T, None, 3))
        fc = _check("faces", faces, (None, 3), "i")
        if len(fc) == 0 or fc.min() < 0 or fc.max() >= verts.shape[1]:
            raise ValueError(f"export: faces: expected vertex indices in [0,{verts.shape[1]}) and at least one face")
    if "gs" in fmts:
        if gaussians is None or rest_points is None:
            raise ValueError("--export gs: expected 3D Gaussian splats (a 3DGS .ply input) with their rest points; "
                             "this input has none (use ply, or obj/glb for a mesh)")
        X = _check("rest_points", rest_points, (N, 3))
        G = len(np.asarray(gaussians.centres))
        if gradients is not None:
            gradients = _check("gradients", gradients, (T, G, 3, 3))
    if dt is not None and not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"export: dt: expected a time step > 0 s, got {dt}")

    out = Path(out_dir)
    written: dict[str, list[Path]] = {}
    for f in fmts:
        if f == "ply":
            paths = [out / "ply" / f"{prefix}_{t:05d}.ply" for t in range(T)]
            for t, p in enumerate(paths):
                _atomic_write(p, point_ply_bytes(pts[t]))
        elif f == "obj":
            paths = [out / "obj" / f"{prefix}_{t:05d}.obj" for t in range(T)]
            for t, p in enumerate(paths):
                _atomic_write(p, obj_text(verts[t], fc).encode("ascii"))
        elif f == "glb":
            paths = [out / f"{prefix}.glb"]
            data = glb_bytes(verts, fc, dt or DEFAULT_DT) if has_mesh else glb_bytes(pts, None, dt or DEFAULT_DT)
            _atomic_write(paths[0], data)
        else:  # gs
            centres = np.asarray(gaussians.centres, float)
            same = centres.shape == X.shape and np.abs(centres - X).max() <= 1e-6 * max(1.0, np.abs(X).max())
            part_kw = {"point_part": parts, "vertex_part": parts} if (same and parts is not None) else {}
            skin = None if (same and gradients is not None) else MeshSkinning.fit(X, centres, k=k, **part_kw)
            pos = pts if same else skin.deform(pts)
            F = gradients if gradients is not None else skin.gradients(pts)
            paths = [out / "gs" / f"{prefix}_{t:05d}.ply" for t in range(T)]
            for t, p in enumerate(paths):
                write_gs_ply(p, transform_gaussians(gaussians, pos[t], F[t]))
        written[f] = paths
    return written


def check_formats(formats, scene) -> tuple[str, ...]:
    """The formats (a string for :func:`parse_formats` or names) ``scene`` can be exported in;
    a format its representation cannot provide (``obj`` without a mesh, ``gs`` without splats)
    is a one-line ``ValueError`` naming ``--export``, the scene and what the format needs."""
    fmts = parse_formats(formats) if isinstance(formats, str) else parse_formats(",".join(formats))
    what = f"scene '{scene.name}' ({scene.representation})"
    if "obj" in fmts and scene.mesh is None:
        raise ValueError(f"--export obj: expected a scene with a surface mesh; {what} has none "
                         "(use ply or glb for points, gs for splats)")
    if "gs" in fmts and scene.gaussians is None:
        raise ValueError(f"--export gs: expected a scene of 3D Gaussian splats (a 3DGS .ply input); {what} has none "
                         "(use ply, or obj/glb for a mesh)")
    return fmts


def export_scene_sequence(out_dir: str | os.PathLike, formats, scene, points: np.ndarray, *,
                          vertices: np.ndarray | None = None, gradients: np.ndarray | None = None,
                          prefix: str = "frame", k: int = DEFAULT_K) -> dict[str, list[Path]]:
    """:func:`export_sequence` of a trajectory ``points`` (T,N,3) m of ``scene``'s sample points,
    with what the scene has: its mesh faces, its splats (rest points = ``scene.rest_points``),
    dt = ``scene.dt``. ``vertices`` (T,V,3) m: the mesh vertices per frame if known; otherwise
    they follow the sample points (:class:`scenes.mesh_skinning.MeshSkinning`, affine; within
    each part where the scene has part ids for both, so a hinge does not blend two bodies).
    ``gradients`` (T,G,3,3): the deformation gradient at each splat if known."""
    fmts = check_formats(formats, scene)
    faces = None
    if scene.mesh is not None and ({"obj", "glb"} & set(fmts)):
        faces = np.asarray(scene.mesh.faces)
        if vertices is None:
            part_kw = ({"point_part": scene.part, "vertex_part": scene.mesh.part}
                       if scene.part is not None and scene.mesh.part is not None else {})
            vertices = MeshSkinning.fit(scene.rest_points, scene.mesh.vertices, k=k, **part_kw).deform(points)
    else:
        vertices = None
    return export_sequence(out_dir, fmts, points, faces=faces, vertices=vertices, gaussians=scene.gaussians,
                           rest_points=scene.rest_points, dt=scene.dt, prefix=prefix, gradients=gradients,
                           parts=scene.part, k=k)
