"""gdcore.report / scripts/report.py on small synthetic results.json files (no method is run)."""
from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from gdcore.report import (BEGIN, END, ReportError, header, load_results, provenance, replace_marked,
                           results_files, scene_report, tables_report)

ROOT = Path(__file__).resolve().parents[1]


def _cli():
    spec = importlib.util.spec_from_file_location("report_cli", ROOT / "scripts" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.main


def _results(scene="toy", cd=0.01234, fit_s=12.3, with_provenance=False) -> dict:
    """A results.json as gdcore.comparison.run_comparison writes it: two rows, one failed, one variant."""
    r = {
        "scene": scene, "scene_spec": scene, "representation": "points", "n_points": 10,
        "frames": {"observed": 4, "future": 3}, "bbox_diag_m": 1.0, "seed": 0, "preset": "quick", "arch": "cpu",
        "versions": {"python": "3.x", "gdgen_commit": "abc1234"},
        "machine": {"platform": "Linux-test", "processor": "x86_64", "cpu_count": 2, "hostname_hash": "0"},
        "skipped": ["no floor contact (scene has no floor)"],
        "trivial": {"static_rest": {"observed": {"chamfer": 0.5, "l2": 0.25}, "future": {"chamfer": 0.75, "l2": 0.5}},
                    "hold_last": {"future": {"chamfer": 0.125, "l2": 0.0625}}},
        "methods": {
            "gdgen": {"method": "gdgen", "status": "ok", "fit_time_s": fit_s, "peak_rss_mb": 321.0,
                      "worker_wall_s": 20.0, "config": {"preset": "quick"},
                      "segments": {"observed": {"status": "ok", "chamfer": cd, "l2": 2 * cd, "rollout_time_s": 0.5},
                                   "future": {"status": "ok", "chamfer": 3 * cd, "l2": 4 * cd, "rollout_time_s": 0.25}}},
            "spring_gaus": {"method": "spring_gaus", "status": "failed", "reason": "Diverged: boom",
                            "worker_wall_s": 5.0, "segments": {}},
            "gdgen-paper": {"method": "gdgen", "status": "ok", "fit_time_s": 1.0, "worker_wall_s": 7.0,
                            "variant_of": "gdgen", "config": {"preset": "quick", "fit": {"joint_anchors": False}},
                            "segments": {"observed": {"status": "ok", "chamfer": 0.02, "l2": 0.03, "rollout_time_s": 0.1}}},
        },
    }
    if with_provenance:
        r["provenance"] = {"command": "python scripts/compare.py --scene toy --quick", "commit": "def5678",
                           "dirty": True, "version": "0.1.0", "date": "2026-01-02T03:04:05Z",
                           "machine": "test box, 2 CPUs", "wall_s": 125.0}
        r["methods"]["gdgen"]["cached"] = True
        r["methods"]["gdgen"]["code_version"] = "gdgen 9"
    return r


def _write(tmp_path: Path, name: str, data: dict) -> Path:
    d = tmp_path / name
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(data))
    return d / "results.json"


def test_fallback_provenance_uses_versions_and_machine_and_reconstructs_the_command():
    r = _results()
    p = provenance(r)
    assert p["commit"] == r["versions"]["gdgen_commit"]
    assert p["date"] is None and not p["command_recorded"]
    assert "Linux-test" in p["machine"] and "2 CPUs" in p["machine"]
    # the command is rebuilt from what the file says was run: all rows but the variant, --quick, the variant
    assert p["command"].startswith("python scripts/compare.py --scene toy --methods gdgen,spring_gaus --quick")
    assert "--variant 'gdgen-paper=gdgen:" in p["command"] and '"joint_anchors": false' in p["command"]
    # no recorded run time: the workers' wall times, labelled as such
    walls = sum(m["worker_wall_s"] for m in r["methods"].values())
    assert p["wall_s"] == pytest.approx(walls)
    h = header([p])
    assert "(reconstructed from the results)" in h and "Date: not recorded" in h
    assert f"{walls:.1f} s (sum of the method workers)" in h


def test_recorded_provenance_wins_and_cached_rows_are_named():
    r = _results(with_provenance=True)
    p = provenance(r)
    for key in ("command", "commit", "date", "machine"):
        assert p[key] == r["provenance"][key]
    md = scene_report([r])
    assert f"`{r['provenance']['command']}`" in md and "reconstructed" not in md
    assert "def5678 (uncommitted changes), version 0.1.0" in md
    assert "Wall time: 2 min 5 s" in md  # 125 s
    assert "cache" in md and "gdgen gdgen 9" in md


