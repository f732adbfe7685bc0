"""The comparison runner: worker processes, tables, caching, failure isolation."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from gdcore.comparison import results_markdown, trivial_predictions
from gdcore.metrics import chamfer_sequence
from scenes.observation import read_observation, write_observation
from scenes.scene import Segment, make_scene

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture()
def scene_file(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.1, 0.1, size=(200, 3)) + [0, 0, 1.0]
    dt, g = 1 / 30, np.array([0, 0, -9.81])
    t = np.arange(10) * dt
    fall = pts[None] + 0.5 * g * t[:, None, None] ** 2
    t2 = (10 + np.arange(5)) * dt
    fut = pts[None] + 0.5 * g * t2[:, None, None] ** 2
    s = make_scene("toyfall", "points", pts, dt=dt,
                   observed=Segment(time=t, gravity=g, points=fall),
                   future=Segment(time=t2, gravity=g, points=fut),
                   novel=Segment(time=t, gravity=g, points=fall, force=np.array([1.0, 0, 0]), force_mask=np.ones(200, bool)))
    p = tmp_path / "toyfall.h5"
    write_observation(p, s)
    return p


def _run(args, cwd):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.join(ROOT, "tests", "compare"), ROOT]))
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "compare.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_runner_scores_isolates_failures_and_caches(scene_file, tmp_path):
    out = tmp_path / "run"
    r = _run(["--scene", str(scene_file), "--methods", "toy_method:FreeFall,toy_method:Crashes", "--out", str(out)], tmp_path)
    assert r.returncode == 1, r.stderr  # a method failed: the table is incomplete
    assert "incomplete table" in r.stderr and "toy_method:Crashes" in r.stderr
    res = json.loads((out / "results.json").read_text())
    ff = res["methods"]["toy_method:FreeFall"]
    # the toy is the exact solution of the observed and future segments: zero error
    assert ff["segments"]["observed"]["chamfer"] < 1e-10 and ff["segments"]["future"]["l2"] < 1e-6
    assert ff["segments"]["novel"]["status"] == "n/a" and "no forces" in ff["segments"]["novel"]["reason"]
    assert ff["peak_rss_mb"] > 10 and ff["fit_time_s"] >= 0
    crash = res["methods"]["toy_method:Crashes"]
    assert crash["status"] == "failed" and "boom" in crash["reason"]
    md = (out / "results.md").read_text()
    assert "- [1]" in md and "RuntimeError: boom" in md
    # static rest is the floor: its error equals the Chamfer of rest vs ground truth
    s = read_observation(scene_file)
    want = chamfer_sequence([s.rest_points] * 10, list(s.observed.points), s.bbox_diag)
    assert res["trivial"]["static_rest"]["observed"]["chamfer"] == pytest.approx(want)
    # predictions file mirrors ground-truth shapes and validates as an observation file
    pred = read_observation(out / "predictions" / "toy_method_FreeFall.h5")
    assert pred.observed.points.shape == s.observed.points.shape and pred.future.points.shape == s.future.points.shape
    # second run: the finished method is cached, the failed one is retried
    r2 = _run(["--scene", str(scene_file), "--methods", "toy_method:FreeFall", "--out", str(out)], tmp_path)
    assert r2.returncode == 0
    res2 = json.loads((out / "results.json").read_text())
    assert res2["methods"]["toy_method:FreeFall"].get("cached") is True


def test_bad_method_name_is_a_clear_error(tmp_path, scene_file):
    r = _run(["--scene", str(scene_file), "--methods", "nope"], tmp_path)
    assert r.returncode == 2 and "unknown method" in r.stderr


def test_variant_rows_run_a_method_with_config_overrides(scene_file, tmp_path):
    """--variant TAG=METHOD:JSON adds a row: the same method with its config overridden
    (g_scale 0 = a static prediction, so the variant must score exactly the static floor)."""
    out = tmp_path / "var"
    r = _run(["--scene", str(scene_file), "--methods", "toy_method:ScaledFall", "--out", str(out),
              "--variant", 'still=toy_method:ScaledFall:{"g_scale": 0.0}'], tmp_path)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    full, still = res["methods"]["toy_method:ScaledFall"], res["methods"]["still"]
    assert full["segments"]["observed"]["chamfer"] < 1e-10
    assert still["variant_of"] == "toy_method:ScaledFall" and still["config"]["g_scale"] == 0.0
    assert still["segments"]["observed"]["chamfer"] == pytest.approx(res["trivial"]["static_rest"]["observed"]["chamfer"])
    assert "| still |" in (out / "results.md").read_text()
    bad = _run(["--scene", str(scene_file), "--methods", "toy_method:ScaledFall", "--out", str(out),
                "--variant", "still=toy_method:ScaledFall:{not json"], tmp_path)
    assert bad.returncode == 2 and "--variant still" in bad.stderr


def test_hold_last_uses_last_observed_frame(scene_file):
    s = read_observation(scene_file)
    tp = trivial_predictions(s)
    np.testing.assert_allclose(tp["hold_last"]["future"][3], s.observed.points[-1])
    assert set(tp["static_rest"]) == {"observed", "future", "novel"}
    md = results_markdown({"scene": "x", "representation": "points", "n_points": 1, "frames": {"observed": 2},
                           "seed": 0, "preset": "quick", "trivial": {}, "methods": {}, "skipped": []})
    assert "observed CD" in md


def test_export_writes_each_rows_predicted_segments(scene_file, tmp_path):
    """``--export ply,glb``: every predicted segment of every row as per-frame PLYs and one GLB,
    the same points as the row's prediction file; ``gs`` on a point scene is exit 2 before any
    method runs."""
    import trimesh

    out = tmp_path / "run"
    r = _run(["--scene", str(scene_file), "--methods", "toy_method:FreeFall", "--out", str(out), "--no-snapshots",
              "--export", "ply,glb"], tmp_path)
    assert r.returncode == 0, r.stderr
    pred = read_observation(out / "predictions" / "toy_method_FreeFall.h5")
    row = out / "exports" / "toy_method_FreeFall"
    assert sorted(p.name for p in row.iterdir()) == ["future", "observed"]  # novel is n/a for the toy
    for seg in ("observed", "future"):
        P = pred.segment(seg).points
        plys = sorted((row / seg / "ply").iterdir())
        assert len(plys) == len(P)
        for t, p in enumerate(plys):
            np.testing.assert_allclose(trimesh.load(p).vertices, P[t], atol=1e-6)
        (geom,) = trimesh.load(row / seg / "frame.glb").geometry.values()
        np.testing.assert_allclose(geom.vertices, P[0], atol=1e-6)
    res = json.loads((out / "results.json").read_text())
    assert any(w.startswith("exports/toy_method_FreeFall/observed/") for w in res["outputs"]["written"])
    bad = _run(["--scene", str(scene_file), "--methods", "toy_method:FreeFall", "--out", str(tmp_path / "bad"),
                "--export", "gs"], tmp_path)
    assert bad.returncode == 2 and "--export gs" in bad.stderr and bad.stderr.count("\n") == 1, bad.stderr
    assert not (tmp_path / "bad" / "methods").exists()


def test_workers_start_with_few_malloc_arenas(scene_file, tmp_path):
    # the worker's environment: MALLOC_ARENA_MAX=2 unless the caller's environment sets it
    from gdcore.comparison import MALLOC_ARENAS, worker_env

    assert worker_env({"A": "1"}) == {"A": "1", "MALLOC_ARENA_MAX": MALLOC_ARENAS}
    assert worker_env({"MALLOC_ARENA_MAX": "8"})["MALLOC_ARENA_MAX"] == "8"
    env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    env["PYTHONPATH"] = os.pathsep.join([os.path.join(ROOT, "tests", "compare"), ROOT])
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "compare.py"), "--scene", str(scene_file),
                        "--methods", "toy_method:EnvProbe", "--out", str(out), "--no-snapshots"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["methods"]["toy_method:EnvProbe"]["info"]["malloc_arena_max"] == MALLOC_ARENAS
