"""Distribution tables over a scene suite: every method on every scene of a suite, scored
against the trivial predictors of each scene, summarised per family and overall.

A suite is a named source of scenes (:class:`Suite`): ``specs()`` lists them (each spec has a
``name`` such as ``zoo/door-hinge-z-limit-s0`` and a ``family``; ``seed`` and ``representation``
are recorded when present) and ``load(name, force)`` builds one as a :class:`scenes.scene.Scene`.
Built-in suites are registered by name (``zoo``: the procedural scene zoo of :mod:`scenes.zoo`,
imported when asked for); any other is given as ``package.module:attr`` naming a :class:`Suite`.

Each scene's table is planned and finished by the per-scene runner
(:func:`gdcore.comparison.plan_comparison` / :func:`~gdcore.comparison.run_scenes`) in
``DIR/<scene name>/`` (the scene is written there as ``scene.h5`` for the worker processes), so
a finished method on a scene is cached there and an interrupted suite resumes where it stopped.
The (scene, method) tasks of all scenes form one stream for the executor (``--workers N``:
on Ray, see :mod:`gdcore.scheduler`), so many scenes keep many workers busy.

Score of a method on a scene and segment: ``ratio = Chamfer(method) / Chamfer(best trivial)``,
the best trivial predictor being the smaller of the static rest shape and, for ``future``, the
last observed frame held (:func:`gdcore.comparison.trivial_predictions`). A ratio below 1 beats
doing nothing. The aggregates per segment, method and group (one family, or all scenes) are the
median and the worst (largest) ratio over the scenes where the method produced a prediction,
with the failures (``Diverged``, ``NotApplicable``, ``crash``) counted beside them: a failure is
never dropped from the count of scenes.

Outputs: ``DIR/suite.json`` (per scene, method and segment: Chamfer, ratio or failure kind and
reason; the trivial Chamfers; the aggregates), ``DIR/suite.md`` and ``DIR/suite_ratios.png``.
"""
from __future__ import annotations

import argparse
import dataclasses
import filecmp
import importlib
import json
import os
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from gdcore.comparison import SEGMENTS, add_run_arguments, parse_variant, plan_comparison, run_scenes
from gdcore.scheduler import Executor, executor_from_args
from gdcore.io import atomic_path, write_json_atomic, write_text_atomic
from gdcore.methods import method_names
from gdcore.provenance import run_provenance
from gdcore.report import header, provenance

#: failure kinds, in table order
FAILURE_KINDS = ("Diverged", "NotApplicable", "crash")

RULE = ("ratio = method Chamfer / best trivial Chamfer of the same scene and segment (best = the smaller of the "
        "static rest shape and, for future, the last observed frame held); < 1 beats the trivial predictor. "
        "Median and worst (largest) ratio are taken over the scenes where the method produced a prediction; "
        "a scene where it failed (Diverged, NotApplicable, crash) is not dropped but counted as failed beside them. "
        "A scene without a segment does not count for that segment. "
        "Where the best trivial Chamfer is below 1e-9 (of the rest diagonal: the segment is static to round-off) "
        "there is no ratio; the method's Chamfer is still listed.")

#: best trivial Chamfers (relative to the rest diagonal) below this are round-off of a static
#: segment, not a scale to divide by (a static door's held last frame: 1.3e-26)
RATIO_FLOOR = 1e-9


# --------------------------------------------------------------------------- suites
@dataclass(frozen=True)
class Suite:
    """A named set of scenes.

    specs: () -> sequence of specs, each with ``name`` (unique; ``/``-separated parts of
    letters, digits, ``._+-``: it names the scene's output folder) and ``family``.
    load: (name, force=False) -> Scene; ``force`` rebuilds a cached scene.
    """

    name: str
    specs: Callable[[], Sequence]
    load: Callable[..., object]


_SUITES: dict[str, Suite] = {}


def register_suite(suite: Suite) -> None:
    """Make ``suite`` available by its name (replaces a suite of the same name)."""
    _SUITES[suite.name] = suite


def suite_names() -> list[str]:
    return list(_SUITES)


