#!/usr/bin/env python
"""Numerical stability sweep of every solver (:mod:`gdcore.stability`: the solvers, the
axes swept and how each run is classified).

Outputs (atomic): ``runs/stress/stress.json`` (every run) and ``runs/stress/stress.md``
(tables). ``--quick`` runs a small subset (< 60 s on one core). Exit 1 when any run is a bug
(silent NaN, unbounded, silent clamp, crash).

    python scripts/stress.py --quick
    python scripts/stress.py                      # the full sweep (minutes)
    python scripts/stress.py --solvers reduced    # one solver
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

from gdcore.io import write_text_atomic  # noqa: E402
from gdcore.stability import (BUG_STATUSES, DENSITY, ENERGY_GAIN, FULL_BLOCKS, N_AXIS, NOMINAL,  # noqa: E402
                              QUICK_BLOCKS, SIZE, SOLVERS, STRAIN_FACTOR, format_number, execute, markdown, plan)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="small subset (< 60 s)")
    p.add_argument("--solvers", default=",".join(SOLVERS), help=f"comma-separated subset of {','.join(SOLVERS)}")
    p.add_argument("--frames", type=int, default=None, help="frames per run (default 30, quick 8)")
    p.add_argument("--out", default="runs/stress", help="output directory (default runs/stress)")
    p.add_argument("--arch", default="cpu", help="Taichi arch (default cpu)")
    args = p.parse_args(argv)
    solvers = [s.strip() for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in solvers if s not in SOLVERS]
    if bad:
        print(f"error: --solvers: unknown solver(s) {bad}; choose from {', '.join(SOLVERS)}", file=sys.stderr)
        return 2
    n_frames = args.frames or (8 if args.quick else 30)
    if n_frames < 2:
        print("error: --frames: expected at least 2 frames", file=sys.stderr)
        return 2
    from tqdm import tqdm

    from gdcore.runtime import ensure_init

    ensure_init(args.arch)
    blocks = QUICK_BLOCKS if args.quick else FULL_BLOCKS
    runs = plan(blocks, solvers)
    t0 = time.perf_counter()
    bar = tqdm(runs, desc="stress", unit="run", disable=not sys.stderr.isatty())
    for r in bar:
        bar.set_postfix_str(f"{r.solver} E={r.E:g} dt={format_number(r.dt)}")
        execute(r, n_frames)
    total = time.perf_counter() - t0
    md = markdown(runs, blocks, n_frames, total)
    os.makedirs(args.out, exist_ok=True)
    data = {"frames": n_frames, "quick": args.quick, "total_s": total, "nominal": NOMINAL,
            "body": {"size_m": SIZE, "n_per_axis": N_AXIS, "density": DENSITY},
            "bounds": {"F_max_singular_value": f"1 + max(1, {STRAIN_FACTOR:g} rho a L / E) (rest starts)",
                       "energy_gain": f"{ENERGY_GAIN:g} x max(|E_0|, M a L)",
                       "displacement": "0.5 a t^2 + 5 body diagonals"},
            "runs": [asdict(r) for r in runs]}
    write_text_atomic(os.path.join(args.out, "stress.json"), json.dumps(data, indent=1, default=float))
    write_text_atomic(os.path.join(args.out, "stress.md"), md)
    print(md)
    print(f"wrote {args.out}/stress.md and stress.json")
    n_bugs = sum(r.status in BUG_STATUSES for r in runs)
    return 1 if n_bugs else 0


if __name__ == "__main__":
    sys.exit(main())
