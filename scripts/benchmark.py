#!/usr/bin/env python
"""Run time against error: sweep each method's budget on a scene and chart (wall time, error).

For every method with a ``budget_sweep()`` (see ``gdcore/methods.py``) each budget runs in its own
worker (cached like compare.py runs); ``--workers N`` runs N budgets at a time on Ray (each timed
while it holds one CPU: with fewer free cores than N the times include contention). Time = fit +
all rollouts (s, this machine); error = the chosen segment's Chamfer (rest-bbox-normalised). Writes DIR/sweep.csv and DIR/time_vs_error.png
(log time axis).

Example: python scripts/benchmark.py --scene cabinet --segment observed
"""
import argparse
import csv
import os
import sys
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")


def main(argv=None) -> int:
    from gdcore.comparison import MethodTask, method_code_version, task_function, task_job, task_row
    from gdcore.methods import get_method, method_names
    from gdcore.scheduler import Progress, add_worker_arguments, executor_from_args, run_jobs
    from scenes.resolve import load_scene

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", required=True, help="registry name or observation .h5 path")
    p.add_argument("--methods", default=",".join(method_names()), help="comma-separated methods (default all)")
    p.add_argument("--segment", default="observed", choices=["observed", "future", "novel"], help="which error to chart")
    p.add_argument("--out", default=None, help="output dir (default runs/<scene>/sweep)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arch", default="cpu")
    p.add_argument("--force", action="store_true")
    add_worker_arguments(p)
    a = p.parse_args(argv)
    scene = load_scene(a.scene)
    out = Path(a.out or os.path.join("runs", Path(a.scene).stem, "sweep"))
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    jobs = []
    spec = os.path.abspath(a.scene) if os.path.exists(a.scene) else a.scene
    for m in a.methods.split(","):
        sweep = getattr(get_method(m), "budget_sweep", None)
        if sweep is None:
            print(f"{m}: no budget_sweep(), skipped", file=sys.stderr)
            continue
        code = method_code_version(m)
        jobs += [task_job(MethodTask(scene_spec=spec, out=str(out.resolve()), method=m, tag=f"{m}@{label}", seed=a.seed,
                                     preset="default", arch=a.arch, overrides=ov, force=a.force, code=code,
                                     scene=scene.name)) for label, ov in sweep()]
    try:
        executor = executor_from_args(a)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    recs = {}
    try:
        fn = task_function(executor, scenes={spec: scene})
        for job, outcome in run_jobs(executor, fn, jobs, Progress(len(jobs), desc="sweep")):
            recs[job.payload.tag] = task_row(job.payload, outcome)
    finally:
        executor.close()
    for job in jobs:  # the sweep's order, whichever budget finished first
        m, label = job.payload.method, job.payload.tag.split("@", 1)[1]
        rec = recs[job.payload.tag]
        seg = rec.get("segments", {}).get(a.segment, {})
        if rec.get("status") != "ok" or seg.get("status") != "ok":
            rows.append(dict(method=m, budget=label, time_s="", chamfer="", l2="", status=rec.get("reason") or seg.get("reason", "")))
            continue
        t = rec["fit_time_s"] + sum(s.get("rollout_time_s", 0) for s in rec["segments"].values())
        rows.append(dict(method=m, budget=label, time_s=f"{t:.3f}", chamfer=f"{seg['chamfer']:.6f}",
                         l2=f"{seg.get('l2', float('nan')):.6f}", status="ok"))
    with open(out / "sweep.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["method", "budget", "time_s", "chamfer", "l2", "status"])
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for m in dict.fromkeys(r["method"] for r in rows):
        pts = [(float(r["time_s"]), float(r["chamfer"])) for r in rows if r["method"] == m and r["status"] == "ok"]
        if pts:
            pts.sort()
            ax.plot(*zip(*pts), "o-", label=m)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("wall time: fit + rollouts (s, log)")
    ax.set_ylabel(f"{a.segment} Chamfer (/ bbox diag)")
    ax.set_title(f"{scene.name}: run time against error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "time_vs_error.png", dpi=120)
    for r in rows:
        print(",".join(r.values()))
    print(f"wrote {out}/sweep.csv and {out}/time_vs_error.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
