"""The bad-input battery: every entry point answers bad input with ONE line naming the
file, the field and the expectation, and exit code 2 (no traceback unless ``--debug``).

Entry points: the loaders (``scenes.resolve.load_scene``, ``scenes.gaussians.read_gs_ply``),
``gdgen validate`` / ``gdgen fit`` (in-process through ``gdgen.cli.main``), ``scripts/compare.py``
(subprocess), and the method interface's ``fit(scene, config)`` for nonsense configs. The cases
and the error/accept decisions are in :mod:`badinputs`.

Entries marked ``xfail(strict=True)`` are known failures of code owned by other areas (listed
in the report); ``run=False`` where the failure mode is a full (slow) fit instead of an error.
"""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from badinputs import ACCEPT_CASES, CASES, ERROR_CASES, N, OBS_ERROR_CASES, base_points, base_scene, write_base_h5
from scenes.errors import SceneError

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

#: case id -> why it is a known failure of another area's code
KNOWN_LOADER_FAILURES = {
}


#: extra known failures of the command-line entry points (what a terminal shows)
KNOWN_CLI_FAILURES = dict(KNOWN_LOADER_FAILURES)


def _terminal_warnings():
    """Show warnings on stderr as a terminal would (pytest would otherwise collect them)."""
    import warnings

    cm = warnings.catch_warnings()
    cm.__enter__()
    warnings.simplefilter("default")
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    warnings.showwarning = lambda msg, cat, fn, ln, file=None, line=None: sys.stderr.write(
        warnings.formatwarning(msg, cat, fn, ln, line))
    return cm


def _param(cases, known=KNOWN_LOADER_FAILURES):
    out = []
    for c in cases:
        marks = [pytest.mark.xfail(strict=True, reason=known[c.id])] if c.id in known else []
        out.append(pytest.param(c, id=c.id, marks=marks))
    return out


def _assert_one_line(err: str, path: str, field: str):
    """stderr is exactly one line 'error: PATH: FIELD...' with no traceback."""
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, f"expected one error line, got:\n{err}"
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in err
    assert os.path.basename(path) in lines[0], lines[0]
    assert field in lines[0], f"field '{field}' not named in: {lines[0]}"


# ---------------------------------------------------------------------------- loaders
@pytest.mark.parametrize("case", _param(ERROR_CASES))
def test_loader_rejects_with_scene_error(case, tmp_path):
    from scenes.resolve import load_scene

    p = case.build(str(tmp_path))
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    msg = str(ei.value)
    assert "\n" not in msg and msg.startswith(str(p)) and case.field in msg, msg


@pytest.mark.parametrize("case", _param(ACCEPT_CASES))
def test_loader_accepts_valid_borderline_inputs(case, tmp_path):
    """Coplanar points (thin shell) and an open zero-volume mesh are valid inputs."""
    from scenes.resolve import load_scene

    s = load_scene(case.build(str(tmp_path)))
    assert s.n_points >= 2 and np.isfinite(s.rest_points).all()
    assert (s.volume > 0).all() and np.isfinite(s.volume).all() and (s.mass > 0).all()
    if case.id == "obj_no_volume":
        assert s.kind == "surface mesh" and not s.attrs["watertight"]


@pytest.mark.parametrize("case", [c for c in ERROR_CASES if c.id.startswith("gs_")], ids=lambda c: c.id)
def test_gs_reader_rejects_bad_splats(case, tmp_path):
    """read_gs_ply itself (used by the scene registry for splat scenes) names the splat field."""
    from scenes.gaussians import read_gs_ply

    p = case.build(str(tmp_path))
    with pytest.raises(SceneError) as ei:
        read_gs_ply(p)
    assert case.field in str(ei.value) and "\n" not in str(ei.value)


