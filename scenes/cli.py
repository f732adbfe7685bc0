"""``gdgen validate FILE [FILE...]``: load each file and print a one-paragraph summary.
``gdgen import GEOMETRY TRACKS --dt SECONDS -o OUT.h5``: an observation file from a geometry
file and a tracker's trajectory array (:mod:`scenes.tracks`, docs/own_data.md).

Exit 0 when every file loads; otherwise print ``error: FILE: FIELD: expected ...`` for each
bad file and exit 2 (tracebacks only with ``gdgen --debug``).
"""
from __future__ import annotations

import sys
from pathlib import Path


def _vec(v) -> str:
    import numpy as np

    return "(" + ", ".join(f"{float(x):.4g}" for x in np.asarray(v).reshape(-1)) + ")"


def summarize(scene) -> str:
    """One paragraph describing a Scene (N, representation, segments, dt, gravity, floor,
    fixed count, mass, bbox)."""
    import numpy as np  # the CLI modules import nothing heavy at module level (``gdgen --help``)

    lo, hi = scene.rest_points.min(0), scene.rest_points.max(0)
    parts = [f"{scene.source or scene.name}: scene '{scene.name}'", f"representation {scene.representation}",
             f"N={scene.n_points} points"]
    segs = scene.segments()
    if segs:
        desc = []
        for k, s in segs.items():
            d = f"{k} T={s.n_frames} {'tracked' if s.tracked else 'untracked'}"
            if k == "novel":
                d += f" gravity={_vec(s.gravity)} m/s^2"
                if s.force is not None:
                    d += f" force={_vec(s.force)} N on {int(s.force_mask.sum())} points"
            desc.append(d)
        parts.append("segments: " + "; ".join(desc))
    else:
        parts.append("segments: none (rest geometry only)")
    parts.append(f"dt={scene.dt:.6g} s")
    parts.append(f"gravity={_vec(scene.gravity)} m/s^2")
    parts.append("floor: none" if scene.floor is None
                 else f"floor z={scene.floor.z:.4g} m friction={scene.floor.friction:.3g}")
    parts.append(f"fixed={int(np.count_nonzero(scene.fixed))}")
    parts.append(f"mass={scene.total_mass:.6g} kg")
    parts.append(f"bbox {_vec(lo)} .. {_vec(hi)} m (diagonal {scene.bbox_diag:.4g} m)")
    if scene.mesh is not None:
        parts.append(f"mesh V={len(scene.mesh.vertices)} F={len(scene.mesh.faces)}")
    if scene.gaussians is not None:
        parts.append(f"{len(scene.gaussians.centres)} splats")
    return ", ".join(parts) + "."


def cmd_validate(args) -> int:
    from scenes.errors import SceneError
    from scenes.resolve import load_scene

    rc = 0
    for path in args.files:
        try:
            sc = load_scene(path, n_samples=args.n_samples, min_opacity=args.min_opacity)
        except (SceneError, FileNotFoundError) as e:
            if getattr(args, "debug", False):
                raise
            print(f"error: {e}", file=sys.stderr)
            rc = 2
            continue
        except Exception as e:  # never a traceback for bad input unless --debug
            if getattr(args, "debug", False):
                raise
            print(f"error: {path}: <file>: expected a valid scene file (got {type(e).__name__}: {e})", file=sys.stderr)
            rc = 2
            continue
        print(summarize(sc))
    return rc


def cmd_import(args) -> int:
    """``gdgen import``: build, write and read back the observation; print its summary."""
    from scenes.resolve import load_scene
    from scenes.tracks import scene_from_tracks, write_tracked_observation

    def warn(msg: str) -> None:
        print(f"warning: {msg}", file=sys.stderr)

    keys = {"key": args.tracks_key, "visibility_key": args.visibility_key, "index_key": args.index_key,
            "fixed_key": args.fixed_key}
    scene = scene_from_tracks(args.geometry, args.tracks, dt=args.dt, gravity=args.gravity, scale=args.scale,
                              density=args.density, name=args.name or Path(args.out).stem, hidden_points=args.hidden, warn=warn, **keys)
    written = write_tracked_observation(args.out, scene)
    print(summarize(load_scene(args.out)))  # what `gdgen validate OUT` reads
    print("wrote " + ", ".join(written))
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("validate", help="load observation/geometry files and print a summary",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="FILE",
                   help=".h5/.hdf5 observation file, geometry file (.ply .npz .npy .xyz .obj .stl .glb) or built-in scene name")
    p.add_argument("--n-samples", type=int, default=1500, help="sample points for meshes (default 1500)")
    p.add_argument("--min-opacity", type=float, default=None, help="drop 3DGS splats below this opacity")
    p.set_defaults(func=cmd_validate)

    p = subparsers.add_parser("import", help="an observation file from a geometry file and tracked 3D points",
                              description="Build an observation file (docs/observation_format.md) from a geometry file "
                                          "and a tracker's trajectory array; docs/own_data.md walks through an example.")
    p.add_argument("geometry", metavar="GEOMETRY",
                   help="mesh (.obj .ply .stl .glb .off; tracks refer to its vertices), point cloud (.ply .npz .npy .xyz) "
                        "or 3DGS .ply (tracks refer to its splat centres)")
    p.add_argument("tracks", metavar="TRACKS", help=".npy (T,N,3) m or .npz with the keys below")
    p.add_argument("--dt", type=float, default=None, help="time between frames, s (default: the .npz's 'dt')")
    p.add_argument("-o", "--out", required=True, metavar="OUT.h5", help="observation file to write")
    p.add_argument("--tracks-key", default="tracks", help="the .npz key of the (T,N,3) positions (default tracks)")
    p.add_argument("--visibility-key", default="visibility",
                   help="the .npz key of a (T,N) visibility mask, used if present (default visibility)")
    p.add_argument("--index-key", default="index",
                   help="the .npz key of (N,) indices of the tracked geometry points, used if present (default index)")
    p.add_argument("--fixed-key", default="fixed",
                   help="the .npz key of an (N,) mask of points attached to the world, used if present (default fixed)")
    p.add_argument("--hidden", choices=["untracked", "interpolate"], default="untracked",
                   help="points hidden in some frames: write the observed frames untracked (the visible points, "
                        "no correspondence; default) or keep them tracked, hidden positions interpolated in time")
    p.add_argument("--gravity", type=float, nargs=3, default=(0.0, 0.0, -9.81), metavar=("GX", "GY", "GZ"),
                   help="gravity during the recording, m/s^2 (default 0 0 -9.81, z up)")
    p.add_argument("--scale", type=float, default=1.0,
                   help="multiply geometry and track coordinates by this (0.001 for millimetres; default 1)")
    p.add_argument("--density", type=float, default=1000.0, help="kg/m^3 when the geometry gives no mass (default 1000)")
    p.add_argument("--name", default=None, help="scene name (default: OUT's stem)")
    p.set_defaults(func=cmd_import)
