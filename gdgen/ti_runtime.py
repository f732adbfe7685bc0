"""One Taichi runtime per process.

``ti.init`` resets every field, so no module calls it directly: solvers call
:func:`ensure_init` (idempotent) and allocate their own fields/ndarrays afterwards.
Default float precision is f64 (gradient checks, stiff Newton solves); kernels that want
f32 for speed declare it on their fields explicitly.
"""
from __future__ import annotations

import os

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

_ARCH: str | None = None


def ensure_init(arch: str | None = None):
    """Initialise Taichi once on ``arch`` ('cpu' default, 'cuda', 'vulkan', ...).

    Returns the taichi module. Asking for a different arch after init raises.
    """
    global _ARCH
    import taichi as ti

    arch = arch or os.environ.get("GDGEN_ARCH", "cpu")
    if _ARCH is None:
        kwargs = {}
        if os.environ.get("GDGEN_TI_THREADS"):
            kwargs["cpu_max_num_threads"] = int(os.environ["GDGEN_TI_THREADS"])
        ti.init(arch=getattr(ti, arch), default_fp=ti.f64, offline_cache=True, log_level=ti.WARN, **kwargs)
        _ARCH = arch
    elif arch != _ARCH:
        raise RuntimeError(f"Taichi already initialised on '{_ARCH}', cannot switch to '{arch}' in one process")
    return ti


def current_arch() -> str | None:
    return _ARCH
