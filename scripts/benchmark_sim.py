#!/usr/bin/env python
"""Reduced-solver throughput: steps/s and Newton iterations per step vs J and cubature count.

Model: a 0.4 x 0.1 x 0.1 m bar (lattice of sample points), J Gaussian-RBF handles + the
constant handle, anisotropic E = (1e5, 2e4, 2e4, 5e4) Pa, density 1000 kg/m^3, fixed at one
end, sagging under gravity with dt = 1/30 s (the regime of the built-in scenes), strain-rate
damping gamma = 0.01 s unless ``--damping`` says otherwise. Each row
times ``--steps`` backward-Euler steps after one warm-up step (Taichi compile excluded).

    python scripts/benchmark_sim.py                     # J in 1..32, cubature 100..4000
    python scripts/benchmark_sim.py --J 8 --cubature 1000 --steps 50
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np


def run(J: int, n_cub: int, steps: int, project: int, n_points: int, reuse: bool = True, repeat: int = 3,
        **solver_kw) -> dict:
    """Time ``steps`` steps ``repeat`` times, each on a fresh solver after one untimed warm-up
    step; steps/s is the median over the repeats (the 2-vCPU machine swings by ~1.3x between
    runs of the same code), with the slowest and fastest repeat beside it."""
    from threadpoolctl import threadpool_limits

    from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
    from gdgen.sim.synthetic import lattice_box, smooth_model

    if J < 1:
        raise ValueError("J >= 1")
    nx = max(4, round((n_points / 4) ** (1 / 3) * 4 ** (1 / 3) * 1.6))
    n_yz = max(2, round(np.sqrt(n_points / nx)))
    X, v = lattice_box([0.4, 0.1, 0.1], [nx, n_yz, n_yz])
    model = smooth_model(X, v, J, E=(1e5, 2e4, 2e4, 5e4))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    rates, its, hess, conv, warps = [], [], [], [], []
    for _ in range(max(1, repeat)):
        s = ReducedSolver(model, 1 / 30, fixed=fixed, config=SolverConfig(
            n_cubature=n_cub, project=project, hessian_reuse=reuse, **solver_kw))
        control = s.control([0.0, 0.0, -9.81])
        state = s.rest_state()
        s.step(state, state, control)  # warm-up (kernel compile / caches)
        s.stats.reset()
        with threadpool_limits(1, user_api="blas"):
            t0 = time.perf_counter()
            for _ in range(steps):
                s.integrator.step(state, state, control, s.h)
            elapsed = time.perf_counter() - t0
        rates.append(steps / elapsed)
        its.append(float(s.stats.iterations.mean()))
        hess.append(s.stats.hessian_assemblies / steps)
        warps.append(s.stats.warps / steps)
        conv.append(s.stats.converged_fraction)
    med = float(np.median(rates))
    return {"J": J, "cubature": len(s.system.cub), "points": len(X), "K": s.K, "steps_per_s": med,
            "steps_per_s_min": float(min(rates)), "steps_per_s_max": float(max(rates)),
            "newton_per_step": float(np.mean(its)), "ms_per_newton_iter": 1e3 / (med * float(np.mean(its))),
            "hessians_per_step": float(np.mean(hess)), "warps_per_step": float(np.mean(warps)), "converged": float(np.mean(conv))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--J", type=int, nargs="*", default=[1, 2, 4, 8, 16, 32])
    p.add_argument("--cubature", type=int, nargs="*", default=[100, 500, 1000, 2000, 4000])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--repeat", type=int, default=3, help="timed runs per row (median reported)")
    p.add_argument("--project", type=int, default=2, help="2 analytic eigensystem clamp (default), 3 numpy 9x9 eigh clamp")
    p.add_argument("--points", type=int, default=4000, help="sample points of the bar")
    p.add_argument("--no-reuse", action="store_true",
                   help="assemble the elastic Hessian every Newton iteration (SolverConfig.hessian_reuse=False)")
    p.add_argument("--refresh-ratio", type=float, default=None,
                   help="SolverConfig.refresh_ratio: reassemble the lagged Hessian when an iteration cuts the "
                        "gradient norm by less than this factor")
    p.add_argument("--refresh-iter", type=int, default=None,
                   help="SolverConfig.refresh_iter: also reassemble after this many iterations of one step")
    p.add_argument("--no-predictor", action="store_true", help="SolverConfig.predictor=False: start Newton at Z + h V")
    p.add_argument("--damping", type=float, default=0.01,
                   help="SolverConfig.damping gamma (s) of the strain-rate damping (default 0.01; 0: undamped)")
    p.add_argument("--lbfgs", type=int, default=None,
                   help="SolverConfig.lbfgs: pairs of the limited-memory form (0: no secant updates)")
    p.add_argument("--quasi-newton", choices=["bfgs", "lbfgs"], default=None,
                   help="SolverConfig.quasi_newton: explicit full-memory BFGS inverse (default) or L-BFGS")
    p.add_argument("--warp-clusters", type=int, default=None,
                   help="SolverConfig.warp_clusters: spatial clusters of the rotation-warped lagged Hessian "
                        "(0: no warping)")
    p.add_argument("--warp-angle", type=float, default=None,
                   help="SolverConfig.warp_angle (rad): re-warp once a cluster has turned by more than this")
    args = p.parse_args(argv)
    kw = {}
    if args.refresh_ratio is not None:
        kw["refresh_ratio"] = args.refresh_ratio
    if args.refresh_iter is not None:
        kw["refresh_iter"] = args.refresh_iter
    if args.no_predictor:
        kw["predictor"] = False
    kw["damping"] = args.damping
    if args.lbfgs is not None:
        kw["lbfgs"] = args.lbfgs
    if args.quasi_newton is not None:
        kw["quasi_newton"] = args.quasi_newton
    if args.warp_clusters is not None:
        kw["warp_clusters"] = args.warp_clusters
    if args.warp_angle is not None:
        kw["warp_angle"] = args.warp_angle
    from gdcore.runtime import ensure_init

    ensure_init()
    print(f"# reduced solver benchmark, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, project={args.project}, "
          f"hessian_reuse={not args.no_reuse}, {kw or 'default refresh/predictor'}")
    print(f"{'J':>3} {'cub':>5} {'K':>4} {'steps/s':>9} {'(min-max)':>13} {'newton/step':>11} {'ms/iter':>8} "
          f"{'H/step':>6} {'W/step':>6} {'conv':>5}")
    for J in args.J:
        for c in args.cubature:
            steps = args.steps if (J + 1) * c <= 9 * 1000 else max(3, args.steps // 4)
            r = run(J, c, steps, args.project, max(args.points, c), not args.no_reuse, args.repeat, **kw)
            rng = f"{r['steps_per_s_min']:.0f}-{r['steps_per_s_max']:.0f}"
            print(f"{r['J']:>3} {r['cubature']:>5} {r['K']:>4} {r['steps_per_s']:>9.1f} {rng:>13} {r['newton_per_step']:>11.2f} "
                  f"{r['ms_per_newton_iter']:>8.2f} {r['hessians_per_step']:>6.2f} {r['warps_per_step']:>6.2f} {r['converged']:>5.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
