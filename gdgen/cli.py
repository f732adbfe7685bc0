"""`gdgen` command line: validate / fit / simulate.

Each subcommand lives with its concept and registers itself here:
``scenes.cli`` (validate), ``gdgen.fit.cli`` (fit), ``gdgen.sim.cli`` (simulate).
Bad input prints one line ``error: FILE: FIELD: expected ...`` and exits 2; ``--debug``
shows the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

_SUBCOMMANDS = ["scenes.cli", "gdgen.fit.cli", "gdgen.sim.cli"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gdgen", description="Scannable physical world models (GDGen).")
    p.add_argument("--debug", action="store_true", help="show Python tracebacks on errors")
    sub = p.add_subparsers(dest="command", required=True)
    for mod in _SUBCOMMANDS:
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as e:  # a subcommand whose module is not written yet
            if e.name and mod.startswith(e.name):
                continue
            raise
        m.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, KeyError) as e:
        if args.debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
