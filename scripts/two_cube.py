#!/usr/bin/env python
"""The appendix two-cube experiment: one geometry, three systems, gravity along x, y and z.

Two cubes touching at a corner. ``two_cube_articulated`` is observed rotating about the vertical
axis through the corner (a hinge), ``two_cube_discontinuum`` translating away (separate bodies),
``two_cube_soft`` has no observation (GDGen's no-trajectory mode, Simplicits-like). Each fitted
system is simulated from rest under gravity 9.81 m/s^2 along +x, +y and -z (a ``novel`` segment
with that gravity), and the top cube's motion is measured: its best-fit rotation angle (Kabsch,
degrees) and centroid displacement (m) at the last frame. The paper's claim, asserted in
tests/gdgen: the articulated system rotates under lateral gravity and barely moves under
vertical gravity; the discontinuum system moves along the force; the soft one deforms every way.

Writes runs/two_cube/two_cube.{json,md} and the snapshot figure runs/two_cube/two_cube.png.
"""
import argparse
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

SYSTEMS = ("articulated", "discontinuum", "soft")
GRAVITY = {"x": (9.81, 0.0, 0.0), "y": (0.0, 9.81, 0.0), "z": (0.0, 0.0, -9.81)}


def kabsch_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Rotation angle (deg) of the best rigid fit taking point set a (M,3) to b (M,3)."""
    ca, cb = a - a.mean(0), b - b.mean(0)
    U, _, Vt = np.linalg.svd(ca.T @ cb)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def top_cube(scene) -> np.ndarray:
    """Mask of the top cube: the moving part with the highest mean z (by rest/part)."""
    if scene.part is None:
        return scene.rest_points[:, 2] > np.median(scene.rest_points[:, 2])
    best, mz = None, -np.inf
    for p in np.unique(scene.part):
        m = scene.part == p
        if scene.fixed[m].all():
            continue
        z = scene.rest_points[m, 2].mean()
        if z > mz:
            best, mz = m, z
    return best


def with_gravity(scene, g, n_frames):
    from scenes.scene import Segment

    # no ground truth for these rollouts (nothing is scored): the rest shape stands in for it
    seg = Segment(time=np.arange(n_frames) * scene.dt, gravity=np.asarray(g, float),
                  points=np.repeat(scene.rest_points[None], n_frames, 0), description=f"gravity {g}")
    return replace(scene, novel=seg)


def run(method_name: str, frames: int, seed: int, preset: str) -> dict:
    from scenes.resolve import load_scene
    from gdcore.methods import get_method
    from gdcore.runtime import ensure_init

    ensure_init()
    out = {}
    for system in SYSTEMS:
        scene = load_scene(f"two_cube_{system}")
        m = get_method(method_name)
        fitted = m.fit(scene, {"preset": preset}, seed)
        top = top_cube(scene)
        out[system] = {"rollouts": {}}
        for axis, g in GRAVITY.items():
            sc = with_gravity(scene, g, frames)
            x = m.rollout(fitted, sc, "novel")
            a, b = scene.rest_points[top], x[-1][top]
            out[system]["rollouts"][axis] = {
                "angle_deg": kabsch_angle(a, b),
                "centroid_disp_m": float(np.linalg.norm(b.mean(0) - a.mean(0))),
                "frames": x,
            }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default="gdgen", help="method to fit (default gdgen; try simplicits for contrast)")
    p.add_argument("--frames", type=int, default=30, help="frames per rollout (dt from the scene)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default="runs/two_cube")
    a = p.parse_args(argv)
    res = run(a.method, a.frames, a.seed, "quick" if a.quick else "default")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    md = [f"Two-cube experiment ({a.method}): top cube at the last of {a.frames} frames", "",
          "| system | gravity | rotation (deg) | centroid displacement (m) |", "|---|---|---|---|"]
    for s, r in res.items():
        for axis, v in r["rollouts"].items():
            md.append(f"| {s} | {axis} | {v['angle_deg']:.2f} | {v['centroid_disp_m']:.4f} |")
    md = "\n".join(md) + "\n"
    (out / "two_cube.md").write_text(md)
    (out / "two_cube.json").write_text(json.dumps(
        {s: {k: {kk: vv for kk, vv in v.items() if kk != "frames"} for k, v in r["rollouts"].items()} for s, r in res.items()},
        indent=2))
    try:
        from gdcore.snapshots import snapshot_grid

        rows = {}
        ids = list(np.linspace(0, a.frames - 1, 5).round().astype(int))
        for s, r in res.items():
            for axis, v in r["rollouts"].items():
                rows[f"{s} g{axis}"] = [v["frames"][t] for t in ids]
        snapshot_grid(rows, out / "two_cube.png", frame_ids=ids)
        print(f"wrote {out}/two_cube.png")
    except Exception as e:  # the table stands without the picture; say why it is missing
        print(f"snapshot not rendered: {type(e).__name__}: {e}", file=sys.stderr)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
