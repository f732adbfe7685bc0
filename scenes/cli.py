"""``gdgen validate FILE [FILE...]``: load each file and print a one-paragraph summary.

Exit 0 when every file loads; otherwise print ``error: FILE: FIELD: expected ...`` for each
bad file and exit 2 (tracebacks only with ``gdgen --debug``).
"""
from __future__ import annotations

import sys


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


def register(subparsers) -> None:
    p = subparsers.add_parser("validate", help="load observation/geometry files and print a summary",
                              description=__doc__.split("\n\n")[0])
    p.add_argument("files", nargs="+", metavar="FILE",
                   help=".h5/.hdf5 observation file, geometry file (.ply .npz .npy .xyz .obj .stl .glb) or built-in scene name")
    p.add_argument("--n-samples", type=int, default=1500, help="sample points for meshes (default 1500)")
    p.add_argument("--min-opacity", type=float, default=None, help="drop 3DGS splats below this opacity")
    p.set_defaults(func=cmd_validate)
