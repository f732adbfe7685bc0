"""``gdgen simulate model.pt [--scene NAME_OR_FILE] [--gravity gx gy gz]
[--force fx fy fz --on MASK.npy|part:ID|all] [--frames N] [--out DIR] [--export ply,obj,glb,gs]``.

Loads a model written by ``gdgen fit`` and the scene it was fitted to (``--scene``, default
the model's scene name; :func:`gdgen.sim.prepare.prepare_simulation`), calibrates the global stiffness
scale and damping on the scene's observed window (unless ``--stiffness-scale`` is given or
the scene has none; when that search had to fall back to a more robust solver, the
simulation uses the settings it names, :func:`gdgen.method.calibrated_solver_config`),
simulates from the rest state under the given gravity (m/s^2) and total force (N, split
equally over the ``--on`` points) and writes the outputs of
:func:`gdgen.sim.outputs.write_outputs` to ``--out``. ``--export`` also writes the sequence in
formats standard viewers open (:mod:`scenes.export`) under ``OUT/exports/``: the mesh vertices
follow the fitted eigenmodes, the splats the model's deformation gradient at their centres.
"""
from __future__ import annotations

import time
from pathlib import Path


def _force_mask(spec: str, scene):
    import numpy as np

    n = scene.n_points
    if spec == "all":
        return np.ones(n, bool)
    if spec.startswith("part:"):
        if scene.part is None:
            raise ValueError(f"--on {spec}: scene '{scene.name}' has no part ids (rest/part)")
        pid = int(spec.split(":", 1)[1])
        mask = np.asarray(scene.part) == pid
        if not mask.any():
            raise ValueError(f"--on {spec}: no point has part id {pid} (ids: {sorted(set(np.asarray(scene.part).tolist()))})")
        return mask
    p = Path(spec)
    if not p.exists():
        raise FileNotFoundError(f"--on {spec}: expected MASK.npy, part:ID or all")
    mask = np.load(p)
    if mask.shape != (n,):
        raise ValueError(f"{spec}: mask: expected shape ({n},), got {mask.shape}")
    return mask.astype(bool)


def _check_args(args) -> None:
    """Reject nonsense numbers up front (one-line ValueError naming the option)."""
    import numpy as np

    for opt, v in (("--gravity", args.gravity), ("--force", args.force)):
        if v is not None and not np.isfinite(np.asarray(v, float)).all():
            raise ValueError(f"{opt}: expected 3 finite numbers, got {' '.join(map(str, v))}")
    if args.frames is not None and args.frames < 1:
        raise ValueError(f"--frames: expected a positive frame count, got {args.frames}")
    if args.stiffness_scale is not None and not (np.isfinite(args.stiffness_scale) and args.stiffness_scale > 0):
        raise ValueError(f"--stiffness-scale: expected a finite number > 0, got {args.stiffness_scale}")
    if args.damping is not None and not (np.isfinite(args.damping) and args.damping >= 0):
        raise ValueError(f"--damping: expected a finite number >= 0 (s), got {args.damping}")


