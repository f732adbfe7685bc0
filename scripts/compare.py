#!/usr/bin/env python
"""Reproduce the paper's comparison on one scene (or all): see `python scripts/compare.py --help`.

Example: python scripts/compare.py --scene cabinet
"""
import os
import sys

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

from gdcore.comparison import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