def get_suite(name: str) -> Suite:
    """A registered suite, or ``package.module:attr`` naming a :class:`Suite` (or a function
    returning one)."""
    if name in _SUITES:
        return _SUITES[name]
    if ":" not in name:
        raise ValueError(f"--suite: unknown suite {name!r}; choose from {', '.join(_SUITES)} "
                         "(or give package.module:attr)")
    mod, _, attr = name.partition(":")
    try:
        obj = getattr(importlib.import_module(mod), attr)
    except ModuleNotFoundError as e:
        raise ValueError(f"--suite {name}: module {e.name!r} not found") from None
    except AttributeError:
        raise ValueError(f"--suite {name}: module {mod!r} has no attribute {attr!r}") from None
    if not isinstance(obj, Suite) and callable(obj):
        obj = obj()
    if not isinstance(obj, Suite):
        raise ValueError(f"--suite {name}: expected a gdcore.suite.Suite, got {type(obj).__name__}")
    return obj


def _zoo_module():
    try:
        return importlib.import_module("scenes.zoo")
    except ModuleNotFoundError as e:
        if e.name not in ("scenes.zoo", "scenes"):
            raise  # scenes.zoo exists but one of its own imports is missing: not ours to hide
        raise ValueError("--suite zoo: the scene zoo (scenes.zoo) is not installed") from None


def _zoo_specs():
    return _zoo_module().zoo_scenes()


def _zoo_load(name: str, force: bool = False):
    return _zoo_module().load_zoo_scene(name, force=force)


register_suite(Suite("zoo", specs=_zoo_specs, load=_zoo_load))


_NAME_PART = re.compile(r"^[A-Za-z0-9._+-]+$")


def scene_dir(out: Path, name: str) -> Path:
    """``out/<name>``: the scene's run folder (the name's ``/`` parts become sub-folders)."""
    parts = str(name).split("/")
    if not all(_NAME_PART.match(p) and p not in (".", "..") for p in parts):
        raise ValueError(f"suite scene name {name!r}: expected '/'-separated parts of letters, digits and ._+-")
    return Path(out).joinpath(*parts)


def select_specs(specs: Sequence, families: Sequence[str] | None = None, limit: int | None = None) -> list:
    """The specs of the given families (all if None), in suite order, the first ``limit`` of them."""
    specs = list(specs)
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"suite: scene names must be unique, repeated: {', '.join(dup)}")
    have = list(dict.fromkeys(s.family for s in specs))
    if families:
        unknown = [f for f in families if f not in have]
        if unknown:
            raise ValueError(f"--families: unknown family {', '.join(unknown)}; this suite has {', '.join(have)}")
        specs = [s for s in specs if s.family in set(families)]
    if limit is not None:
        if limit < 1:
            raise ValueError(f"--limit: expected a positive number of scenes, got {limit}")
        specs = specs[:limit]
    return specs


def _write_if_changed(path: Path, write: Callable[[Path], None]) -> None:
    """``write(tmp)`` then move it over ``path`` unless ``path`` already holds the same bytes
    (a resumed suite leaves its scene files untouched)."""
    tmp = path.with_name(f".new-{path.name}")
    write(tmp)
    if path.exists() and filecmp.cmp(tmp, path, shallow=False):
        os.remove(tmp)
    else:
        os.replace(tmp, path)


def write_scene_input(scene, path: Path) -> Path:
    """Write ``scene`` as the observation file its workers read (a splat scene also gets its
    3DGS ``.ply`` beside it, referenced by the ``gs_ply`` attribute as the registry does)."""
    from scenes.observation import write_observation

    path.parent.mkdir(parents=True, exist_ok=True)
    attrs = dict(scene.attrs)
    if scene.gaussians is not None:
        from scenes.gaussians import write_gs_ply

        ply = path.with_suffix(".ply")
        _write_if_changed(ply, lambda p: write_gs_ply(p, scene.gaussians))
        attrs["gs_ply"] = ply.name
    _write_if_changed(path, lambda p: write_observation(p, dataclasses.replace(scene, attrs=attrs)))
    return path


# --------------------------------------------------------------------------- scoring
def _failure_kind(reason: str) -> str:
    return "Diverged" if str(reason).startswith("Diverged") else "crash"


