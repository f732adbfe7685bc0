"""Markdown reports from ``results.json`` files, with their provenance (``scripts/report.py``).

A ``results.json`` is what :func:`gdcore.comparison.run_comparison` writes for one scene. This
module turns one or more of them into a Markdown file whose first lines say where the numbers
came from (command, commit, date, machine, wall time), so no table in the repository carries a
hand-edited number:

- one scene per file: :func:`scene_report` (the scene's table, :func:`gdcore.comparison.results_markdown`);
- several scenes as the paper's Table 1 / Table 2 / new-force / fit-time tables:
  :func:`tables_report` (:func:`gdcore.comparison.paper_tables`);
- :func:`replace_marked` rewrites the part of a file between ``<!-- results:begin -->`` and
  ``<!-- results:end -->`` (the README's headline tables).

Provenance is read from the top-level ``"provenance"`` object when the file has one
(``command``, ``commit``, ``dirty``, ``version``, ``date`` ISO-8601 UTC, ``machine``, optional
``wall_s``) and otherwise from the older fields (``versions["gdgen_commit"]``, ``machine``);
what cannot be recovered is written as "not recorded", never guessed, except the command,
which is rebuilt from ``scene_spec``/``preset``/``seed``/the method rows and marked "reconstructed".
Per-method ``cached`` and ``code_version`` are listed under the table when present.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from gdcore.comparison import paper_tables, results_markdown
from gdcore.io import write_text_atomic  # noqa: F401  (re-exported for scripts/report.py)
from gdcore.methods import method_names

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
_REQUIRED = ("scene", "representation", "n_points", "frames", "seed", "preset", "trivial", "methods")


class ReportError(ValueError):
    """Bad input to a report: names the file and what was expected."""


# --------------------------------------------------------------------------- reading
def results_files(paths: list[str | os.PathLike]) -> list[Path]:
    """Expand ``paths``: a file is taken as it is; a directory gives its ``results.json``, or
    every ``*/results.json`` below it (sorted) when it has none of its own."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            own = p / "results.json"
            found = [own] if own.is_file() else sorted(p.glob("*/results.json"))
            if not found:
                raise ReportError(f"{p}: expected a results.json in it or in a subdirectory (found none)")
            out += found
        elif p.is_file():
            out.append(p)
        else:
            raise ReportError(f"{p}: no such file or directory")
    return out


