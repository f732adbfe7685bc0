import os

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest


@pytest.fixture(scope="session", autouse=True)
def taichi_runtime():
    """The one Taichi runtime of the test process (cpu, f64), as a solver would start it:
    tests also launch kernels directly, without building a solver first."""
    from gdcore.runtime import ensure_init

    ensure_init()
