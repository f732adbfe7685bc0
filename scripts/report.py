#!/usr/bin/env python
"""Markdown tables from results.json files, headed by their command, commit, date, machine and wall time.

    python scripts/report.py docs/results/data/cabinet_default --out docs/results/cabinet_default.md
    python scripts/report.py docs/results/data/tables_default --tables --out docs/results/tables_default.md
    python scripts/report.py docs/results/data/cabinet_default --readme README.md
    python scripts/report.py --suite docs/results/data/zoo_quick/suite.json --out docs/results/zoo_quick.md

A path is a results.json, a directory holding one, or a directory whose subdirectories hold one
each (sorted). Without --tables every scene gets its own table; with --tables the scenes form the
paper's Table 1 / Table 2 / new-force / fit-time tables. --readme rewrites the part of that file
between '<!-- results:begin -->' and '<!-- results:end -->'. --suite renders a suite.json
(``compare.py --suite``) as its distribution tables. Outputs are written atomically.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from gdcore.report import (ReportError, load_results, replace_marked, results_files, scene_report,
                           tables_report, write_text_atomic)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="report.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("paths", nargs="+", metavar="RESULTS", help="results.json files or directories holding them")
    p.add_argument("--suite", action="store_true", help="the paths are suite.json files (compare.py --suite)")
    p.add_argument("--tables", action="store_true",
                   help="the paper's methods x scenes tables instead of one table per scene")
    p.add_argument("--methods", default=None,
                   help="comma-separated rows of --tables, in order (default: every row found)")
    p.add_argument("--title", default=None, help="a '# TITLE' line above the report")
    p.add_argument("--out", default=None, help="write the report here (default: print it)")
    p.add_argument("--readme", default=None, metavar="FILE",
                   help="rewrite FILE's section between the results markers with the report")
    return p


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    try:
        if a.suite:
            return _suite_report(a)
        results = [load_results(f) for f in results_files(a.paths)]
        methods = [m.strip() for m in a.methods.split(",") if m.strip()] if a.methods else None

        def render(demote: int) -> str:
            if a.tables:
                return tables_report(results, methods, demote=demote)
            return scene_report(results, demote=demote)

        doc = (f"# {a.title}\n\n" if a.title else "") + render(1)
        if a.out:
            write_text_atomic(a.out, doc)
            print(f"wrote {a.out}")
        if a.readme:
            path = Path(a.readme)
            try:
                text = path.read_text()
            except OSError as e:
                raise ReportError(f"{path}: cannot read ({e.strerror})") from None
            # inside the README the report sits under its '## Results' heading: one level deeper
            block = (f"**{a.title}**\n\n" if a.title else "") + render(2)
            write_text_atomic(path, replace_marked(text, block, name=str(path)))
            print(f"rewrote the results section of {path}")
        if not a.out and not a.readme:
            sys.stdout.write(doc)
    except ReportError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def _suite_report(a) -> int:
    from gdcore.suite import suite_markdown

    docs = []
    for f in a.paths:
        try:
            docs.append(suite_markdown(json.loads(Path(f).read_text())))
        except (OSError, ValueError, KeyError) as e:
            raise ReportError(f"{f}: expected a suite.json written by compare.py --suite ({type(e).__name__}: {e})") from None
    doc = (f"# {a.title}\n\n" if a.title else "") + "\n".join(docs)
    if a.out:
        write_text_atomic(a.out, doc)
        print(f"wrote {a.out}")
    else:
        sys.stdout.write(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())
