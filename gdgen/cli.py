"""`gdgen` command line: validate / import / fit / simulate / view.

Each subcommand lives with its concept and registers itself here:
``scenes.cli`` (validate, import), ``gdgen.fit.cli`` (fit), ``gdgen.sim.cli`` (simulate),
``gdgen.viewer.cli`` (view).
Bad input (``ValueError`` incl. :class:`scenes.errors.SceneError`, ``FileNotFoundError``,
``KeyError``) prints one line ``error: FILE: FIELD: expected ...`` and exits 2; any other
exception is one line too, exit 1 (``error: the simulation diverged: ...`` for
:class:`gdcore.methods.Diverged`, ``error: internal error ...`` otherwise). ``--debug`` shows
the traceback.
"""
from __future__ import annotations

import argparse
import importlib
import sys

_SUBCOMMANDS = ["scenes.cli", "gdgen.fit.cli", "gdgen.sim.cli", "gdgen.viewer.cli"]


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
    except (ValueError, FileNotFoundError, KeyError, IsADirectoryError, PermissionError) as e:
        # bad input (SceneError is a ValueError): one line naming file, field, expectation
        if args.debug:
            raise
        print(f"error: {_one_line(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # not bad input: still one line, the traceback with --debug
        if args.debug:
            raise
        from gdcore.methods import Diverged

        if isinstance(e, Diverged):  # a numerical failure that was detected: say so
            print(f"error: the simulation diverged: {_one_line(e)}", file=sys.stderr)
        else:
            print(f"error: internal error {type(e).__name__}: {_one_line(e)} (rerun with --debug for the traceback)",
                  file=sys.stderr)
        return 1


def _one_line(e: BaseException) -> str:
    """The exception message on one line (KeyError's repr quotes dropped)."""
    msg = e.args[0] if isinstance(e, KeyError) and len(e.args) == 1 else str(e)
    return " ".join(str(msg).split()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