# ---------------------------------------------------------------------------- gdgen validate
@pytest.mark.parametrize("case", _param(ERROR_CASES, KNOWN_CLI_FAILURES))
def test_validate_cli_one_line_exit_2(case, tmp_path, capsys):
    from gdgen.cli import main

    p = case.build(str(tmp_path))
    cm = _terminal_warnings()
    try:
        rc = main(["validate", p])
    finally:
        cm.__exit__(None, None, None)
    out, err = capsys.readouterr()
    assert rc == 2
    _assert_one_line(err, p, case.field)


def test_validate_cli_keeps_going_and_debug_shows_traceback(tmp_path, capsys):
    """Several files: the good one is summarised, the bad one is one error line; --debug raises."""
    from gdgen.cli import main

    good = write_base_h5(str(tmp_path / "good.h5"))
    bad = next(c for c in CASES if c.id == "dt_nan").build(str(tmp_path))
    assert main(["validate", good, bad]) == 2
    out, err = capsys.readouterr()
    assert "N=64 points" in out and len(err.strip().splitlines()) == 1
    with pytest.raises(SceneError):
        main(["--debug", "validate", bad])


# ---------------------------------------------------------------------------- gdgen fit
@pytest.mark.parametrize("case", _param(OBS_ERROR_CASES))
def test_fit_cli_rejects_bad_observation(case, tmp_path, capsys):
    from gdgen.cli import main

    p = case.build(str(tmp_path))
    field = case.field
    if case.id == "wrong_extension":
        field = "<"  # the registry reports '<scene>' or '<file>' for a non-.h5 path
    rc = main(["fit", p, "--preset", "quick", "--out", str(tmp_path / "m.pt")])
    out, err = capsys.readouterr()
    assert rc == 2
    _assert_one_line(err, p, field)
    assert not (tmp_path / "m.pt").exists()


_FIT_ARG_CASES = [
    pytest.param(["--handles", "0"], "handles", id="J_zero"),
    pytest.param(["--handles", "-1"], "handles", id="J_negative"),
    pytest.param(["--handles", str(N + 5)], "handles", id="J_above_N"),
    pytest.param(["--steps", "-5"], "steps", id="steps_negative"),
    pytest.param(["--handles", "abc"], "handles", id="J_not_int"),
    pytest.param(["--preset", "bogus"], "preset", id="unknown_preset"),
]


@pytest.mark.parametrize("args,field", _FIT_ARG_CASES)
def test_fit_cli_rejects_nonsense_arguments(args, field, tmp_path, capsys):
    from gdgen.cli import main

    p = write_base_h5(str(tmp_path / "ok.h5"))
    try:
        rc = main(["fit", p, "--preset", "quick", "--out", str(tmp_path / "m.pt"), *args])
    except SystemExit as e:  # argparse's own usage errors exit 2 with 'error: argument ...'
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == 2
    last = [ln for ln in err.splitlines() if ln.strip()][-1]
    assert "error" in last and field in last and "Traceback" not in err, err
    assert not (tmp_path / "m.pt").exists()


