"""Distribution tables over a scene suite (gdcore.suite): ratios to the best trivial predictor,
medians and worst values per family, failure accounting, resume and slicing.

A tiny suite of three synthetic falling point clouds in two families; the toy methods below
run in the runner's worker processes (this module is importable there as ``test_suite``)."""
import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from gdcore.methods import Diverged, NotApplicable
from gdcore.metrics import chamfer_sequence
from gdcore.suite import Suite, get_suite, register_suite, run_suite, select_specs
from scenes.scene import Segment, make_scene
from tests.reliability.toy_methods import FreeFall

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
HERE = os.path.dirname(os.path.abspath(__file__))

DT = 1.0 / 30.0
N_OBS, N_FUT, N_NOV = 8, 4, 6
NOVEL_PUSH = np.array([2.0, 0.0, 0.0])  # m/s^2 of extra acceleration in the novel ground truth


# --------------------------------------------------------------------------- toy methods (run in workers)
class Half(FreeFall):
    """Ballistic fall under half the gravity: x = x0 + g t^2 / 4 (a wrong but finite prediction)."""

    name = "half"

    def rollout(self, fitted, scene, segment):
        x = super().rollout(fitted, scene, segment)
        return scene.rest_points[None] + 0.5 * (x - scene.rest_points[None])


class Flaky(FreeFall):
    """The exact ballistic fall, except: it crashes fitting tiny/slide-crash, and on tiny/drop-b
    its future rollout diverges and its novel rollout does not apply."""

    name = "flaky"

    def fit(self, scene, config=None, seed=0):
        if scene.name == "tiny/slide-crash":
            raise RuntimeError("boom")
        return super().fit(scene, config, seed)

    def rollout(self, fitted, scene, segment):
        if scene.name == "tiny/drop-b" and segment == "future":
            raise Diverged("toy: energy blew up")
        if scene.name == "tiny/drop-b" and segment == "novel":
            raise NotApplicable("toy: no forces")
        return super().rollout(fitted, scene, segment)


HALF, FLAKY = "test_suite:Half", "test_suite:Flaky"


# --------------------------------------------------------------------------- the tiny suite
class Spec:
    def __init__(self, name, family, seed, n, size, gravity):
        self.name, self.family, self.seed, self.representation = name, family, seed, "points"
        self.n, self.size, self.gravity = n, size, np.asarray(gravity, float)


SPECS = [Spec("tiny/drop-a", "drop", 0, 40, 0.10, (0, 0, -9.81)),
         Spec("tiny/drop-b", "drop", 1, 50, 0.15, (0, 0, -9.81)),
         Spec("tiny/slide-crash", "slide", 2, 40, 0.10, (3.0, 0, -9.0)),
         Spec("tiny/slide-broken", "slide", 3, 40, 0.10, (3.0, 0, -9.0))]


def _f32(a):
    """Values the observation file stores exactly (it keeps points as float32)."""
    return np.asarray(a, np.float32).astype(np.float64)


def build(name, force=False):
    """Ballistic fall of a random box of points: observed from rest, future continuing it, and a
    novel run with an extra push the toys do not model."""
    sp = {s.name: s for s in SPECS}[name]
    if name == "tiny/slide-broken":
        raise ValueError("tiny: this scene cannot be built")
    rng = np.random.default_rng(sp.seed)
    pts = _f32(rng.uniform(-sp.size, sp.size, size=(sp.n, 3)) + [0, 0, 1.0])
    g = sp.gravity
    fall = lambda t, a: _f32(pts[None] + 0.5 * a[None, None] * t[:, None, None] ** 2)  # noqa: E731
    t_obs, t_fut, t_nov = np.arange(N_OBS) * DT, (N_OBS + np.arange(N_FUT)) * DT, np.arange(N_NOV) * DT
    s = make_scene(name, "points", pts, dt=DT, gravity=g,
                   observed=Segment(time=t_obs, gravity=g, points=fall(t_obs, g)),
                   future=Segment(time=t_fut, gravity=g, points=fall(t_fut, g)))
    # novel: a total force M * push on all points adds the acceleration push to gravity
    s.novel = Segment(time=t_nov, gravity=g, points=fall(t_nov, g + NOVEL_PUSH), force=NOVEL_PUSH * s.total_mass,
                      force_mask=np.ones(sp.n, bool))
    return s


