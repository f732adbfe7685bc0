"""Faults in the comparison runner's directory: every run ends with the right table or a clear
error, never a silently wrong one.

Damaged cache files (truncated, bit-flipped, deleted), entries made by other code or for other
scene content, workers killed or out of disk at seeded random points, a snapshot renderer that
raises, SIGTERM to the runner, two runs on one directory. The methods are the light toys of
``toy_methods`` (FreeFall is the exact ballistic solution, so a right row has zero error)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from badinputs import base_points, base_scene, write_base_h5
from gdcore import comparison
from gdcore.cache import Entry
from gdcore.provenance import source_files
from scenes.observation import read_observation, write_observation

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
FF = "toy_methods:FreeFall"


@pytest.fixture(scope="module")
def worker_env():
    """Workers are processes: they find the toy methods through PYTHONPATH."""
    old = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), str(ROOT)])
    yield
    if old is None:
        os.environ.pop("PYTHONPATH")
    else:
        os.environ["PYTHONPATH"] = old


def _run(scene, out, methods=(FF,), variants=None, **kw):
    lines: list[str] = []
    res = comparison.run_comparison(str(scene), list(methods), out, progress=False, snapshots=kw.pop("snapshots", False),
                                    variants=variants, log=lines.append, **kw)
    return res, lines


def _assert_exact_freefall(row):
    """The toy is the exact solution: every segment scores zero (a stale or corrupted row would not)."""
    assert row["status"] == "ok"
    for seg in ("observed", "future", "novel"):
        assert row["segments"][seg]["status"] == "ok"
        assert row["segments"][seg]["chamfer"] < 1e-12 and row["segments"][seg]["l2"] < 1e-6


def _assert_entry_intact(out, tag, row):
    rec, why = Entry(out, comparison._safe(tag)).read(row["cache_key"])
    assert why is None and rec["segments"] == {k: v for k, v in row["segments"].items()}
    pred = read_observation(Path(out) / "predictions" / f"{comparison._safe(tag)}.h5")
    assert pred.observed.points.shape == (5, 64, 3)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, worker_env):
    """(scene path, run directory, results) of one clean FreeFall run."""
    d = tmp_path_factory.mktemp("ref")
    scene = write_base_h5(str(d / "fall.h5"))
    res, _ = _run(scene, d / "run")
    _assert_exact_freefall(res["methods"][FF])
    return Path(scene), d / "run", res


# ---------------------------------------------------------------------------- damaged files
def _flip_bit(path: Path, seed: int) -> None:
    data = bytearray(path.read_bytes())
    rng = np.random.default_rng(seed)
    i = int(rng.integers(len(data)))
    data[i] ^= 1 << int(rng.integers(8))
    path.write_bytes(bytes(data))


def _edit_a_number(path: Path) -> None:
    """A bit flip that keeps result.json valid JSON: one digit of a score changes."""
    text = path.read_text()
    i = text.index('"rollout_time_s": ') + len('"rollout_time_s": ')
    j = next(k for k in range(i, len(text)) if text[k] in "123456789")
    path.write_text(text[:j] + str(int(text[j]) % 9 + 1) + text[j + 1:])


_NPZ = "methods/toy_methods_FreeFall/predictions.npz"
_H5 = "predictions/toy_methods_FreeFall.h5"
_RES = "methods/toy_methods_FreeFall/result.json"
_DAMAGE = {
    # case: (damage(run_dir), the file the miss must name, what it must say)
    "npz_truncated": (lambda d: os.truncate(d / _NPZ, 1000), _NPZ, "truncated or corrupted"),
    "npz_truncated_and_predictions_deleted": (
        lambda d: (os.truncate(d / _NPZ, 1000), shutil.rmtree(d / "predictions")), "toy_methods_FreeFall", ""),
    "npz_bit_flip": (lambda d: _flip_bit(d / _NPZ, 1), _NPZ, "sha256"),
    "h5_bit_flip": (lambda d: _flip_bit(d / _H5, 2), _H5, "sha256"),
    "h5_deleted": (lambda d: os.remove(d / _H5), _H5, "missing"),
    "result_truncated": (lambda d: os.truncate(d / _RES, 200), _RES, "unreadable"),
    "result_number_edited": (lambda d: _edit_a_number(d / _RES), _RES, "does not match its recorded sha256"),
    "result_without_checksum": (
        lambda d: (d / _RES).write_text(json.dumps({k: v for k, v in json.loads((d / _RES).read_text()).items()
                                                    if k != "record_sha256"})), _RES, "no checksum"),
}


@pytest.mark.parametrize("case", list(_DAMAGE))
def test_damaged_entry_is_recomputed_and_said(case, reference, tmp_path):
    scene, ref_dir, ref = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    damage, file, why = _DAMAGE[case]
    damage(out)
    res, lines = _run(scene, out)
    row = res["methods"][FF]
    assert row["cached"] is False, "a damaged entry was trusted"
    assert file in row["cache_miss"] and why in row["cache_miss"]
    msg = [ln for ln in lines if "not taken from the cache" in ln]
    assert len(msg) == 1 and file in msg[0]
    _assert_exact_freefall(row)
    assert row["segments"] == {k: {**v, "rollout_time_s": row["segments"][k]["rollout_time_s"]}
                               for k, v in ref["methods"][FF]["segments"].items()}
    _assert_entry_intact(out, FF, row)
    assert _H5 in res["outputs"]["written"] and res["outputs"]["from_cache"] == []
    # the repaired entry is trusted again, with the same numbers
    res2, lines2 = _run(scene, out)
    assert res2["methods"][FF]["cached"] is True and res2["methods"][FF]["segments"] == row["segments"]
    assert res2["outputs"]["from_cache"] == [_H5] and _H5 not in res2["outputs"]["written"]
    assert not any("not taken from the cache" in ln for ln in lines2)


def test_intact_entry_is_reused_with_its_flags(reference, tmp_path):
    scene, ref_dir, ref = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    res, lines = _run(scene, out)
    row = res["methods"][FF]
    assert row["cached"] is True and "cache_miss" not in row and lines == []
    assert row["segments"] == ref["methods"][FF]["segments"]
    assert row["code_version"] == ref["methods"][FF]["code_version"]
    md = (out / "results.md").read_text()
    assert f"| {row['code_version']} | yes |" in md
    assert f"| {ref['methods'][FF]['code_version']} | no |" in comparison.results_markdown(ref)


# ---------------------------------------------------------------------------- other code, other scene
def test_entry_of_another_package_version_is_recomputed(reference, tmp_path, monkeypatch):
    scene, ref_dir, ref = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    monkeypatch.setattr("gdcore.provenance.package_version", lambda: "99.0.0")
    res, _ = _run(scene, out)
    row = res["methods"][FF]
    assert row["cached"] is False and "computed by other code" in row["cache_miss"]
    assert "version 0" in row["cache_miss"] and "-> 99.0.0" in row["cache_miss"]
    assert row["code_version"].startswith("99.0.0+") and res["provenance"]["version"] == "99.0.0"
    _assert_exact_freefall(row)


def test_entry_of_changed_source_is_recomputed(tmp_path, worker_env, monkeypatch):
    """Edit the method's module, add a file to its package, edit a module it imports: each
    invalidates the entry and the miss names the file; untouched code is taken from the cache."""
    src = tmp_path / "src"
    (src / "toypkg").mkdir(parents=True)
    (src / "toypkg" / "__init__.py").write_text("")
    (src / "toypkg" / "method.py").write_text("from toyhelper import G\nfrom toy_methods import FreeFall as Base\n\n\n"
                                             "class Fall(Base):\n    g_scale = G\n")
    (src / "toyhelper.py").write_text("G = 1.0\n")
    (src / "unrelated.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(src))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(src), str(HERE), str(ROOT)]))
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    out, m = tmp_path / "run", "toypkg.method:Fall"
    first, _ = _run(scene, out, [m])
    _assert_exact_freefall(first["methods"][m])
    assert first["methods"][m]["cached"] is False
    steps = [
        ("toypkg/method.py", lambda: (src / "toypkg" / "method.py").write_text(
            (src / "toypkg" / "method.py").read_text() + "# a local change\n"), "changed"),
        ("toypkg/extra.py", lambda: (src / "toypkg" / "extra.py").write_text("Y = 2\n"), "added"),
        ("toyhelper.py", lambda: (src / "toyhelper.py").write_text("G = 1.0  # same value, other code\n"), "changed"),
    ]
    labels = {first["methods"][m]["code_version"]}
    for name, edit, how in steps:
        edit()
        res, lines = _run(scene, out, [m])
        row = res["methods"][m]
        assert row["cached"] is False and "computed by other code" in row["cache_miss"]
        assert f"{how}: " in row["cache_miss"] and name in row["cache_miss"], row["cache_miss"]
        assert any(name in ln for ln in lines)
        labels.add(row["code_version"])
        _assert_exact_freefall(row)
    assert len(labels) == 4  # every edit is another code version
    (src / "unrelated.py").write_text("X = 2\n")  # not imported by the method: still cached
    res, _ = _run(scene, out, [m])
    assert res["methods"][m]["cached"] is True


def test_source_files_follow_the_method_package_and_its_imports():
    gd = {p.relative_to(ROOT).as_posix() for p in source_files("gdgen.method")}
    assert {"gdgen/method.py", "gdgen/sim/reduced_solver.py", "gdcore/methods.py", "gdcore/metrics.py",
            "scenes/scene.py"} <= gd
    assert not any(p.startswith("baselines/") for p in gd)  # gdgen never imports baselines
    assert {p for p in os.listdir(ROOT / "gdgen") if p.endswith(".py")} <= {p.split("/")[1] for p in gd
                                                                            if p.count("/") == 1 and p.startswith("gdgen/")}
    sg = {p.relative_to(ROOT).as_posix() for p in source_files("baselines.spring_mass")}
    assert {"baselines/spring_mass/solver.py", "baselines/spring_mass/spring_gaus.py", "gdcore/runtime.py"} <= sg
    assert not any(p.startswith(("gdgen/", "baselines/mpm/")) for p in sg)
    simp = {p.relative_to(ROOT).as_posix() for p in source_files("baselines.simplicits")}
    assert "gdgen/sim/reduced_solver.py" in simp  # Simplicits reuses the reduced solver
    # through a namespace package (tests/ has no __init__.py), as the worker imports it
    toy = {p.relative_to(ROOT).as_posix() for p in source_files("toy_method", search_path=[str(ROOT / "tests" / "compare"),
                                                                                          str(ROOT)])}
    assert {"tests/compare/toy_method.py", "tests/reliability/toy_methods.py", "gdcore/methods.py"} <= toy
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        source_files("no_such_module")


def test_entry_for_other_scene_content_is_recomputed(tmp_path, worker_env):
    """Same name and rest geometry (same fingerprint), other trajectories: not the cached row."""
    p = tmp_path / "fall.h5"
    write_base_h5(str(p))
    out = tmp_path / "run"
    first, _ = _run(p, out)
    _assert_exact_freefall(first["methods"][FF])
    s = read_observation(p)
    s.future.points = s.future.points + np.array([0.05, 0.0, 0.0])  # the object was pushed afterwards
    write_observation(p, s)
    res, _ = _run(p, out)
    row = res["methods"][FF]
    assert row["cached"] is False and "another scene content" in row["cache_miss"]
    assert "fingerprint" not in row["cache_miss"] and "file_sha256" in row["cache_miss"]
    assert row["segments"]["future"]["l2"] > 0.01  # scored against the new ground truth
    assert row["segments"]["future"]["l2"] == pytest.approx(0.05 / s.bbox_diag, rel=1e-6)


# ---------------------------------------------------------------------------- killed workers
def test_workers_killed_or_out_of_disk_at_random_points(tmp_path, worker_env):
    """Worker faults at seeded random points (fit, rollouts, before/after each file commit):
    the run either has the exact row (the fault came after the commit) or a failed row with
    the reason, leaves nothing a later run trusts, and the rerun computes the exact row."""
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    rng = np.random.default_rng(20261217)
    n_events = 1 + 3 + 2 * 3  # fit, three rollouts, before/after each of three commits
    # one point in the method (fit, rollouts), two in the writing of the entry (4 .. 9)
    points = np.array([rng.integers(0, 4), *rng.choice(np.arange(4, n_events), size=2, replace=False)])
    faults = rng.permutation(["kill", "enospc", "kill"])  # both kinds, in a seeded order
    for i, (k, fault) in enumerate(zip(points.tolist(), faults.tolist())):
        out = tmp_path / f"run{i}"
        tag = "faulty"
        v = [(tag, "toy_methods:DiesOnce", {"die_at": int(k), "fault": str(fault), "marker": str(tmp_path / f"m{i}")})]
        res, _ = _run(scene, out, methods=(), variants=v)
        row = res["methods"][tag]
        incomplete = comparison.incomplete_rows(res)
        if k == n_events - 1:  # after result.json was committed: the entry is whole and kept
            _assert_exact_freefall(row)
            assert incomplete == {}
        else:
            want = "code -9" if fault == "kill" else ("No space left" if k < 4 else "code 1")
            assert want in incomplete.get(tag, ""), (k, fault, incomplete)
            if row["status"] == "failed":  # nothing half-done left beside the failed row
                assert row["files"] == {} and not (out / "predictions" / "faulty.h5").exists()
            else:  # a rollout hit the full disk: that cell is "-" with the reason, the row is retried
                assert 1 <= k <= 3 and fault == "enospc"
                seg = ("observed", "future", "novel")[k - 1]
                assert row["segments"][seg]["status"] == "failed" and not row["segments"][seg]["diverged"]
        res2, _ = _run(scene, out, methods=(), variants=v)
        row2 = res2["methods"][tag]
        _assert_exact_freefall(row2)
        assert row2["cached"] is (k == n_events - 1)
        if k != n_events - 1:  # the failed attempt is on record and was not served
            assert "the cached attempt failed" in row2["cache_miss"] and want in row2["cache_miss"]
        _assert_entry_intact(out, tag, row2)
        assert comparison.incomplete_rows(res2) == {}
        assert [f for f in os.listdir(out / "methods" / tag) if f.startswith(".tmp-")] == []


def test_sigterm_stops_the_worker_and_keeps_committed_rows(tmp_path):
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    log = tmp_path / "fit.log"
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(ROOT)]))
    cfg = json.dumps({"sleep_s": 300, "log": str(log)})
    proc = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "compare.py"), "--scene", scene, "--out", str(out),
                             "--methods", FF, "--no-snapshots", "--variant", f"slow=toy_methods:Sleeper:{cfg}"],
                            env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not (log.exists() and "start" in log.read_text()):
        assert proc.poll() is None and time.time() - t0 < 240, "the slow worker never started"
        time.sleep(0.2)
    worker_pid = int(log.read_text().split()[1])
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "terminated (SIGTERM)" in err
    with pytest.raises(ProcessLookupError):  # the worker was stopped with the runner
        os.kill(worker_pid, 0)
    res = json.loads((out / "results.json").read_text())
    _assert_exact_freefall(res["methods"][FF])  # the committed row is kept
    assert "slow" not in res["methods"]
    assert Entry(out, "slow").read() == (None, None)  # nothing of the stopped method to trust
    assert "end" not in log.read_text()


def test_two_concurrent_runs_compute_each_method_once(tmp_path):
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(ROOT)]))
    logs = {t: tmp_path / f"{t}.log" for t in ("a", "b")}
    args = ["--scene", scene, "--out", str(out), "--methods", "", "--no-snapshots"]
    for t in logs:
        args += ["--variant", f"{t}=toy_methods:Sleeper:" + json.dumps({"sleep_s": 3, "log": str(logs[t])})]
    procs = [subprocess.Popen([sys.executable, str(ROOT / "scripts" / "compare.py"), *args], env=env, cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=400) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    for t, path in logs.items():
        events = path.read_text().split()
        assert events.count("start") == 1 and events.count("end") == 1, f"{t} was fitted {events.count('start')} times"
    final = json.loads((out / "results.json").read_text())
    for t in logs:
        _assert_exact_freefall(final["methods"][t])
        _assert_entry_intact(out, t, final["methods"][t])
    # each row computed by exactly one of the two runs; the other one reused it
    tables = [o[0] for o in outs]
    for t in logs:
        flags = [next(ln for ln in tab.splitlines() if ln.startswith(f"| {t} |")).rstrip(" |").split("| ")[-1]
                 for tab in tables]
        assert sorted(flags) == ["no", "yes"], flags


# ---------------------------------------------------------------------------- report outputs
def test_failing_snapshot_renderer_is_a_warning_and_the_exit_code_follows_the_table(reference, tmp_path, monkeypatch,
                                                                                     capsys):
    scene, ref_dir, _ = reference
    out = tmp_path / "run"
    shutil.copytree(ref_dir, out)
    (out / "snapshots.png").write_bytes(b"an older picture")

    def broken(*a, **k):
        raise RuntimeError("EGL context lost (simulated)")

    monkeypatch.setattr("gdcore.snapshots.snapshot_grid", broken)
    rc = comparison.main(["--scene", str(scene), "--out", str(out), "--methods", FF])
    cap = capsys.readouterr()
    assert rc == 0  # the table is complete; the picture is a report artefact
    warn = [ln for ln in cap.err.splitlines() if ln.startswith("warning: snapshots.png")]
    assert len(warn) == 1 and "RuntimeError: EGL context lost (simulated)" in warn[0]
    wrote = next(ln for ln in cap.out.splitlines() if ln.startswith("wrote "))
    assert "snapshots.png" not in wrote and "predictions/" not in wrote
    assert f"kept from the cache (written by an earlier run, checksums verified): {_H5}" in cap.out
    assert "not written: snapshots.png (not rendered: RuntimeError: EGL context lost" in cap.out
    assert not (out / "snapshots.png").exists()  # the older picture does not stand beside the new table
    res = json.loads((out / "results.json").read_text())
    assert res["snapshots"].startswith("not rendered: RuntimeError") and "snapshots.png" in res["outputs"]["skipped"]

    shown = {}

    def fake_grid(rows, path, **k):  # a renderer that works: what it was given, and a file
        shown.update(rows)
        Path(path).write_bytes(b"png")

    monkeypatch.setattr("gdcore.snapshots.snapshot_grid", fake_grid)
    rc = comparison.main(["--scene", str(scene), "--out", str(out), "--methods", f"{FF},toy_methods:WorkerDies"])
    cap = capsys.readouterr()
    assert rc == 1 and "incomplete table: 1 row(s)" in cap.err and "toy_methods:WorkerDies" in cap.err
    wrote = next(ln for ln in cap.out.splitlines() if ln.startswith("wrote "))
    assert wrote.endswith("results.json, results.md, snapshots.png") and (out / "snapshots.png").read_bytes() == b"png"
    assert "not written: predictions/toy_methods_WorkerDies.h5 (failed: worker exited with code 3)" in cap.out
    s = read_observation(scene)
    assert set(shown) == {"ground truth", FF}  # the failed row has no picture
    np.testing.assert_allclose(shown[FF][0], s.observed.points[0], atol=1e-12)


def test_provenance_and_help(reference):
    _, _, res = reference
    prov = res["provenance"]
    assert set(prov) == {"command", "commit", "dirty", "version", "date", "machine"}
    assert datetime.strptime(prov["date"], "%Y-%m-%dT%H:%M:%SZ")
    arch, cores, cpu = prov["machine"].split(", ", 2)
    assert arch and cores == f"{os.cpu_count()} cores" and cpu
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    if head.returncode == 0:
        assert prov["commit"] == head.stdout.strip() and isinstance(prov["dirty"], bool)
    assert "versions" in res and "machine" in res  # the older fields stay
    row = res["methods"][FF]
    assert row["code_version"].startswith(prov["version"] + "+") and row["cached"] is False
    text = comparison.build_parser().format_help()
    for code in ("0 ", "1 ", "2 "):
        assert f"\n  {code}" in text
    assert "exit codes" in text and "incomplete" in text


def test_unknown_out_of_tree_method_is_bad_input(tmp_path, capsys):
    scene = write_base_h5(str(tmp_path / "fall.h5"))
    rc = comparison.main(["--scene", scene, "--out", str(tmp_path / "run"), "--methods", "no_such_module:X"])
    err = capsys.readouterr().err
    assert rc == 2 and "no_such_module" in err and len(err.strip().splitlines()) == 1


def test_scene_content_hash_sees_more_than_the_fingerprint():
    from gdcore.cache import scene_digest

    a, b = base_scene(), base_scene()
    b.observed.points = b.observed.points + 1e-9
    da, db = scene_digest(a), scene_digest(b)
    assert da["fingerprint"] == db["fingerprint"] and da["content_sha256"] != db["content_sha256"]
    assert scene_digest(base_scene(base_points(seed=1)))["fingerprint"] != da["fingerprint"]


def test_code_version_found_when_the_checkout_is_not_on_sys_path(tmp_path):
    """``python scripts/compare.py`` puts scripts/, not the checkout, first on sys.path; with a
    ``pip install -e`` checkout the packages are then found by the install's import finder only.
    The method's source files must be found the same way (the same files as from the checkout)."""
    root = Path(__file__).resolve().parents[2]
    expected = [str(p) for p in source_files("gdgen.method")]
    code = ("import json, sys\n"
            f"sys.path[:] = [p for p in sys.path if p not in ('', {str(root)!r})]\n"
            "import importlib.util\n"
            "spec = importlib.util.find_spec('gdgen')\n"
            f"if spec is None or not spec.origin.startswith({str(root)!r}): print('null'); raise SystemExit\n"
            "from gdcore.provenance import source_files\n"
            "print(json.dumps([str(p) for p in source_files('gdgen.method')]))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    found = json.loads(out.stdout)
    if found is None:
        pytest.skip("this checkout is not the installed one (not installed, or another checkout is)")
    assert found == expected