def test_cli_internal_error_is_one_line_without_traceback(monkeypatch, capsys):
    """An unexpected exception in a subcommand is one line (exit 1) unless --debug."""
    import gdgen.cli as cli

    def boom(args):
        raise RuntimeError("simulated internal failure")

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    sub = next(a for a in parser._actions if a.dest == "command")
    sub.choices["validate"].set_defaults(func=boom)
    assert cli.main(["validate", "x.h5"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "RuntimeError: simulated internal failure" in err and "Traceback" not in err
    with pytest.raises(RuntimeError):
        cli.main(["--debug", "validate", "x.h5"])


# ---------------------------------------------------------------------------- compare.py
_COMPARE_CASES = ["missing_file", "corrupt_h5", "dt_nan", "observed_N_mismatch", "wrong_extension"]


def _compare(args, cwd):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([os.path.join(ROOT, "tests", "reliability"), ROOT]))
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "compare.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("cid", _COMPARE_CASES)
def test_compare_rejects_bad_scene(cid, tmp_path):
    case = next(c for c in CASES if c.id == cid)
    p = case.build(str(tmp_path))
    r = _compare(["--scene", p, "--methods", "physgaussian", "--quick", "--out", str(tmp_path / "run")], tmp_path)
    assert r.returncode == 2, r.stderr
    _assert_one_line(r.stderr, p, case.field if cid != "wrong_extension" else "<")
    assert not (tmp_path / "run" / "results.json").exists()


def test_compare_rejects_unknown_method_and_scene_name(tmp_path):
    r = _compare(["--scene", "no_such_scene", "--methods", "physgaussian"], tmp_path)
    assert r.returncode == 2 and "no_such_scene" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    p = write_base_h5(str(tmp_path / "ok.h5"))
    r = _compare(["--scene", p, "--methods", "physgaussian,bogus"], tmp_path)
    assert r.returncode == 2 and "bogus" in r.stderr and "Traceback" not in r.stderr


# ---------------------------------------------------------------------------- method configs
#: (method, config overrides, word the ValueError must contain); the fit must refuse the
#: config up front with ValueError (not run, not crash with another exception type)
_CONFIG_CASES = [
    ("gdgen", {"bogus": 1}, "bogus", None),
    ("gdgen", {"solver": {"bogus": 1}}, "bogus", None),
    ("gdgen", {"fit": {"n_handles": -2}}, "n_handles", None),
    ("gdgen", {"fit": {"lr": -1.0}}, "lr", None),
    ("simplicits", {"bogus": 1}, "bogus", None),
    ("physgaussian", {"bogus": 1}, "bogus", None),
    ("physgaussian", {"E": -1.0}, "E", None),
    ("physgaussian", {"nu": 0.7}, "nu", None),
    ("physgaussian", {"max_substeps": 0}, "max_substeps", None),
    ("spring_gaus", {"bogus": 1}, "bogus", None),
    ("spring_gaus", {"k_springs": 0}, "k_springs", None),
    ("spring_gaus", {"max_substeps": -1}, "max_substeps", None),
]


def _SLOW_FAILURE(method, config) -> bool:
    """Known failures that only surface after a full fit (seconds): not run while they fail."""
    return method == "gdgen" and ("solver" in config or "lr" in config.get("fit", {}))


@pytest.mark.parametrize("method,config,word", [
    pytest.param(m, c, w, id=f"{m}-{'-'.join(map(str, c))}-{w}",
                 marks=[pytest.mark.xfail(strict=True, reason=why, run=not _SLOW_FAILURE(m, c))] if why else [])
    for m, c, w, why in _CONFIG_CASES])
def test_method_rejects_nonsense_config(method, config, word):
    from gdcore.methods import get_method

    with pytest.raises(ValueError) as ei:
        get_method(method).fit(base_scene(), {"preset": "quick", **config}, 0)
    assert word in str(ei.value)


#: nonsense budgets (each used to run a full fit instead of failing)
@pytest.mark.parametrize("method,config", [("gdgen", {"fit": {"n_handles": 0}}),
                                           ("gdgen", {"fit": {"steps_stage1": -5}}),
                                           ("physgaussian", {"n_grid": -3}), ("spring_gaus", {"iters": -1}),
                                           ("spring_gaus", {"n_nodes": 0})])
def test_method_rejects_nonsense_budgets(method, config):
    from gdcore.methods import get_method

    with pytest.raises(ValueError):
        get_method(method).fit(base_scene(), {"preset": "quick", **config}, 0)


# ---------------------------------------------------------------------------- gdgen simulate
def _simulate_cases(d, model, scene):
    """(id, argv after 'simulate', field, xfail reason or None)."""
    from scenes.observation import write_observation

    other = os.path.join(d, "other.h5")
    write_observation(other, base_scene(base_points(seed=1)))
    np.save(os.path.join(d, "short_mask.npy"), np.ones(10, bool))
    with open(os.path.join(d, "junk.pt"), "wb") as f:
        f.write(b"junk")
    return [
        ("missing_model", [os.path.join(d, "missing.pt"), "--scene", scene], "missing.pt", None),
        ("corrupt_model", [os.path.join(d, "junk.pt"), "--scene", scene], "junk.pt",
         "gdgen.fit.model_io.load_model: a corrupt model file is an internal error (struct.error), not a clear one"),
        ("wrong_scene", [model, "--scene", other], "fingerprint", None),
        ("missing_scene", [model, "--scene", os.path.join(d, "missing.h5")], "missing.h5", None),
        ("mask_wrong_length", [model, "--scene", scene, "--on", os.path.join(d, "short_mask.npy"),
                               "--force", "1", "0", "0"], "mask", None),
        ("bad_on_spec", [model, "--scene", scene, "--on", "bogus", "--force", "1", "0", "0"], "--on", None),
        ("part_without_parts", [model, "--scene", scene, "--on", "part:99", "--force", "1", "0", "0"], "part", None),
        ("gravity_nan", [model, "--scene", scene, "--gravity", "nan", "0", "0"], "gravity",
         None),
        ("force_inf", [model, "--scene", scene, "--force", "inf", "0", "0"], "force",
         None),
        ("frames_negative", [model, "--scene", scene, "--frames", "-3"], "frames",
         None),
        ("stiffness_negative", [model, "--scene", scene, "--stiffness-scale", "-1"], "stiffness",
         None),
        ("damping_negative", [model, "--scene", scene, "--damping", "-1"], "damping",
         None),
    ]


_SIM_IDS = ["missing_model", "corrupt_model", "wrong_scene", "missing_scene", "mask_wrong_length", "bad_on_spec",
            "part_without_parts", "gravity_nan", "force_inf", "frames_negative", "stiffness_negative",
            "damping_negative"]
_SIM_XFAIL: set = set()


@pytest.mark.parametrize("cid", [pytest.param(c, marks=[pytest.mark.xfail(strict=True, reason="see _simulate_cases")]
                                              if c in _SIM_XFAIL else []) for c in _SIM_IDS])
def test_simulate_cli_rejects_bad_input(cid, model_file, tmp_path, capsys):
    from gdgen.cli import main

    model, scene = model_file
    case = next(c for c in _simulate_cases(str(tmp_path), model, scene) if c[0] == cid)
    _, argv, field, _ = case
    out_dir = tmp_path / "out"
    rc = main(["simulate", *argv, "--preset", "quick", "--no-snapshot", "--out", str(out_dir)])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip() and ln.startswith("error")]
    assert rc == 2 and len(lines) == 1 and field in lines[0] and "Traceback" not in err, err
    assert not out_dir.exists() or not any(out_dir.iterdir())  # nothing half-written


# ---------------------------------------------------------------------------- splat scenes
@pytest.mark.parametrize("bad", ["missing_ply", "centres_differ", "nan_opacity"])
def test_registry_splat_scene_with_bad_ply(bad, tmp_path):
    """An observation naming its 3DGS PLY (attrs gs_ply): a missing or inconsistent PLY is one
    SceneError naming the PLY (scenes.resolve.load_scene, used by fit, simulate, validate and compare)."""
    import h5py

    from badinputs import _gs_ply, _set_first
    from scenes.resolve import load_scene

    p = write_base_h5(str(tmp_path / "gs.h5"))
    if bad == "missing_ply":
        ply = str(tmp_path / "missing.ply")
    elif bad == "centres_differ":
        ply = _gs_ply("shifted", lambda a: a.__setitem__("x", a["x"] + 1.0))(str(tmp_path))
    else:
        ply = _gs_ply("nanop", _set_first("opacity", np.nan))(str(tmp_path))
    with h5py.File(p, "r+") as f:
        f.attrs["representation"] = "gaussians"
        f.attrs["gs_ply"] = os.path.basename(ply)
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    assert os.path.basename(ply) in str(ei.value) and "\n" not in str(ei.value)
