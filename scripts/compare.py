#!/usr/bin/env python
"""Reproduce the paper's comparison on one scene (or all): see `python scripts/compare.py --help`.

Example: python scripts/compare.py --scene cabinet
Over a scene suite (per-family distribution tables): python scripts/compare.py --suite zoo [--families F1,F2]
[--limit N]; see `python scripts/compare.py --suite zoo --help`.
"""
import os
import sys

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

from gdcore.comparison import main  # noqa: E402
from gdcore.suite import main as suite_main, wants_suite  # noqa: E402

if __name__ == "__main__":
    sys.exit(suite_main() if wants_suite(sys.argv[1:]) else main())