def test_scene_report_cells_come_from_the_file():
    r = _results(cd=0.04321, fit_s=54.3)
    md = scene_report([r], demote=1)
    row = next(line for line in md.splitlines() if line.startswith("| gdgen |"))
    seg = r["methods"]["gdgen"]["segments"]
    for s in ("observed", "future"):
        assert f"{seg[s]['chamfer']:.4f}" in row and f"{seg[s]['l2']:.4f}" in row
    assert f"{r['methods']['gdgen']['fit_time_s']:.1f}" in row
    # the failed row is "- [n]" with its reason as a footnote
    failed = next(line for line in md.splitlines() if line.startswith("| spring_gaus |"))
    assert "- [1]" in failed and "[1] spring_gaus: Diverged: boom" in md
    # the scene heading is demoted under the report's own heading level
    assert any(line.startswith("### toy [points]") for line in md.splitlines())


def test_compile_time_and_budget_cuts_are_reported():
    r = _results(cd=0.04321, fit_s=54.3)
    r["methods"]["gdgen"]["compile_time_s"] = 12.25
    r["methods"]["gdgen"]["info"] = {"budget_cut": "wall-time cap max_fit_seconds = 5 s reached after 2 of 9"}
    md = scene_report([r], demote=1)
    header = next(line for line in md.splitlines() if line.startswith("| method |")).split(" | ")
    row = next(line for line in md.splitlines() if line.startswith("| gdgen |")).split(" | ")
    assert row[header.index("compile s")] == "12.2" and row[header.index("fit s")] == "54.3"
    assert "- gdgen fit cut short by its budget: wall-time cap max_fit_seconds = 5 s reached after 2 of 9" in md


def test_tables_report_spans_scenes_and_rows_in_order():
    a, b = _results("alpha", cd=0.011), _results("beta", cd=0.022)
    md = tables_report([a, b])
    assert "alpha [points]" in md and "beta [points]" in md
    table1 = md.split("### Table 2")[0]
    row = next(line for line in table1.splitlines() if line.startswith("| gdgen |"))
    assert row.index(f"{0.011:.4f}") < row.index(f"{0.022:.4f}")
    order = [line.split("|")[1].strip() for line in table1.splitlines() if line.startswith("| ") and "---" not in line]
    assert order[-3:] == ["gdgen", "spring_gaus", "gdgen-paper"]
    assert tables_report([a, b], ["gdgen"]).count("| spring_gaus |") == 0


def test_replace_marked_rewrites_only_the_marked_part():
    text = f"intro\n{BEGIN}\nold table\n{END}\noutro\n"
    new = replace_marked(text, "new table\n")
    assert new == f"intro\n{BEGIN}\nnew table\n{END}\noutro\n"
    assert replace_marked(new, "new table") == new  # idempotent
    with pytest.raises(ReportError, match="README.md: expected exactly one"):
        replace_marked("no markers", "x", name="README.md")
    with pytest.raises(ReportError, match="before"):
        replace_marked(f"{END}\n{BEGIN}\n", "x")


def test_bad_results_files_are_named(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ReportError, match=r"bad\.json: expected JSON"):
        load_results(bad)
    bad.write_text(json.dumps({"scene": "x"}))
    with pytest.raises(ReportError, match=r"bad\.json: representation: expected"):
        load_results(bad)
    with pytest.raises(ReportError, match="no such file"):
        results_files([tmp_path / "missing"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReportError, match="found none"):
        results_files([tmp_path / "empty"])


def test_cli_writes_the_report_and_the_readme_section(tmp_path, capsys):
    _write(tmp_path / "data", "alpha", _results("alpha", with_provenance=True))
    _write(tmp_path / "data", "beta", _results("beta"))
    readme = tmp_path / "README.md"
    readme.write_text(f"# project\n\n## Results\n\n{BEGIN}\nSTALE TABLE\n{END}\n\n## Links\n")
    out = tmp_path / "tables.md"
    main = _cli()
    assert main([str(tmp_path / "data"), "--tables", "--title", "Tables", "--out", str(out),
                 "--readme", str(readme)]) == 0
    report = out.read_text()
    assert report.startswith("# Tables\n\nCommand: ")
    assert "alpha [points]" in report and "beta [points]" in report
    text = readme.read_text()
    assert text.startswith("# project\n\n## Results\n\n") and text.endswith(f"{END}\n\n## Links\n")
    assert "STALE TABLE" not in text and "**Tables**" in text and "#### Table 1" in text
    # a bad input is one line naming the file, exit code 2
    (tmp_path / "broken.json").write_text("[]")
    assert main([str(tmp_path / "broken.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "broken.json" in err[0]


def test_reconstructed_command_omits_the_default_method_list():
    from gdcore.methods import method_names

    r = _results()
    row = r["methods"]["gdgen"]
    r["methods"] = {m: dict(row, method=m) for m in method_names()}  # every built-in method, no variant
    assert provenance(r)["command"] == "python scripts/compare.py --scene toy --quick"
