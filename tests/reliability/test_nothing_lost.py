"""Nothing lost: atomic outputs, a failing method never takes finished results with
it, NaN never reaches an output file, and a model refuses to load against the wrong scene."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from badinputs import base_points, base_scene, write_base_h5
from scenes.observation import read_observation, write_observation

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _leftovers(d) -> list[str]:
    return [f for f in os.listdir(d) if f.startswith(".tmp-") or f.endswith(".tmp")]


# ---------------------------------------------------------------------------- atomic writes
def test_write_observation_failing_midway_keeps_previous_file(tmp_path, monkeypatch):
    import scenes.observation as obs

    p = tmp_path / "scene.h5"
    write_base_h5(str(p))
    before = read_observation(p)
    calls = {"n": 0}
    real = obs._write_segment

    def fail_on_second_segment(*a, **k):  # the rest state and one segment are already written
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full (simulated)")
        return real(*a, **k)

    monkeypatch.setattr(obs, "_write_segment", fail_on_second_segment)
    with pytest.raises(OSError, match="disk full"):
        write_observation(p, base_scene(base_points(seed=7)))
    after = read_observation(p)
    np.testing.assert_array_equal(after.rest_points, before.rest_points)
    np.testing.assert_array_equal(after.observed.points, before.observed.points)
    assert _leftovers(tmp_path) == []


def test_save_model_failing_midway_keeps_previous_model(tmp_path, monkeypatch, fitted_model):
    import torch

    from gdgen.fit import load_model, save_model

    res, scene = fitted_model
    p = tmp_path / "model.pt"
    save_model(p, res, scene)
    real_save = torch.save

    def partial_save(obj, f, *a, **k):  # writes half a file, then the process "dies"
        real_save(obj, f, *a, **k)
        with open(f, "r+b") as fh:
            fh.truncate(os.path.getsize(f) // 2)
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", partial_save)
    with pytest.raises(KeyboardInterrupt):
        save_model(p, res, scene)
    monkeypatch.setattr(torch, "save", real_save)
    back = load_model(p, scene)
    np.testing.assert_array_equal(back.E, res.E)
    assert _leftovers(tmp_path) == []


def test_comparison_json_write_is_atomic(tmp_path):
    from gdcore.io import write_json_atomic

    p = tmp_path / "results.json"
    write_json_atomic(p, {"a": 1})

    class Unprintable:
        def __str__(self):
            raise RuntimeError("cannot serialise (simulated)")

    with pytest.raises(RuntimeError):
        write_json_atomic(p, {"a": 2, "bad": Unprintable()})
    assert json.loads(p.read_text()) == {"a": 1}
    assert _leftovers(tmp_path) == []


def test_stress_outputs_are_atomic(tmp_path, monkeypatch):
    """scripts/stress.py writes its tables with gdcore.io.write_text_atomic: a failing write
    keeps the old table."""
    from gdcore.io import write_text_atomic

    p = tmp_path / "stress.md"
    write_text_atomic(str(p), "old table\n")

    real_open = open

    def bad_open(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        if "w" in mode and os.path.basename(str(path)).startswith(".tmp-"):
            f.write("half a tab")
            f.close()
            raise OSError("disk full (simulated)")
        return f

    monkeypatch.setattr("builtins.open", bad_open)
    with pytest.raises(OSError):
        write_text_atomic(str(p), "new table\n")
    monkeypatch.setattr("builtins.open", real_open)
    assert p.read_text() == "old table\n"


# ---------------------------------------------------------------------------- compare.py
def _compare(args, cwd, timeout=300):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.join(ROOT, "tests", "reliability"), ROOT]))
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "compare.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_compare_keeps_finished_methods_and_never_writes_nan(tmp_path):
    """One run: a good method, a worker that dies hard, a method returning NaN, then one that
    kills the runner itself. Everything finished before the kill is on disk, no NaN reached
    any file, and a rerun resumes from the cache."""
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    out = tmp_path / "run"
    methods = "toy_methods:FreeFall,toy_methods:WorkerDies,toy_methods:ReturnsNaN,toy_methods:KillsRunner"
    r = _compare(["--scene", scene, "--out", str(out), "--methods", methods], tmp_path)
    assert r.returncode != 0  # the runner was killed part-way
    res = json.loads((out / "results.json").read_text())  # rewritten after every method
    ff = res["methods"]["toy_methods:FreeFall"]
    assert ff["status"] == "ok" and ff["segments"]["observed"]["chamfer"] < 1e-10
    dies = res["methods"]["toy_methods:WorkerDies"]
    assert dies["status"] == "failed" and "code 3" in dies["reason"]
    nan = res["methods"]["toy_methods:ReturnsNaN"]
    assert nan["segments"]["observed"]["status"] == "ok"
    assert nan["segments"]["future"]["status"] == "failed" and "non-finite" in nan["segments"]["future"]["reason"]
    assert "toy_methods:KillsRunner" not in res["methods"]
    # the finished methods' predictions are on disk; read_observation rejects any NaN
    assert read_observation(out / "predictions" / "toy_methods_FreeFall.h5").future is not None
    pred = read_observation(out / "predictions" / "toy_methods_ReturnsNaN.h5")
    assert pred.observed is not None and pred.future is None

    def no_nan(tok):
        raise AssertionError(f"{tok} in results.json")

    json.loads((out / "results.json").read_text(), parse_constant=no_nan)
    # resume: the finished method comes from its cache, the failed one is rerun
    r = _compare(["--scene", scene, "--out", str(out), "--methods", "toy_methods:FreeFall,toy_methods:WorkerDies"],
                 tmp_path)
    assert r.returncode == 1, r.stderr  # the table is incomplete: WorkerDies died again
    res = json.loads((out / "results.json").read_text())
    assert res["methods"]["toy_methods:FreeFall"].get("cached") is True
    assert not res["methods"]["toy_methods:WorkerDies"].get("cached")
    assert "worker exited with code 3" in (out / "results.md").read_text()


# ---------------------------------------------------------------------------- model files
def test_model_records_config_version_fingerprint(tmp_path, fitted_model):
    import torch

    from gdgen.fit import save_model
    from gdgen.fit.model_io import FORMAT_VERSION

    res, scene = fitted_model
    p = tmp_path / "m.pt"
    save_model(p, res, scene)
    d = torch.load(p, weights_only=True)
    assert d["version"] == FORMAT_VERSION and d["fingerprint"] == scene.fingerprint()
    assert d["config"]["steps_stage1"] == 2 and d["scene_name"] == scene.name


def test_model_refuses_wrong_scene(tmp_path, fitted_model):
    from gdgen.fit import load_model, save_model

    res, scene = fitted_model
    p = tmp_path / "m.pt"
    save_model(p, res, scene)
    other = base_scene(base_points(seed=1))  # same name, different geometry
    with pytest.raises(ValueError) as ei:
        load_model(p, other)
    msg = str(ei.value)
    assert "\n" not in msg and str(p) in msg and scene.fingerprint() in msg and other.fingerprint() in msg
    assert "refit" in msg
    assert load_model(p, scene).fingerprint == scene.fingerprint()


def test_fitted_baseline_refuses_wrong_scene():
    from gdcore.methods import get_method

    m = get_method("physgaussian")
    fitted = m.fit(base_scene(), {"preset": "quick"}, 0)
    with pytest.raises(ValueError, match="another scene"):
        m.rollout(fitted, base_scene(base_points(seed=1)), "observed")


@pytest.mark.parametrize("damage", ["truncate", "garbage"])
def test_corrupt_model_file_is_one_clear_error(tmp_path, fitted_model, damage):
    from gdgen.fit import load_model, save_model

    res, scene = fitted_model
    p = tmp_path / "m.pt"
    save_model(p, res, scene)
    if damage == "truncate":
        with open(p, "r+b") as f:
            f.truncate(1000)
    else:
        p.write_bytes(b"not a model")
    with pytest.raises(ValueError) as ei:
        load_model(p, scene)
    assert str(p) in str(ei.value) and "\n" not in str(ei.value)
