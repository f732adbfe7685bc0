"""``gdgen fit SCENE [--out model.pt] [--handles J] [--steps N] [--seed S] [--preset quick]``.

SCENE is anything :func:`scenes.resolve.load_scene` takes: a registry name, an observation
.h5 file or a geometry file (rest shape only: geometry-only eigenmodes). Writes the model (torch.save,
see :mod:`gdgen.fit.model_io`) and a loss-curve PNG next to it (``<out stem>_losses.png``).
"""
from __future__ import annotations

from pathlib import Path


def plot_losses(losses: dict, path) -> None:
    """Loss curves (log y) of every recorded term, written atomically as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from gdcore.io import atomic_path

    fig, ax = plt.subplots(figsize=(7, 4))
    for k, v in losses.items():
        v = np.abs(np.asarray(v, float))
        if np.isfinite(v).any():
            ax.plot(v, label=k, lw=0.8)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss term")
    ax.legend(fontsize=7)
    fig.tight_layout()
    tmp, commit = atomic_path(path)
    fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    commit()


def run(args) -> int:
    from gdgen.fit import FitConfig, fit_gdgen, save_model
    from scenes.resolve import load_scene

    scene = load_scene(args.scene)
    ov = {}
    if args.handles is not None:
        ov["n_handles"] = args.handles
    if args.steps is not None:
        # --steps N: N total steps split 2:1 between stage 1 and stage 2
        ov["steps_stage1"] = (2 * args.steps) // 3
        ov["steps_stage2"] = args.steps - ov["steps_stage1"]
        ov["steps_notraj"] = args.steps
    if args.isotropic:
        ov["isotropic"] = True
    if args.no_joints:
        ov["joint_anchors"] = False
    if args.no_trajectory or scene.observed is None:
        ov["mode"] = "no_trajectory"
    cfg = FitConfig.preset(args.preset, **ov)
    res = fit_gdgen(scene, cfg, seed=args.seed, progress=True)
    out = Path(args.out or f"{scene.name}_gdgen.pt")
    save_model(out, res, scene)
    png = out.with_name(out.stem + "_losses.png")
    plot_losses(res.losses, png)
    kf = ", ".join(f"{k} {v:.4g}" for k, v in res.kinematic_fit.items()) or "n/a (no trajectory)"
    print(f"fitted {scene.name}: {res.info['fit_time_s']:.1f} s, kinematic fit {kf}; "
          f"E median {[f'{e:.3g}' for e in res.info.get('E_median_Pa', [res.E[:, 0].mean()])]} Pa")
    if res.info.get("joint"):
        ja = res.joint_anchors
        held = (f"its {len(ja['points'])} anchor points are pinned" if len(ja["points"])
                else "its part's motion off the slide is penalised")
        print(f"joint to the fixed body: {res.info['joint']}; {held} in simulation (--no-joints: off)")
    print(f"wrote {out} and {png}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("fit", help="fit GDGen (eigenmodes, handles, material field) to a scene")
    p.add_argument("scene", help="registry scene name, observation .h5 file or geometry file")
    p.add_argument("--out", help="model path (default <scene>_gdgen.pt)")
    p.add_argument("--handles", type=int, help="J, number of learned eigenmode handles")
    p.add_argument("--steps", type=int, help="total training steps (split 2:1 over the two stages)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--preset", default="default", choices=["default", "quick"])
    p.add_argument("--isotropic", action="store_true", help="isotropic material (no directional stiffness)")
    p.add_argument("--no-trajectory", action="store_true", help="geometry-only eigenmodes (Simplicits-like)")
    p.add_argument("--no-joints", action="store_true",
                   help="do not infer joint anchors from the observation (FitConfig.joint_anchors=False: the "
                        "paper's method; by default still non-fixed points on a line or at a point become a hinge "
                        "or ball joint pinned in simulation)")
    p.set_defaults(func=run)