TINY = Suite("tiny", specs=lambda: list(SPECS), load=build)


def _half_prediction(scene, seg_name):
    """What Half predicts: x0 + g t^2 / 4 with t from the segment start (future: absolute)."""
    seg = scene.segment(seg_name)
    t = seg.time if seg_name == "future" else seg.time - seg.time[0]
    return scene.rest_points[None] + 0.25 * np.asarray(seg.gravity)[None, None] * t[:, None, None] ** 2


def _by_hand(name, seg_name):
    """(ratio of Half, best trivial name) recomputed from the Chamfers of the predictions."""
    s = build(name)
    gt, d = list(s.segment(seg_name).points), s.bbox_diag
    T = len(gt)
    triv = {"static_rest": chamfer_sequence([s.rest_points] * T, gt, d)}
    if seg_name == "future":
        triv["hold_last"] = chamfer_sequence([s.observed.points[-1]] * T, gt, d)
    best = min(triv, key=triv.get)
    return chamfer_sequence(list(_half_prediction(s, seg_name)), gt, d) / triv[best], best


@pytest.fixture(scope="module")
def suite_run(tmp_path_factory):
    """The tiny suite run once with both toys (6 worker runs; one scene cannot be built), then
    resumed (1 worker: the crash is retried)."""
    mp = pytest.MonkeyPatch()
    mp.setenv("PYTHONPATH", os.pathsep.join([HERE, ROOT]))
    register_suite(TINY)
    out = tmp_path_factory.mktemp("suite")
    try:
        first = run_suite("tiny", [HALF, FLAKY], out, progress=False)
        first_md = (out / "suite.md").read_text()
        second = run_suite("tiny", [HALF, FLAKY], out, progress=False)
    finally:
        mp.undo()
    return out, first, first_md, second


def test_ratios_are_chamfer_over_best_trivial(suite_run):
    out, rec, _, _ = suite_run
    saved = json.loads((out / "suite.json").read_text())
    for name in ("tiny/drop-a", "tiny/slide-crash"):
        for seg in ("observed", "future", "novel"):
            want, best = _by_hand(name, seg)
            got = saved["scenes"][name]["methods"][HALF]["segments"][seg]
            assert got["status"] == "ok"
            assert got["ratio"] == pytest.approx(want, rel=1e-6)
            assert saved["scenes"][name]["trivial"][seg]["best_predictor"] == best
            # the stored ratio is the stored Chamfer over the stored best trivial Chamfer
            assert got["ratio"] == pytest.approx(got["chamfer"] / saved["scenes"][name]["trivial"][seg]["best"], rel=1e-12)
    # a falling object: holding the last observed frame beats the rest shape for the future
    assert saved["scenes"]["tiny/drop-a"]["trivial"]["future"]["best_predictor"] == "hold_last"
    # half the gravity is half way to the truth: better than standing still on the observed window
    assert 0 < saved["scenes"]["tiny/drop-a"]["methods"][HALF]["segments"]["observed"]["ratio"] < 1


def test_medians_and_worst_per_family_and_overall(suite_run):
    _, rec, _, _ = suite_run
    for seg in ("observed", "future", "novel"):
        r = {n: _by_hand(n, seg)[0] for n in ("tiny/drop-a", "tiny/drop-b", "tiny/slide-crash")}
        a = rec["aggregates"][seg][HALF]
        assert a["all"]["n_scenes"] == 3 and a["all"]["n_ok"] == 3 and a["all"]["n_failed"] == 0
        assert a["all"]["median"] == pytest.approx(sorted(r.values())[1], rel=1e-6)
        assert a["all"]["worst"] == pytest.approx(max(r.values()), rel=1e-6)
        assert a["all"]["worst_scene"] == max(r, key=r.get)
        drop = a["families"]["drop"]
        assert drop["median"] == pytest.approx((r["tiny/drop-a"] + r["tiny/drop-b"]) / 2, rel=1e-6)
        assert drop["worst"] == pytest.approx(max(r["tiny/drop-a"], r["tiny/drop-b"]), rel=1e-6)
        assert a["families"]["slide"]["median"] == pytest.approx(r["tiny/slide-crash"], rel=1e-6)
        assert a["all"]["n_beats_trivial"] == sum(v < 1 for v in r.values())


