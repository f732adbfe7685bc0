"""scripts/benchmark.py's scene selection, CSV rows and chart on synthetic records (no method runs)."""
from __future__ import annotations

import csv
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("benchmark_cli", ROOT / "scripts" / "benchmark.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_scene_list_and_zoo_slice(bench):
    from scenes.zoo import zoo_scenes

    zoo = [s.name for s in zoo_scenes()]
    assert bench.scene_specs("cabinet, cabinet_2000", None, None) == ["cabinet", "cabinet_2000"]
    # --zoo N appends the first N zoo scenes in suite order; a scene named twice runs once
    assert bench.scene_specs(f"cabinet,{zoo[1]}", 3, None) == ["cabinet", zoo[1], zoo[0], zoo[2]]
    fam = zoo_scenes()[-1].family
    picked = bench.scene_specs(None, 2, fam)
    assert picked == [s.name for s in zoo_scenes() if s.family == fam][:2]
    for bad in ((None, None, None), (None, 0, None), ("cabinet", None, fam), (None, 1, "no-such-family")):
        with pytest.raises(ValueError):
            bench.scene_specs(*bad)


def _rec(cut=None, ok=True):
    info = {"budget_cut": cut} if cut else {}
    segs = {"observed": {"status": "ok", "chamfer": 0.0123, "l2": 0.05, "rollout_time_s": 2.0},
            "novel": {"status": "ok", "chamfer": 0.2, "rollout_time_s": 3.0}}
    if not ok:
        segs["observed"] = {"status": "failed", "reason": "Diverged: blew up"}
    return {"status": "ok", "fit_time_s": 10.0, "segments": segs, "info": info, "peak_rss_mb": 612.4}


def test_rows_report_time_error_memory_and_budget_cut(bench, tmp_path):
    r = bench.sweep_row("cabinet", "diffmpm", "it5", _rec(cut="wall-time cap reached after 3 of 5"), "observed")
    assert r["time_s"] == "15.000" and r["chamfer"] == "0.012300" and r["peak_rss_mb"] == "612"
    assert r["budget_cut"].startswith("wall-time cap") and r["status"] == "ok"
    assert bench.sweep_row("cabinet", "gdgen", "d", _rec(), "observed")["budget_cut"] == ""
    failed = bench.sweep_row("cabinet", "gdgen", "d", _rec(ok=False), "observed")
    assert failed["time_s"] == "" and failed["status"] == "Diverged: blew up"
    rows = [bench.sweep_row(sc, m, b, _rec(), "observed") for sc in ("a", "zoo/b-s0") for m in ("x", "y")
            for b in ("1", "2")]
    bench.plot(rows, ["a", "zoo/b-s0"], "observed", tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_two_scenes_end_to_end(tmp_path):
    # a toy method with a two-budget sweep on two scene files: one row per scene x budget, each
    # scene's runs in its own folder, the cut budget flagged, exact free fall at g_scale 1
    from scenes.observation import write_observation
    from scenes.scene import Segment, make_scene

    rng = np.random.default_rng(0)
    files = []
    for name in ("fall_a", "fall_b"):
        pts = rng.uniform(-0.1, 0.1, size=(60, 3)) + [0, 0, 1.0]
        dt, g = 1 / 30, np.array([0, 0, -9.81])
        t = np.arange(6) * dt
        s = make_scene(name, "points", pts, dt=dt,
                       observed=Segment(time=t, gravity=g, points=pts[None] + 0.5 * g * t[:, None, None] ** 2))
        files.append(tmp_path / f"{name}.h5")
        write_observation(files[-1], s)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "tests" / "compare"), str(ROOT)]))
    out = tmp_path / "sweep"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "benchmark.py"), "--scene", ",".join(map(str, files)),
                        "--methods", "toy_method:SweptFall", "--out", str(out)], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rows = list(csv.DictReader(open(out / "sweep.csv")))
    assert [(x["scene"], x["budget"]) for x in rows] == [("fall_a", "g0.5"), ("fall_a", "g1"), ("fall_b", "g0.5"),
                                                         ("fall_b", "g1")]
    assert [bool(x["budget_cut"]) for x in rows] == [True, False, True, False]
    assert all(x["status"] == "ok" for x in rows)
    full = [float(x["chamfer"]) for x in rows if x["budget"] == "g1"]
    half = [float(x["chamfer"]) for x in rows if x["budget"] == "g0.5"]
    assert max(full) < 1e-12 < min(half)  # the exact fall, and the half-gravity one that misses it
    assert (out / "fall_a" / "methods").is_dir() and (out / "fall_b" / "methods").is_dir()
    assert (out / "time_vs_error.png").stat().st_size > 1000
