#!/usr/bin/env python
"""The paper's appendix ablations as commands.

  python scripts/ablate.py handles       # kinematic-fit Chamfer vs J in {2,3,5,8,10} (rope, cabinet, multi_object)
  python scripts/ablate.py material-net  # reconstruction Chamfer (physics rollout) with material-net inputs
                                         # none / no_w / no_g / no_Wprev / full (torus, cabinet)

``handles`` reproduces the appendix handle table: the Chamfer of the eigenmode fit with free
per-frame handles (not a simulation error). ``material-net`` reproduces the architecture table:
the full GDGen method (fit, calibrate, simulate from rest) with the material field's inputs
switched off, scored on the observed window. Results: runs/ablate/<name>.{json,md}.
"""
import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

HANDLES = (2, 3, 5, 8, 10)
MATERIAL_INPUTS = ("none", "no_w", "no_g", "no_Wprev", "full")


def ablate_handles(scenes, seed, preset, out: Path) -> str:
    from scenes.resolve import load_scene
    from gdgen.fit import fit_gdgen

    rows = {}
    for name in scenes:
        scene = load_scene(name)
        rows[name] = {}
        for J in HANDLES:
            t0 = time.perf_counter()
            res = fit_gdgen(scene, {"preset": preset, "n_handles": J}, seed=seed, progress=False)
            rows[name][J] = {**res.kinematic_fit, "fit_time_s": time.perf_counter() - t0}
            print(f"{name} J={J}: kinematic-fit Chamfer {res.kinematic_fit['chamfer']:.3g} "
                  f"({rows[name][J]['fit_time_s']:.1f} s)", flush=True)
    md = ["Kinematic-fit Chamfer (free per-frame handles, / bbox diag) vs number of learned handles J", "",
          "| scene | " + " | ".join(f"J={J}" for J in HANDLES) + " |", "|---|" + "---|" * len(HANDLES)]
    for name, r in rows.items():
        md.append(f"| {name} | " + " | ".join(f"{r[J]['chamfer']:.3g}" for J in HANDLES) + " |")
    (out / "handles.json").write_text(json.dumps(rows, indent=2))
    return "\n".join(md) + "\n"


def ablate_material(scenes, seed, preset, out: Path, force: bool) -> str:
    from gdcore.comparison import run_method
    from scenes.resolve import load_scene

    rows = {}
    for name in scenes:
        scene = load_scene(name)
        rows[name] = {}
        for mi in MATERIAL_INPUTS:
            rec = run_method(scene, name, "gdgen", out / name, seed=seed, arch="cpu", preset=preset,
                             overrides={"fit": {"material_inputs": mi}}, force=force, tag=f"gdgen@{mi}")
            seg = rec.get("segments", {}).get("observed", {})
            rows[name][mi] = seg.get("chamfer") if seg.get("status") == "ok" else None
            print(f"{name} {mi}: {rows[name][mi]}", flush=True)
    label = {"none": "No w, g, W_prev", "no_w": "No w", "no_g": "No g", "no_Wprev": "No W_prev", "full": "Full"}
    md = ["Reconstruction Chamfer (physics rollout of the observed window, / bbox diag) by material-net inputs", "",
          "| inputs | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
    for mi in MATERIAL_INPUTS:
        md.append(f"| {label[mi]} | " + " | ".join("-" if rows[s][mi] is None else f"{rows[s][mi]:.4f}" for s in scenes) + " |")
    (out / "material_net.json").write_text(json.dumps(rows, indent=2))
    return "\n".join(md) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("which", choices=["handles", "material-net"])
    p.add_argument("--scenes", default=None, help="comma-separated scenes (default: the paper's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="tiny budgets (smoke test)")
    p.add_argument("--force", action="store_true")
    p.add_argument("--out", default="runs/ablate")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    preset = "quick" if a.quick else "default"
    if a.which == "handles":
        scenes = (a.scenes or "rope,cabinet,multi_object").split(",")
        md = ablate_handles(scenes, a.seed, preset, out)
        (out / "handles.md").write_text(md)
    else:
        scenes = (a.scenes or "torus,cabinet").split(",")
        md = ablate_material(scenes, a.seed, preset, out, a.force)
        (out / "material_net.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