def segment_outcome(rec: dict, seg: str, best: float) -> dict:
    """One method's result on one segment: {"status": "ok", "chamfer", "ratio"} or
    {"status": "failed", "kind" (one of :data:`FAILURE_KINDS`), "reason"}.
    ``ratio`` is None where the best trivial Chamfer is below :data:`RATIO_FLOOR` (no scale to
    compare with)."""
    status = rec.get("status")
    if status == "n/a":
        return {"status": "failed", "kind": "NotApplicable", "reason": rec.get("reason") or "n/a"}
    if status != "ok":
        reason = rec.get("reason") or str(status)
        return {"status": "failed", "kind": _failure_kind(reason), "reason": reason}
    s = rec.get("segments", {}).get(seg)
    if s is None:
        return {"status": "failed", "kind": "NotApplicable", "reason": f"{seg} not rolled out"}
    if s.get("status") == "n/a":
        return {"status": "failed", "kind": "NotApplicable", "reason": s.get("reason") or "n/a"}
    if s.get("status") != "ok":
        reason = s.get("reason") or str(s.get("status"))
        return {"status": "failed", "kind": _failure_kind(reason), "reason": reason}
    c = float(s["chamfer"])
    out = {"status": "ok", "chamfer": c, "ratio": c / best if best >= RATIO_FLOOR else None}
    if best < RATIO_FLOOR:
        out["reason"] = (f"the best trivial predictor is exact to round-off (Chamfer {best:.2g} < {RATIO_FLOOR:g}): "
                         "no ratio")
    return out


def scene_record(spec, results: dict, scene_path: Path) -> dict:
    """Per-segment trivial Chamfers and every method's outcome on one scene (from the
    per-scene runner's results)."""
    segs = [s for s in SEGMENTS if s in results["frames"]]
    trivial = {}
    for seg in segs:
        vals = {k: float(v[seg]["chamfer"]) for k, v in results["trivial"].items() if seg in v}
        best = min(vals, key=vals.get)
        trivial[seg] = {**vals, "best": vals[best], "best_predictor": best}
    methods = {}
    for tag, rec in results["methods"].items():
        methods[tag] = {"cached": bool(rec.get("cached")),
                        "segments": {seg: segment_outcome(rec, seg, trivial[seg]["best"]) for seg in segs}}
    return {"family": spec.family, "seed": getattr(spec, "seed", None),
            "representation": getattr(spec, "representation", results.get("representation")),
            "dir": str(scene_path.parent), "n_points": results["n_points"], "frames": results["frames"],
            "trivial": trivial, "methods": methods}


def _outcome(rec: dict, method: str, seg: str) -> dict | None:
    return rec["methods"].get(method, {}).get("segments", {}).get(seg)


def _summary(scenes: dict, names: list[str], method: str, seg: str) -> dict:
    ratios: list[tuple[float, str]] = []
    fails = Counter()
    no_ratio = 0
    n = 0
    for s in names:
        rec = scenes[s]
        if seg not in rec["trivial"]:
            continue
        n += 1
        o = _outcome(rec, method, seg) or {"status": "failed", "kind": "crash", "reason": "not run"}
        if o["status"] != "ok":
            fails[o["kind"]] += 1
        elif o["ratio"] is None:
            no_ratio += 1
        else:
            ratios.append((o["ratio"], s))
    vals = np.array([r for r, _ in ratios])
    worst = max(ratios) if ratios else None
    return {"n_scenes": n, "n_ok": len(ratios),
            "median": float(np.median(vals)) if ratios else None,
            "worst": worst[0] if worst else None, "worst_scene": worst[1] if worst else None,
            "n_beats_trivial": int((vals < 1).sum()),
            "n_failed": sum(fails.values()), "failures": {k: fails[k] for k in FAILURE_KINDS},
            "n_no_ratio": no_ratio}


def aggregate(scenes: dict, methods: list[str]) -> dict:
    """{segment: {method: {"all": summary, "families": {family: summary}}}}; a summary holds
    n_scenes (scenes with the segment) = n_ok + n_failed + n_no_ratio, the median and worst
    ratio over the n_ok scenes (the scene of the worst), n_beats_trivial (ratio < 1), and the
    failure counts by kind."""
    fams: dict[str, list[str]] = {}
    for s, rec in scenes.items():
        fams.setdefault(rec["family"], []).append(s)
    out: dict = {}
    for seg in SEGMENTS:
        if not any(seg in r["trivial"] for r in scenes.values()):
            continue
        out[seg] = {m: {"all": _summary(scenes, list(scenes), m, seg),
                        "families": {f: _summary(scenes, names, m, seg) for f, names in fams.items()}}
                    for m in methods}
    return out


