#!/usr/bin/env python
"""Spring-mass solver throughput: substeps per second vs number of springs.

For each node count, builds a voxel-node spring network inside a unit-ish box (k
nearest-node springs, as the Spring-Gaus baseline does), and times on the current Taichi
arch (``--arch``, default cpu):

- forward: the one-launch fused kernel (``_run``), no tape;
- forward+tape: the same, storing every substep for the adjoint;
- backward: the hand-written one-launch adjoint;
- autodiff: Taichi's autodiff of the per-substep kernel (one forward + one ``.grad``
  launch per substep), for comparison.

Reports wall-clock and process CPU time per substep (the CPU figure is what counts on a
shared machine). Writes a JSON table with ``--out`` (atomically).

    python scripts/benchmark_spring.py --nodes 100 300 1000 --frames 10 --substeps 32
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def _timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def bench(n_nodes: int, frames: int, substeps: int, k: int, seed: int, autodiff: bool) -> dict:
    from baselines.spring_mass.network import make_nodes, make_springs
    from baselines.spring_mass.solver import SpringMassSolver, SpringSystem

    rng = np.random.default_rng(seed)
    pts = rng.uniform([0, 0, 0.5], [0.4, 0.2, 0.7], size=(max(4 * n_nodes, 200), 3))
    idx, voxel = make_nodes(pts, n_nodes, 0.0, seed)
    X0 = pts[idx]
    springs, L0 = make_springs(X0, k, 2.5 * voxel)
    A = len(X0)
    system = SpringSystem(X0, np.full(A, 1.0 / A), X0[:, 0] < 0.02, springs, L0)
    sol = SpringMassSolver(system, None, max_substeps=substeps)
    tk = np.full(A, sol.max_log_stiffness(1 / 30) - 2.0)
    tc = np.full(A, -3.0)
    g = np.array([0, 0, -9.81])
    fx = np.zeros((A, 3))
    args = (tk, tc, X0, np.zeros_like(X0), g, fx, frames + 1, 1 / 30)
    S = frames * substeps
    sol.simulate(*args[:6], 2, 1 / 30, n_sub=2)  # compile both variants and the adjoint
    sol.simulate(*args[:6], 2, 1 / 30, n_sub=2, store=True)
    sol.backward(np.zeros((2, A, 3)))
    out = {"nodes": A, "springs": int(len(springs)), "substeps": S}
    w, c = _timed(lambda: sol.simulate(*args, n_sub=substeps))
    out["forward_substeps_per_s"] = S / w
    out["forward_cpu_us_per_substep"] = 1e6 * c / S
    w, c = _timed(lambda: sol.simulate(*args, n_sub=substeps, store=True))
    out["forward_tape_substeps_per_s"] = S / w
    gX = np.zeros((frames + 1, A, 3))
    gX[-1] = 1.0
    w, c = _timed(lambda: sol.backward(gX))
    out["backward_substeps_per_s"] = S / w
    out["backward_cpu_us_per_substep"] = 1e6 * c / S
    if autodiff:
        sol.simulate(*args[:6], 2, 1 / 30, n_sub=2, store=True, fused=False)
        sol.backward(np.zeros((2, A, 3)))
        n_ad = min(frames, 3)
        Sa = n_ad * substeps
        wf, _ = _timed(lambda: sol.simulate(*args[:6], n_ad + 1, 1 / 30, n_sub=substeps, store=True, fused=False))
        wb, _ = _timed(lambda: sol.backward(np.zeros((n_ad + 1, A, 3))))
        out["autodiff_fwd_bwd_substeps_per_s"] = Sa / (wf + wb)
    sol.release()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", type=int, nargs="+", default=[100, 300, 1000, 3000])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--substeps", type=int, default=32, help="substeps per frame")
    ap.add_argument("--k", type=int, default=10, help="springs per node (k nearest)")
    ap.add_argument("--arch", default=None, help="taichi arch (cpu, cuda, ...)")
    ap.add_argument("--no-autodiff", action="store_true", help="skip the per-substep autodiff timing")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="write the table as JSON here")
    a = ap.parse_args(argv)
    from gdcore.runtime import ensure_init

    ensure_init(a.arch)
    rows = []
    from tqdm import tqdm

    for n in tqdm(a.nodes, desc="benchmark", disable=not sys.stderr.isatty()):
        r = bench(n, a.frames, a.substeps, a.k, a.seed, not a.no_autodiff)
        rows.append(r)
        print(f"nodes {r['nodes']:6d} springs {r['springs']:7d}  fwd {r['forward_substeps_per_s']:9.0f}/s "
              f"({r['forward_cpu_us_per_substep']:.1f} us cpu)  fwd+tape {r['forward_tape_substeps_per_s']:9.0f}/s  "
              f"bwd {r['backward_substeps_per_s']:9.0f}/s ({r['backward_cpu_us_per_substep']:.1f} us cpu)"
              + (f"  autodiff f+b {r['autodiff_fwd_bwd_substeps_per_s']:7.0f}/s" if "autodiff_fwd_bwd_substeps_per_s" in r
                 else ""), flush=True)
    if a.out:
        from gdcore.io import write_json_atomic

        write_json_atomic(a.out, {"arch": a.arch or "cpu", "frames": a.frames, "substeps_per_frame": a.substeps,
                                  "rows": rows}, indent=1)
    return rows


if __name__ == "__main__":
    main()