def load_results(path: str | os.PathLike) -> dict:
    """One ``results.json``, checked for the fields the tables read."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{path}: expected JSON ({e.msg} at line {e.lineno})") from None
    except OSError as e:
        raise ReportError(f"{path}: cannot read ({e.strerror})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object (got {type(data).__name__})")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ReportError(f"{path}: {missing[0]}: expected the field written by gdcore.comparison "
                          f"(missing: {', '.join(missing)})")
    if not isinstance(data["methods"], dict):
        raise ReportError(f"{path}: methods: expected an object of method rows (got {type(data['methods']).__name__})")
    return data


# --------------------------------------------------------------------------- provenance
def _machine_text(m) -> str:
    if isinstance(m, str):
        return m
    if isinstance(m, dict):
        parts = [str(m[k]) for k in ("platform", "processor") if m.get(k)]
        if m.get("cpu_count"):
            parts.append(f"{m['cpu_count']} CPUs")
        return ", ".join(parts) or "not recorded"
    return "not recorded"


def _reconstructed_command(results: dict) -> str:
    cmd = ["python", "scripts/compare.py", "--scene", str(results.get("scene_spec") or results["scene"])]
    rows = results["methods"]
    plain = [m for m, r in rows.items() if not r.get("variant_of")]
    if plain and plain != list(method_names()):  # compare.py's default --methods
        cmd += ["--methods", ",".join(plain)]
    if results.get("seed", 0) != 0:
        cmd += ["--seed", str(results["seed"])]
    if results.get("arch", "cpu") != "cpu":
        cmd += ["--arch", str(results["arch"])]
    if results.get("preset") == "quick":
        cmd.append("--quick")
    for tag, r in rows.items():
        if r.get("variant_of"):
            over = {k: v for k, v in (r.get("config") or {}).items() if k != "preset"}
            cmd += ["--variant", f"'{tag}={r['variant_of']}:{json.dumps(over)}'"]
    return " ".join(cmd)


def provenance(results: dict) -> dict:
    """``{command, command_recorded, commit, dirty, version, date, machine, wall_s, wall_note}``
    of one results dict (``None`` where not recorded)."""
    p = results.get("provenance") if isinstance(results.get("provenance"), dict) else {}
    versions = results.get("versions") or {}
    out = {
        "command": p.get("command") or _reconstructed_command(results),
        "command_recorded": bool(p.get("command")),
        "commit": p.get("commit") or versions.get("gdgen_commit"),
        "dirty": p.get("dirty"),
        "version": p.get("version"),
        "date": p.get("date"),
        "machine": _machine_text(p.get("machine") or results.get("machine")),
    }
    if isinstance(p.get("wall_s"), (int, float)):
        out["wall_s"], out["wall_note"] = float(p["wall_s"]), "run"
    else:
        walls = [r.get("worker_wall_s") for r in results["methods"].values()]
        walls = [w for w in walls if isinstance(w, (int, float))]
        out["wall_s"] = float(sum(walls)) if walls else None
        out["wall_note"] = "sum of the method workers" if walls else None
    return out


def _duration(s: float | None) -> str:
    if s is None:
        return "not recorded"
    m, sec = divmod(int(round(s)), 60)
    return f"{m} min {sec} s" if m else f"{s:.1f} s"


def header(provs: list[dict]) -> str:
    """The provenance lines of a report (several results files: one line per distinct value)."""

    def distinct(fmt):
        vals = []
        for p in provs:
            v = fmt(p)
            if v not in vals:
                vals.append(v)
        return "; ".join(vals)

    def commit(p):
        c = p["commit"] or "not recorded"
        if p["dirty"]:
            c += " (uncommitted changes)"
        if p["version"]:
            c += f", version {p['version']}"
        return c

    def command(p):
        return f"`{p['command']}`" + ("" if p["command_recorded"] else " (reconstructed from the results)")

    walls = [p["wall_s"] for p in provs]
    wall = _duration(sum(walls)) if all(w is not None for w in walls) else "not recorded"
    notes = {p["wall_note"] for p in provs if p["wall_note"]}
    if notes == {"sum of the method workers"}:
        wall += " (sum of the method workers)"
    return "\n".join([
        f"Command: {distinct(command)}  ",
        f"Commit: {distinct(commit)}  ",
        f"Date: {distinct(lambda p: p['date'] or 'not recorded')}  ",
        f"Machine: {distinct(lambda p: p['machine'])}  ",
        f"Wall time: {wall}",
    ])


def _method_notes(results: dict) -> list[str]:
    lines = []
    cached = [m for m, r in results["methods"].items() if r.get("cached")]
    if cached:
        lines.append("Rows taken from the result cache (computed by an earlier run): " + ", ".join(cached) + ".")
    cv = {m: r["code_version"] for m, r in results["methods"].items() if r.get("code_version")}
    if cv:
        lines.append("Code version per row: " + ", ".join(f"{m} {v}" for m, v in cv.items()) + ".")
    return lines


# --------------------------------------------------------------------------- rendering
def _demote(md: str, levels: int) -> str:
    """Shift Markdown headings down ``levels`` levels (a scene's '##' inside a report's '##')."""
    if levels <= 0:
        return md
    return "\n".join(("#" * levels + line) if line.startswith("#") else line for line in md.split("\n"))


def scene_report(results_list: list[dict], *, demote: int = 0) -> str:
    """Each scene's table (:func:`gdcore.comparison.results_markdown`) after one provenance header."""
    parts = [header([provenance(r) for r in results_list]), ""]
    for r in results_list:
        parts.append(_demote(results_markdown(r), demote).rstrip("\n"))
        notes = _method_notes(r)
        if notes:
            parts += [""] + notes
        parts.append("")
    return "\n".join(parts).rstrip("\n") + "\n"


def tables_report(results_list: list[dict], methods: list[str] | None = None, *, demote: int = 0) -> str:
    """The paper's tables over several scenes (:func:`gdcore.comparison.paper_tables`): methods
    are every row tag in order of first appearance unless ``methods`` is given."""
    if methods is None:
        methods = []
        for r in results_list:
            methods += [m for m in r["methods"] if m not in methods]
    notes = []
    for r in results_list:
        notes += [f"{r['scene']}: {n}" for n in _method_notes(r)]
    body = _demote(paper_tables(results_list, methods), demote).rstrip("\n")
    return "\n".join([header([provenance(r) for r in results_list]), "", body] + ([""] + notes if notes else [])) + "\n"


def replace_marked(text: str, block: str, *, name: str = "the file") -> str:
    """``text`` with everything between :data:`BEGIN` and :data:`END` replaced by ``block``."""
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise ReportError(f"{name}: expected exactly one '{BEGIN}' and one '{END}' "
                          f"(found {text.count(BEGIN)} and {text.count(END)})")
    i, j = text.index(BEGIN), text.index(END)
    if j < i:
        raise ReportError(f"{name}: expected '{BEGIN}' before '{END}'")
    return text[:i + len(BEGIN)] + "\n" + block.rstrip("\n") + "\n" + text[j:]