def failure_list(scenes: dict) -> list[dict]:
    return [{"scene": s, "family": rec["family"], "method": m, "segment": seg, "kind": o["kind"], "reason": o["reason"]}
            for s, rec in scenes.items() for m, per in rec["methods"].items()
            for seg, o in per["segments"].items() if o["status"] == "failed"]


# --------------------------------------------------------------------------- runner
def run_suite(suite: str | Suite, methods: list[str], out_dir: str | os.PathLike, *,
              families: Sequence[str] | None = None, limit: int | None = None, seed: int = 0, arch: str = "cpu",
              preset: str = "default", force: bool = False, variants: list[tuple[str, str, dict]] | None = None,
              progress: bool = True, snapshots: bool = True, command: list[str] | str | None = None,
              snapshot_errors: bool = False, executor: Executor | None = None) -> dict:
    """Run ``methods`` (plus ``variants``, see :func:`gdcore.comparison.parse_variant`) on the
    selected scenes of ``suite``; write DIR/suite.json (after every scene), suite.md and
    suite_ratios.png; returns the suite.json record. ``force`` recomputes cached methods;
    ``snapshots=False`` skips each scene's snapshots.png (``snapshot_errors`` colours it by
    point error); ``command`` is recorded in the record's ``provenance`` (default: this
    process's command line); ``executor``: where the (scene, method) tasks run
    (:mod:`gdcore.scheduler`; default one after another here), all scenes' tasks in one stream.

    A scene that cannot be built or run is listed under ``scene_errors`` (its methods never
    ran, so it counts for none of them) and the suite goes on."""
    src = get_suite(suite) if isinstance(suite, str) else suite
    specs = select_specs(src.specs(), families, limit)
    if not specs:
        raise ValueError(f"suite {src.name}: no scenes selected")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = list(dict.fromkeys(list(methods) + [v[0] for v in (variants or [])]))
    record: dict = {"suite": src.name, "families": list(families) if families else None, "limit": limit,
                    "methods": rows, "seed": seed, "preset": preset, "arch": arch, "rule": RULE,
                    "n_selected": len(specs), "complete": False, "scenes": {}, "scene_errors": {},
                    "provenance": run_provenance(command)}
    t0 = time.perf_counter()

    def maker(spec):
        d = scene_dir(out, spec.name)

        def make():
            path = write_scene_input(src.load(spec.name, force=False), d / "scene.h5")
            return plan_comparison(str(path), list(methods), d, seed=seed, arch=arch, preset=preset, force=force,
                                   variants=variants, command=command, snapshot_errors=snapshot_errors)
        return spec, make, len(rows)

    order = [s.name for s in specs]
    for spec, res in run_scenes([maker(s) for s in specs], executor=executor, desc=f"suite {src.name}",
                                progress=progress, snapshots=snapshots):
        if isinstance(res, Exception):  # one broken scene must not cost the others
            record["scene_errors"][spec.name] = f"{type(res).__name__}: {' '.join(str(res).split())}"
        else:
            record["scenes"][spec.name] = scene_record(spec, res, Path(res["scene_spec"]))
        # suite order, whichever scene finished first
        record["scenes"] = {n: record["scenes"][n] for n in order if n in record["scenes"]}
        record["scene_errors"] = {n: record["scene_errors"][n] for n in order if n in record["scene_errors"]}
        _finish(record)
        write_json_atomic(out / "suite.json", record)
    record["complete"] = True
    record["provenance"]["wall_s"] = time.perf_counter() - t0
    write_json_atomic(out / "suite.json", record)
    write_text_atomic(out / "suite.md", suite_markdown(record))
    try:
        plot_ratios(record, out / "suite_ratios.png")
        record["chart"] = str(out / "suite_ratios.png")
    except Exception as e:  # a report artefact: record why it is missing
        record["chart"] = f"not rendered: {type(e).__name__}: {e}"
    write_json_atomic(out / "suite.json", record)
    return record


def _finish(record: dict) -> None:
    record["aggregates"] = aggregate(record["scenes"], record["methods"])
    record["failures"] = failure_list(record["scenes"])


# --------------------------------------------------------------------------- report
def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:.3g}" if v < 1000 else f"{v:.2e}"


def _cell(s: dict) -> str:
    if s["n_scenes"] == 0:
        return "-"
    txt = f"{_fmt(s['median'])} / {_fmt(s['worst'])} ({s['n_ok']} ok"
    if s["n_failed"]:
        txt += f", {s['n_failed']} failed"
    if s["n_no_ratio"]:
        txt += f", {s['n_no_ratio']} no ratio"
    return txt + ")"