def test_failures_are_counted_not_dropped(suite_run):
    out, rec, md, _ = suite_run
    fl = {seg: rec["aggregates"][seg][FLAKY] for seg in ("observed", "future", "novel")}
    # observed: exact on both drops, crash on the slide
    assert fl["observed"]["all"]["n_scenes"] == 3 and fl["observed"]["all"]["n_ok"] == 2
    assert fl["observed"]["all"]["failures"] == {"Diverged": 0, "NotApplicable": 0, "crash": 1}
    assert fl["observed"]["families"]["slide"]["n_ok"] == 0 and fl["observed"]["families"]["slide"]["median"] is None
    # future: one ok, one Diverged, one crash; the median is the one prediction, not a mean over three
    f = fl["future"]["all"]
    assert (f["n_ok"], f["n_failed"]) == (1, 2) and f["failures"] == {"Diverged": 1, "NotApplicable": 0, "crash": 1}
    drop_a = rec["scenes"]["tiny/drop-a"]["methods"][FLAKY]["segments"]["future"]
    assert f["median"] == pytest.approx(drop_a["ratio"]) and f["worst_scene"] == "tiny/drop-a"
    assert drop_a["ratio"] < 1e-6  # the exact solution (up to the file's float32 rounding)
    assert fl["novel"]["all"]["failures"] == {"Diverged": 0, "NotApplicable": 1, "crash": 1}
    # every failure listed with its reason
    reasons = {(x["scene"], x["segment"]): (x["kind"], x["reason"]) for x in rec["failures"] if x["method"] == FLAKY}
    assert reasons[("tiny/drop-b", "future")] == ("Diverged", "Diverged: toy: energy blew up")
    assert reasons[("tiny/drop-b", "novel")] == ("NotApplicable", "toy: no forces")
    assert reasons[("tiny/slide-crash", "observed")][0] == "crash" and "boom" in reasons[("tiny/slide-crash", "observed")][1]
    assert len(reasons) == 5  # 3 segments of the crash + 2 on drop-b
    # the md states the rule and shows the counts and reasons
    assert "counted as failed" in md and "Diverged: toy: energy blew up" in md and "RuntimeError: boom" in md
    assert f"| {FLAKY} | " in md and "(1 ok, 2 failed)" in md
    png = (out / "suite_ratios.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and rec["chart"] == str(out / "suite_ratios.png")


def test_a_scene_that_cannot_be_built_is_listed_and_counts_for_no_method(suite_run):
    out, rec, md, _ = suite_run
    assert rec["scene_errors"] == {"tiny/slide-broken": "ValueError: tiny: this scene cannot be built"}
    assert "tiny/slide-broken" not in rec["scenes"] and rec["complete"] is True
    assert "Scenes not run (1; they count for no method)" in md and "tiny/slide-broken: ValueError" in md


def test_no_ratio_where_the_trivial_predictor_is_exact():
    """A scene that does not move: the static rest shape is exact, a ratio has no scale."""
    from gdcore.suite import aggregate, segment_outcome

    best = 0.0
    still = segment_outcome({"status": "ok", "segments": {"observed": {"status": "ok", "chamfer": 0.0}}}, "observed", best)
    assert still["ratio"] is None and "exact" in still["reason"]
    moved = segment_outcome({"status": "ok", "segments": {"observed": {"status": "ok", "chamfer": 0.2}}}, "observed", 0.1)
    assert moved["ratio"] == pytest.approx(2.0)
    # a held last frame of a static segment exact to round-off is no scale either (4.5e-19 / 1.3e-26
    # would read as a ratio of 3e7); just above the floor it is one
    rounded = segment_outcome({"status": "ok", "segments": {"future": {"status": "ok", "chamfer": 4.5e-19}}}, "future", 1.3e-26)
    assert rounded["ratio"] is None and "round-off" in rounded["reason"]
    small = segment_outcome({"status": "ok", "segments": {"future": {"status": "ok", "chamfer": 4e-9}}}, "future", 2e-9)
    assert small["ratio"] == pytest.approx(2.0)
    scenes = {"a": {"family": "f", "trivial": {"observed": {"best": best}}, "methods": {"m": {"segments": {"observed": still}}}},
              "b": {"family": "f", "trivial": {"observed": {"best": 0.1}}, "methods": {"m": {"segments": {"observed": moved}}}}}
    a = aggregate(scenes, ["m"])["observed"]["m"]["all"]
    assert (a["n_scenes"], a["n_ok"], a["n_no_ratio"], a["n_failed"]) == (2, 1, 1, 0) and a["median"] == pytest.approx(2.0)
    assert a["n_beats_trivial"] == 0


def test_resume_reuses_the_cache_and_gives_the_same_table(suite_run):
    out, first, first_md, second = suite_run
    for name, s in second["scenes"].items():
        assert s["methods"][HALF]["cached"] is True
        # a failed method is retried (only finished results are cached)
        assert s["methods"][FLAKY]["cached"] is (name != "tiny/slide-crash")
        assert (out / name / "methods" / "test_suite_Half" / "result.json").exists()
    assert second["aggregates"] == first["aggregates"] and second["failures"] == first["failures"]
    # the same tables; only the provenance header (date, wall time) belongs to the run
    def tables(md):
        return [ln for ln in md.splitlines() if not ln.startswith(("Date:", "Wall time:"))]

    assert tables((out / "suite.md").read_text()) == tables(first_md)


def test_the_suite_records_its_provenance(suite_run):
    out, first, first_md, second = suite_run
    prov = json.loads((out / "suite.json").read_text())["provenance"]
    assert set(prov) >= {"command", "commit", "dirty", "version", "date", "machine", "wall_s"}
    assert prov["wall_s"] > 0
    assert f"Machine: {prov['machine']}" in (out / "suite.md").read_text()


def test_selection_by_family_and_limit():
    assert [s.name for s in select_specs(SPECS, ["drop"])] == ["tiny/drop-a", "tiny/drop-b"]
    assert [s.name for s in select_specs(SPECS, ["slide", "drop"], limit=1)] == ["tiny/drop-a"]
    assert [s.name for s in select_specs(SPECS, None, limit=2)] == ["tiny/drop-a", "tiny/drop-b"]
    assert [s.name for s in select_specs(SPECS, ["slide"])] == ["tiny/slide-crash", "tiny/slide-broken"]
    with pytest.raises(ValueError, match="unknown family nope; this suite has drop, slide"):
        select_specs(SPECS, ["nope"])
    with pytest.raises(ValueError, match="--limit"):
        select_specs(SPECS, None, limit=0)


def test_unknown_suite_and_missing_zoo_are_clear_errors():
    with pytest.raises(ValueError, match="unknown suite 'nope'; choose from zoo"):
        get_suite("nope")
    with pytest.raises(ValueError, match="module 'no_such_module' not found"):
        get_suite("no_such_module:X")
    zoo = get_suite("zoo")
    if importlib.util.find_spec("scenes.zoo") is None:
        with pytest.raises(ValueError, match=r"scene zoo \(scenes.zoo\) is not installed"):
            zoo.specs()
    else:
        specs = zoo.specs()
        assert specs and all(s.name.startswith("zoo/") and s.family for s in specs)


def _cli(args, cwd):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([HERE, ROOT]))
    return subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "compare.py"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def test_cli_slices_a_suite_from_the_cache(suite_run, tmp_path):
    """compare.py --suite MODULE:ATTR --families --limit: only the selected scene, its methods
    all read from the cache of the full run."""
    out, first, _, _ = suite_run
    r = _cli(["--suite", "test_suite:TINY", "--methods", f"{HALF},{FLAKY}", "--families", "drop", "--limit", "1",
              "--out", str(out)], tmp_path)
    assert r.returncode == 0, r.stderr
    rec = json.loads((out / "suite.json").read_text())
    assert list(rec["scenes"]) == ["tiny/drop-a"] and rec["families"] == ["drop"] and rec["limit"] == 1
    assert all(m["cached"] for m in rec["scenes"]["tiny/drop-a"]["methods"].values())
    a, b = rec["scenes"]["tiny/drop-a"], first["scenes"]["tiny/drop-a"]
    assert a["trivial"] == b["trivial"]
    assert all(a["methods"][m]["segments"] == b["methods"][m]["segments"] for m in (HALF, FLAKY))
    assert rec["aggregates"]["observed"][HALF]["all"]["median"] == pytest.approx(_by_hand("tiny/drop-a", "observed")[0], rel=1e-6)
    bad = _cli(["--suite", "nope", "--methods", HALF, "--out", str(tmp_path / "x")], tmp_path)
    assert bad.returncode == 2 and bad.stderr.strip().count("\n") == 0 and "unknown suite 'nope'" in bad.stderr
