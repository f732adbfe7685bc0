"""Benchmark the GDGen fit on the built-in scenes.

For each scene: fit wall time, kinematic (handle-fit) Chamfer and L2 on the observed window
(gdcore.metrics, normalised by the rest bbox diagonal), and how the learned w aligns with the
ground-truth parts (``rest/part``): argmax-handle -> majority part, fraction of agreeing points.

    python scripts/benchmark_fit.py [--scenes cabinet rope ...] [--preset default|quick]
                                    [--seed 0] [--out bench_fit.json] [--synthetic-2000]

``--synthetic-2000`` adds the speed-target case: a ~2,000-point, 40-frame articulated scene.
Results are printed as a table and written atomically as JSON.
"""
from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np


def part_agreement(w: np.ndarray, part: np.ndarray | None) -> float | None:
    if part is None:
        return None
    am = w[:, 1:].argmax(1)
    lab = {j: Counter(part[am == j]).most_common(1)[0][0] for j in np.unique(am)}
    return float(np.mean([lab[j] == p for j, p in zip(am, part)]))


def synthetic_2000(T: int = 40):
    """~2,000 points in two boxes, part 1 rotating 1 rad about a hinge, T frames."""
    from scenes.scene import Segment, make_scene

    g = np.linspace(0, 1, 10)
    cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) * 0.1
    pts = np.concatenate([cube - [0.11, 0, 0], cube + [0.01, 0, 0]])
    part = np.r_[np.zeros(len(cube), int), np.ones(len(cube), int)]
    fr = []
    for k in range(T):
        th = k / (T - 1)
        c, s = np.cos(th), np.sin(th)
        p = pts.copy()
        p[part == 1] = pts[part == 1] @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]).T
        fr.append(p)
    seg = Segment(time=np.arange(T) / 30.0, gravity=np.array([0, 0, -9.81]), points=np.stack(fr))
    return make_scene("synthetic_hinge_2000", "points", pts, part=part, observed=seg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="bench_fit.json")
    ap.add_argument("--synthetic-2000", action="store_true")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides key=value (python literals)")
    args = ap.parse_args(argv)

    import ast

    from gdgen.fit import fit_gdgen
    from gdcore.io import write_json_atomic
    from scenes.registry import scene_names
    from scenes.resolve import load_scene

    overrides = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        try:
            overrides[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            overrides[k] = v
    names = args.scenes if args.scenes is not None else scene_names()
    rows = []
    scenes = [(n, None) for n in names] + ([("synthetic_hinge_2000", synthetic_2000())] if args.synthetic_2000 else [])
    for name, sc in scenes:
        sc = sc if sc is not None else load_scene(name)
        cfg = {"preset": args.preset, **overrides}
        if sc.observed is None:
            cfg["mode"] = "no_trajectory"
        t = time.perf_counter()
        res = fit_gdgen(sc, cfg, seed=args.seed, progress=False)
        wall = time.perf_counter() - t
        w, _ = res.eigenmodes(sc.rest_points)
        row = {"scene": name, "n_points": sc.n_points,
               "n_frames": sc.observed.n_frames if sc.observed is not None else 0,
               "tracked": bool(sc.observed.tracked) if sc.observed is not None else None,
               "wall_s": wall, **{f"kin_{k}": v for k, v in res.kinematic_fit.items()},
               "part_agreement": part_agreement(w, sc.part),
               "n_parts": int(len(np.unique(sc.part))) if sc.part is not None else None,
               "E_median_Pa": np.median(res.E, 0).tolist()}
        rows.append(row)
        print(f"{name:24s} N={row['n_points']:5d} T={row['n_frames']:3d} {wall:6.1f}s "
              f"chamfer={row.get('kin_chamfer', float('nan')):.2e} l2={row.get('kin_l2', float('nan')):.4f} "
              f"parts={row['n_parts']} agree={row['part_agreement']}", flush=True)
    write_json_atomic(args.out, {"preset": args.preset, "seed": args.seed, "overrides": overrides, "rows": rows},
                      indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