def suite_markdown(record: dict) -> str:
    """suite.md: the rule, per-segment tables (median / worst ratio per family and overall),
    the failures by kind and reason, and the per-scene ratios."""
    scenes, rows, agg = record["scenes"], record["methods"], record["aggregates"]
    fams = list(dict.fromkeys(r["family"] for r in scenes.values()))
    sel = ", ".join(record["families"]) if record.get("families") else "all families"
    lim = f", first {record['limit']}" if record.get("limit") else ""
    lines = [f"# Suite {record['suite']}: {len(scenes)} scenes ({sel}{lim}), seed {record['seed']}, "
             f"preset {record['preset']}", ""]
    if isinstance(record.get("provenance"), dict) and "wall_s" in record["provenance"]:
        lines += [header([provenance({**record, "methods": {}})]), ""]
    lines += [f"Rule: {record['rule']}", "",
             "Cells: median / worst ratio (k ok: the scenes with a prediction, which the median and worst run over; "
             "f failed: counted beside them).", ""]
    if record["scene_errors"]:
        lines += [f"Scenes not run ({len(record['scene_errors'])}; they count for no method):", ""]
        lines += [f"- {s}: {r}" for s, r in record["scene_errors"].items()] + [""]
    for seg, per in agg.items():
        hdr = ["method", "all"] + fams
        lines += [f"## {seg}", "", "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for m in rows:
            a = per[m]
            lines.append("| " + " | ".join([m, _cell(a["all"])] + [_cell(a["families"][f]) for f in fams]) + " |")
        lines.append("")
    lines += ["## Failures", "", "| method | segment | " + " | ".join(FAILURE_KINDS) + " | of scenes |",
              "|" + "---|" * (len(FAILURE_KINDS) + 3)]
    for m in rows:
        for seg, per in agg.items():
            a = per[m]["all"]
            lines.append(f"| {m} | {seg} | " + " | ".join(str(a["failures"][k]) for k in FAILURE_KINDS)
                         + f" | {a['n_scenes']} |")
    lines.append("")
    groups: dict[tuple, list[str]] = {}
    for f in record["failures"]:
        reason = " ".join(str(f["reason"]).split())[:300]
        groups.setdefault((f["method"], f["kind"], reason), []).append(f"{f['scene']} {f['segment']}")
    for (m, kind, reason), where in groups.items():
        shown = ", ".join(where[:6]) + (f", ... ({len(where)} in all)" if len(where) > 6 else "")
        lines.append(f"- {m}, {kind}: {reason} [{shown}]")
    if groups:
        lines.append("")
    for seg in agg:
        hdr = ["scene", "family", "best trivial (Chamfer)"] + rows
        lines += [f"## Per scene: {seg} ratio", "", "| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
        for s, rec in scenes.items():
            if seg not in rec["trivial"]:
                continue
            t = rec["trivial"][seg]
            cells = [s, rec["family"], f"{t['best_predictor']} ({t['best']:.4g})"]
            for m in rows:
                o = _outcome(rec, m, seg)
                if o is None:
                    cells.append("-")
                elif o["status"] != "ok":
                    cells.append(f"- ({o['kind']})")
                else:
                    cells.append("no ratio" if o["ratio"] is None else _fmt(o["ratio"]))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_ratios(record: dict, path: Path) -> None:
    """One panel per segment: one dot per scene and method at its ratio (log axis), coloured
    by family; a line at 1 (= the best trivial predictor); failures drawn as crosses above
    the highest ratio, ratios of 0 as triangles below the lowest."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    scenes, rows, segs = record["scenes"], record["methods"], list(record["aggregates"])
    if not segs or not scenes:
        raise ValueError("no scored segment to plot")
    fams = list(dict.fromkeys(r["family"] for r in scenes.values()))
    colours = {f: f"C{i % 10}" for i, f in enumerate(fams)}
    pos = [o["ratio"] for r in scenes.values() for per in r["methods"].values() for o in per["segments"].values()
           if o.get("ratio")]
    lo = min(pos + [1.0]) / 3.0
    hi = max(pos + [1.0]) * 3.0
    fig = Figure(figsize=(max(4.0, 1.2 * len(rows) + 1.5) * len(segs), 4.2))
    FigureCanvasAgg(fig)
    names = list(scenes)
    offs = np.linspace(-0.3, 0.3, len(names)) if len(names) > 1 else np.zeros(1)
    for k, seg in enumerate(segs):
        ax = fig.add_subplot(1, len(segs), k + 1)
        for j, m in enumerate(rows):
            for i, s in enumerate(names):
                o = _outcome(scenes[s], m, seg)
                if o is None:
                    continue
                c = colours[scenes[s]["family"]]
                if o["status"] != "ok":
                    ax.plot(j + offs[i], hi, "x", color=c, ms=6)
                elif o["ratio"] is not None:
                    r = o["ratio"]
                    ax.plot(j + offs[i], r if r > 0 else lo, "o" if r > 0 else "v", color=c, ms=4, alpha=0.8)
        for j, m in enumerate(rows):
            med = record["aggregates"][seg][m]["all"]["median"]
            if med is not None and med > 0:
                ax.hlines(med, j - 0.4, j + 0.4, color="k", lw=2)
        ax.axhline(1.0, color="k", lw=1, ls="--")
        ax.set_yscale("log")
        ax.set_ylim(lo / 1.5, hi * 1.5)
        ax.set_xticks(range(len(rows)))
        ax.set_xticklabels(rows, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"{seg}")
        if k == 0:
            ax.set_ylabel("Chamfer / best trivial Chamfer")
    handles = [Line2D([], [], marker="o", ls="", color=colours[f], label=f) for f in fams]
    handles += [Line2D([], [], marker="x", ls="", color="k", label="failed"),
                Line2D([], [], ls="-", lw=2, color="k", label="median"),
                Line2D([], [], ls="--", color="k", label="trivial (= 1)")]
    fig.legend(handles=handles, loc="upper right", fontsize=7)
    fig.suptitle(f"suite {record['suite']}: {len(scenes)} scenes", fontsize=10)
    fig.tight_layout(rect=(0, 0, 0.9, 0.95))
    tmp, commit = atomic_path(path)
    fig.savefig(tmp, dpi=110, format="png")
    commit()


# --------------------------------------------------------------------------- CLI
def wants_suite(argv: Sequence[str]) -> bool:
    """True when the command line asks for a suite run (``--suite NAME`` / ``--suite=NAME``)."""
    return any(a == "--suite" or a.startswith("--suite=") for a in argv)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare.py --suite",
        description="Run every method on every scene of a suite (resumable: each scene is cached in DIR/<scene>/) "
                    "and write the distribution of each method's Chamfer relative to the best trivial predictor, "
                    "per family and overall: DIR/suite.json, suite.md, suite_ratios.png.")
    p.add_argument("--suite", required=True,
                   help=f"a suite name ({', '.join(suite_names())}) or package.module:attr naming a gdcore.suite.Suite")
    p.add_argument("--families", default=None, help="comma-separated families to run (default: all)")
    p.add_argument("--limit", type=int, default=None, help="run only the first N selected scenes (suite order)")
    add_run_arguments(p, out_default="runs/suite-<suite>/")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in method_names() and ":" not in m]
    if bad:
        print(f"error: --methods: unknown method(s) {', '.join(bad)}; choose from {', '.join(method_names())}",
              file=sys.stderr)
        return 2
    families = [f.strip() for f in args.families.split(",") if f.strip()] if args.families else None
    out = args.out or os.path.join("runs", "suite-" + re.sub(r"[^A-Za-z0-9._+-]", "_", args.suite))
    executor = None
    try:
        variants = [parse_variant(v) for v in args.variant]
        executor = executor_from_args(args)
        rec = run_suite(args.suite, methods, out, families=families, limit=args.limit, seed=args.seed,
                        arch=args.arch, preset="quick" if args.quick else "default", force=args.force,
                        variants=variants, snapshots=not args.no_snapshots, executor=executor,
                        snapshot_errors=args.snapshot_errors)
    except ValueError as e:  # bad input: one line
        if args.debug:
            raise
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted (finished scenes and methods are kept in DIR/<scene>/)", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: one line, traceback with --debug
        if args.debug:
            raise
        print(f"error: internal error {type(e).__name__}: {' '.join(str(e).split())} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return 1
    finally:
        if executor is not None:
            executor.close()
    print(suite_markdown(rec))
    print(f"wrote {out}/suite.json, suite.md, suite_ratios.png")
    return 0
