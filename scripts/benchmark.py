#!/usr/bin/env python
"""Run time against error: sweep each method's budget on one or more scenes and chart (wall time, error).

For every method with a ``budget_sweep()`` (see ``gdcore/methods.py``) each budget runs in its own
worker (cached like compare.py runs); ``--workers N`` runs N budgets at a time on Ray (each timed
while it holds one CPU: with fewer free cores than N the times include contention). Time = fit +
all rollouts (s, this machine, Taichi compilation excluded as in compare.py); error = the chosen
segment's Chamfer (rest-bbox-normalised). Scenes: ``--scene`` (comma-separated registry names, zoo
names ``zoo/...`` or observation files) and/or ``--zoo N``, the first N scenes of the procedural
zoo in suite order (``--families`` picks families first). Each scene's runs are cached in
DIR/<scene name>/. Writes DIR/sweep.csv (one row per scene, method and budget, with the peak RSS
and whether a wall-time budget cut the fit short) and DIR/time_vs_error.png (one panel per scene,
log axes).

Examples:
  python scripts/benchmark.py --scene cabinet --segment observed
  python scripts/benchmark.py --scene cabinet,cabinet_2000 --zoo 3 --out runs/benchmark
"""
import argparse
import csv
import io
import os
import sys
from pathlib import Path

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

FIELDS = ["scene", "method", "budget", "time_s", "chamfer", "l2", "peak_rss_mb", "budget_cut", "status"]


def build_parser() -> argparse.ArgumentParser:
    from gdcore.methods import method_names
    from gdcore.scheduler import add_worker_arguments

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", default=None,
                   help="comma-separated scenes: registry names, zoo names (zoo/...) or observation .h5 paths")
    p.add_argument("--zoo", type=int, default=None, metavar="N",
                   help="add the first N scenes of the scene zoo (suite order; generated on first use)")
    p.add_argument("--families", default=None, help="with --zoo: comma-separated zoo families to take them from")
    p.add_argument("--methods", default=",".join(method_names()), help="comma-separated methods (default all)")
    p.add_argument("--segment", default="observed", choices=["observed", "future", "novel"], help="which error to chart")
    p.add_argument("--out", default=None,
                   help="output dir (default runs/<scene>/sweep for one scene, runs/benchmark/sweep for several)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arch", default="cpu")
    p.add_argument("--force", action="store_true")
    add_worker_arguments(p)
    return p


def scene_specs(scene: str | None, zoo: int | None, families: str | None) -> list[str]:
    """The scene specs of a run, in order, without duplicates: the ``--scene`` list, then the
    first ``zoo`` zoo scene names (of ``families`` if given). ValueError (one line) when none
    is given or an argument is bad."""
    specs = [s.strip() for s in (scene or "").split(",") if s.strip()]
    if families and zoo is None:
        raise ValueError("--families selects zoo scenes: give --zoo N with it")
    if zoo is not None:
        from gdcore.suite import get_suite, select_specs

        fams = [f.strip() for f in families.split(",") if f.strip()] if families else None
        if zoo < 1:
            raise ValueError(f"--zoo: expected a positive number of scenes, got {zoo}")
        specs += [s.name for s in select_specs(get_suite("zoo").specs(), fams, zoo)]
    if not specs:
        raise ValueError("no scene: give --scene NAME[,NAME...] and/or --zoo N")
    return list(dict.fromkeys(specs))


def sweep_row(scene: str, method: str, label: str, rec: dict, segment: str) -> dict:
    """One CSV row of a finished budget (time = fit + rollouts, s; error of ``segment``)."""
    seg = rec.get("segments", {}).get(segment, {})
    cut = (rec.get("info") or {}).get("budget_cut") or ""
    rss = f"{rec['peak_rss_mb']:.0f}" if rec.get("peak_rss_mb") else ""
    if rec.get("status") != "ok" or seg.get("status") != "ok":
        return dict(scene=scene, method=method, budget=label, time_s="", chamfer="", l2="", peak_rss_mb=rss,
                    budget_cut=cut, status=rec.get("reason") or seg.get("reason", "") or "no result")
    t = rec["fit_time_s"] + sum(s.get("rollout_time_s", 0) for s in rec["segments"].values())
    return dict(scene=scene, method=method, budget=label, time_s=f"{t:.3f}", chamfer=f"{seg['chamfer']:.6f}",
                l2=f"{seg.get('l2', float('nan')):.6f}", peak_rss_mb=rss, budget_cut=cut, status="ok")


