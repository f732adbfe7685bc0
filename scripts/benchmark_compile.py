#!/usr/bin/env python
"""First run on a fresh machine vs a warm one: Taichi compile time per method, end to end.

Runs ``scripts/compare.py --scene SCENE --force --no-snapshots`` twice in subprocesses, both
with Taichi's offline kernel cache pointed at one new, empty directory
(``TI_OFFLINE_CACHE_FILE_PATH``): the first run compiles every kernel (a fresh machine), the
second loads them from that cache (every later run). The scene cache (``scenes/`` data) is
left as it is: build it first (``python scripts/make_scenes.py``) so both runs measure methods,
not MuJoCo. Each method runs in its own worker process, so each pays its own compile; the
"compile s" column is the worker's Taichi compile clock (``gdcore.runtime.compile_seconds``:
kernel materialisation plus each kernel specialisation's first launch).

Usage: python scripts/benchmark_compile.py [--scene cabinet] [--methods gdgen,physgaussian] [--quick]
       [--out runs/benchmark_compile]
       python scripts/benchmark_compile.py --render OUT/benchmark_compile.json [--md FILE]
Writes OUT/benchmark_compile.{json,md} (atomically) and prints the table.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from gdcore.io import write_json_atomic, write_text_atomic  # noqa: E402
from gdcore.provenance import run_provenance  # noqa: E402


def run_compare(scene: str, methods: str, out: Path, cache_dir: Path, quick: bool) -> tuple[float, dict]:
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache_dir), ENABLE_TAICHI_HEADER_PRINT="0")
    cmd = [sys.executable, str(ROOT / "scripts" / "compare.py"), "--scene", scene, "--methods", methods,
           "--out", str(out), "--force", "--no-snapshots"] + (["--quick"] if quick else [])
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    res = out / "results.json"
    if not res.exists():
        raise SystemExit(f"error: {res}: compare.py wrote no results (exit code {proc.returncode})")
    return wall, json.loads(res.read_text())


def render(record: dict) -> str:
    """The Markdown table of a benchmark_compile.json record (headed by its provenance)."""
    def f(v, fmt="{:.1f}"):
        return "-" if v is None else fmt.format(v)

    pv = record.get("provenance") or {}
    load = record.get("load_average")
    lines = [f"# First run vs warm run: {record['scene']}{' (quick)' if record.get('quick') else ''}", "",
             f"Command: `{pv.get('command', '?')}`  ", f"Commit: {pv.get('commit', '?')}, version {pv.get('version', '?')}  ",
             f"Date: {pv.get('date', '?')}  ", f"Machine: {pv.get('machine', '?')}"
             + (f"; load average at the end {' '.join(f'{x:.1f}' for x in load)}" if load else ""), "",
             "| method | compile s cold | compile s warm | fit s (cold / warm) | rollout s (cold / warm) | "
             "worker wall s cold | worker wall s warm |", "|---|---|---|---|---|---|---|"]
    for r in record["methods"]:
        c, w = r["cold"], r["warm"]
        st = "" if c["status"] == "ok" and w["status"] == "ok" else f" ({c['status']} / {w['status']})"
        lines.append(f"| {r['method']}{st} | {f(c['compile_s'])} | {f(w['compile_s'])} | {f(c['fit_s'])} / "
                     f"{f(w['fit_s'])} | {f(c['rollout_s'])} / {f(w['rollout_s'])} | {f(c['worker_wall_s'])} | "
                     f"{f(w['worker_wall_s'])} |")
    walls = record["compare_wall_s"]
    total_c = sum(r["cold"]["compile_s"] or 0.0 for r in record["methods"])
    lines += ["", f"compare.py wall: cold {walls['cold']:.1f} s, warm {walls['warm']:.1f} s "
              f"(ratio {walls['cold'] / walls['warm']:.2f}); total compile of all methods, cold: {total_c:.1f} s.",
              "The methods share the cache in the order above: a later method loads kernels an earlier one "
              "compiled (Simplicits uses GDGen's solver).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="cabinet", help="scene name or observation file (default cabinet)")
    p.add_argument("--methods", default="gdgen,simplicits,physgaussian,diffmpm,spring_gaus",
                   help="comma-separated methods (default: all five)")
    p.add_argument("--quick", action="store_true", help="quick presets (compile time is the same, fits are tiny)")
    p.add_argument("--out", default="runs/benchmark_compile", help="output directory")
    p.add_argument("--render", metavar="JSON", help="only render an existing benchmark_compile.json as Markdown "
                                                     "(to stdout, or to --md FILE)")
    p.add_argument("--md", metavar="FILE", help="with --render: write the Markdown here")
    a = p.parse_args(argv)
    if a.render:
        import json

        md = render(json.loads(Path(a.render).read_text()))
        if a.md:
            write_text_atomic(a.md, md)
        else:
            print(md)
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(tempfile.mkdtemp(prefix="ti_offline_cache_"))
    runs = {}
    for label in ("cold", "warm"):
        print(f"== {label} Taichi cache ({cache_dir})", flush=True)
        runs[label] = run_compare(a.scene, a.methods, out / label, cache_dir, a.quick)
    rows = []
    for m in a.methods.split(","):
        row = {"method": m}
        for label, (_, res) in runs.items():
            rec = res["methods"].get(m, {})
            row[label] = {"status": rec.get("status"), "compile_s": rec.get("compile_time_s"),
                          "fit_s": rec.get("fit_time_s"),
                          "rollout_s": sum(s.get("rollout_time_s", 0.0) for s in rec.get("segments", {}).values()),
                          "worker_wall_s": rec.get("worker_wall_s"), "peak_rss_mb": rec.get("peak_rss_mb")}
        rows.append(row)
    record = {"scene": a.scene, "quick": a.quick, "methods": rows,
              "compare_wall_s": {label: w for label, (w, _) in runs.items()},
              "load_average": list(os.getloadavg()), "cpus": os.cpu_count(), "provenance": run_provenance()}
    md = render(record)
    print(md)
    write_json_atomic(out / "benchmark_compile.json", record)
    write_text_atomic(out / "benchmark_compile.md", md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