def run(args) -> int:
    import numpy as np

    from gdgen.method import solver_overrides
    from gdgen.sim.prepare import prepare_simulation
    from gdgen.sim.outputs import write_outputs

    _check_args(args)
    formats = None
    if args.export:
        from scenes.export import parse_formats

        formats = parse_formats(args.export)  # an unknown name fails before the model is loaded
    t0 = time.perf_counter()
    sim = prepare_simulation(args.model, args.scene, preset=args.preset, stiffness_scale=args.stiffness_scale,
                             damping=args.damping)
    scene, res, solver, cal = sim.scene, sim.fit, sim.solver, sim.cal
    if formats:
        from scenes.export import check_formats

        check_formats(formats, scene)  # a format the scene cannot provide fails before simulating
    gravity = np.asarray(args.gravity if args.gravity is not None else scene.gravity, float)
    forces = None if args.force is None else sim.forces(args.force, _force_mask(args.on or "all", scene))
    n_frames = args.frames or (scene.novel.n_frames if scene.novel is not None else 60)
    Zs, _ = solver.rollout(n_frames, gravity, forces, progress=True)
    out = Path(args.out or f"{scene.name}_sim")
    written = write_outputs(out, scene, solver, Zs, fit=res, gravity=gravity, snapshot=not args.no_snapshot)
    if formats:
        written.update(_export(out, formats, scene, solver, Zs, written))
    summary = {"scene": scene.name, "frames": n_frames, "gravity": gravity.tolist(),
               "force": None if args.force is None else list(args.force), "on": args.on,
               "stiffness_scale": cal["stiffness_scale"], "damping_s": cal["damping"],
               "calibration_fallback": cal.get("fallback"), "solver_overrides": solver_overrides(cal),
               "newton": solver.newton_summary(), "time_s": time.perf_counter() - t0, "outputs": written}
    from gdcore.io import write_json_atomic

    write_json_atomic(out / "summary.json", summary, indent=1)
    for k, v in written.items():
        print(f"  {k}: {v}")
    nw = summary["newton"]
    print(f"simulated {n_frames} frames in {summary['time_s']:.1f} s; Newton iterations/step "
          f"{nw.get('newton_iter_mean', 0):.2f} (max {nw.get('newton_iter_max', 0)}), "
          f"converged {100 * nw.get('converged_fraction', 1):.0f} %; wrote {out}")
    return 0


def _export(out: Path, formats, scene, solver, Zs, written: dict) -> dict:
    """``--export``: the rollout in ``formats`` under ``out/exports``; {"export_<fmt>": summary}."""
    import numpy as np

    from gdgen.sim.outputs import deformation_gradients
    from scenes.export import export_scene_sequence

    pts = np.load(written["points"])
    mesh = written.get("mesh")
    vertices = np.load(mesh) if isinstance(mesh, str) and mesh.endswith(".npy") else None
    gradients = None
    if "gs" in formats:  # the splat centres are the model's rest points (same order)
        m = solver.model
        gradients = deformation_gradients(Zs, m.rest_points, m.w, m.grad_w, solver.system.enrichment)
    paths = export_scene_sequence(out / "exports", formats, scene, pts, vertices=vertices, gradients=gradients)
    return {f"export_{f}": str(p[0]) if len(p) == 1 else f"{len(p)} files in {p[0].parent}" for f, p in paths.items()}


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="simulate a fitted model under new gravity / forces")
    p.add_argument("model", help="model .pt written by `gdgen fit`")
    p.add_argument("--scene", help="registry scene name or observation .h5 (default: the model's scene)")
    p.add_argument("--gravity", type=float, nargs=3, metavar=("GX", "GY", "GZ"), help="m/s^2 (default: scene gravity)")
    p.add_argument("--force", type=float, nargs=3, metavar=("FX", "FY", "FZ"), help="total force, N")
    p.add_argument("--on", help="points the force acts on: MASK.npy, part:ID or all (default all)")
    p.add_argument("--frames", type=int, help="frames to simulate (default: novel segment length or 60)")
    p.add_argument("--out", help="output directory (default <scene>_sim)")
    p.add_argument("--stiffness-scale", type=float, help="skip calibration, use this global stiffness scale")
    p.add_argument("--damping", type=float, help="strain-rate (Kelvin-Voigt) damping gamma, s (overrides calibration)")
    p.add_argument("--preset", default="default", choices=["default", "quick"])
    p.add_argument("--no-snapshot", action="store_true", help="skip the Open3D snapshot")
    p.add_argument("--export", metavar="FORMATS",
                   help="also write OUT/exports/ in a comma-separated subset of ply (points per frame), obj (mesh per "
                        "frame), glb (one animated glTF), gs (3DGS PLY per frame, splat inputs)")
    p.set_defaults(func=run)