def plot(rows: list[dict], scenes: list[str], segment: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    n = len(scenes)
    cols = min(n, 3)
    nr = -(-n // cols)
    fig, axes = plt.subplots(nr, cols, figsize=(5.2 * cols, 3.8 * nr), squeeze=False)
    for ax, sc in zip(axes.ravel(), scenes):
        for m in dict.fromkeys(r["method"] for r in rows):
            pts = sorted((float(r["time_s"]), float(r["chamfer"])) for r in rows
                         if r["scene"] == sc and r["method"] == m and r["status"] == "ok")
            if pts:
                ax.plot(*zip(*pts), "o-", label=m)
        ax.set_xscale("log")
        ax.set_yscale("log")
        # plain labels at the decades only (minor labels such as "2 x 10^0" overlap on a span of 1-2 decades)
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("wall time: fit + rollouts (s, log)")
        ax.set_ylabel(f"{segment} Chamfer (/ bbox diag)")
        ax.set_title(f"{sc}: run time against error", fontsize=9)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> int:
    from gdcore.comparison import MethodTask, method_code_version, task_function, task_job, task_row
    from gdcore.io import atomic_path, write_text_atomic
    from gdcore.methods import get_method
    from gdcore.scheduler import Progress, executor_from_args, run_jobs
    from gdcore.suite import scene_dir
    from scenes.resolve import load_scene

    a = build_parser().parse_args(argv)
    try:
        specs = scene_specs(a.scene, a.zoo, a.families)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    default_out = os.path.join("runs", Path(specs[0]).stem, "sweep") if len(specs) == 1 else "runs/benchmark/sweep"
    out = Path(a.out or default_out)
    out.mkdir(parents=True, exist_ok=True)
    scenes, names, jobs = {}, {}, []
    methods = [m.strip() for m in a.methods.split(",") if m.strip()]
    sweeps = {}
    for m in methods:
        sweep = getattr(get_method(m), "budget_sweep", None)
        if sweep is None:
            print(f"{m}: no budget_sweep(), skipped", file=sys.stderr)
            continue
        sweeps[m] = (sweep(), method_code_version(m))
    for s in specs:
        spec = os.path.abspath(s) if os.path.exists(s) else s
        scene = load_scene(spec)
        scenes[spec], names[spec] = scene, scene.name
        sdir = out if len(specs) == 1 else scene_dir(out, scene.name)
        for m, (budgets, code) in sweeps.items():
            jobs += [task_job(MethodTask(scene_spec=spec, out=str(sdir.resolve()), method=m, tag=f"{m}@{label}",
                                         seed=a.seed, preset="default", arch=a.arch, overrides=ov, force=a.force,
                                         code=code, scene=scene.name)) for label, ov in budgets]
    try:
        executor = executor_from_args(a)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    recs = {}
    try:
        fn = task_function(executor, scenes=scenes)
        for job, outcome in run_jobs(executor, fn, jobs, Progress(len(jobs), desc="sweep")):
            recs[(job.payload.scene_spec, job.payload.tag)] = task_row(job.payload, outcome)
    finally:
        executor.close()
    rows = []
    for job in jobs:  # the sweep's order, whichever budget finished first
        t = job.payload
        rows.append(sweep_row(names[t.scene_spec], t.method, t.tag.split("@", 1)[1], recs[(t.scene_spec, t.tag)],
                              a.segment))
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=FIELDS)
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(out / "sweep.csv", buf.getvalue())
    tmp, commit = atomic_path(out / "time_vs_error.png")
    plot(rows, [names[s] for s in scenes], a.segment, Path(tmp))
    commit()
    for r in rows:
        print(",".join(r.values()))
    print(f"wrote {out}/sweep.csv and {out}/time_vs_error.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
