"""One Taichi runtime per process, started explicitly and late.

``ti.init`` resets every field, so no module calls it directly, and importing a module
(kernel definitions included: ``@ti.kernel`` needs no runtime) never starts Taichi. Solvers
call :func:`ensure_init` (idempotent) when they are built, and allocate their own
fields/ndarrays afterwards; :class:`PreparedLaunch` joins the runtime the same way.
Default float precision is f64 (gradient checks, stiff Newton solves); kernels that want
f32 for speed declare it on their fields explicitly.
"""
from __future__ import annotations

import os

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

_ARCH: str | None = None


def planned_arch() -> str:
    """The arch Taichi runs (or will run) on: the initialised one, else ``$GDGEN_ARCH``, else 'cpu'.
    Lets kernel modules choose compile-time options at import without starting Taichi."""
    return _ARCH or os.environ.get("GDGEN_ARCH", "cpu")


def ensure_init(arch: str | None = None):
    """Initialise Taichi once on ``arch`` (default :func:`planned_arch`: 'cpu' unless
    ``$GDGEN_ARCH``; or 'cuda', 'vulkan', ...).

    Returns the taichi module. Asking for a different arch after init raises.
    """
    global _ARCH
    import taichi as ti

    arch = arch or planned_arch()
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
    """The initialised arch, or None before :func:`ensure_init`."""
    return _ARCH


class PreparedLaunch:
    """A Taichi kernel bound once to fixed argument buffers, relaunched without re-binding.

    ``kernel(*args)`` costs ~13 us of Python-side argument processing per NumPy array on this
    machine (dtype/shape checks, template lookup, a fresh launch context), more than the work of
    the small per-step kernels of the reduced solver (a 6-array stress launch: ~95 us overhead
    for ~40 us of compute). On the CPU backend a kernel reads and writes NumPy memory in place,
    so a launch context that holds the buffers' addresses can be reused: ``launch()`` then costs
    ~13 us. The caller writes new inputs *into* the bound arrays (``np.matmul(..., out=)``,
    ``arr[...] = ...``) and reads outputs from them; rebinding (new arrays) needs a new
    PreparedLaunch. Arrays must be C-contiguous of the annotated dtype (f64 or i32) and ndim; scalars are
    fixed at bind time.

    Uses Taichi's kernel-launch internals (taichi 1.7.x, pinned); on another arch, another
    Taichi, a kernel with a return value or any failure to bind, ``launch()`` falls back to the
    ordinary call ``kernel(*args)`` with the same buffers (``self.fast`` says which path)."""

    def __init__(self, kernel, *args):
        ensure_init(current_arch())  # binding needs the runtime: join the process's (default: start it)
        self.kernel = kernel
        self.args = args  # keeps the buffers alive: the launch context holds raw addresses
        self.fast = False
        if current_arch() == "cpu":
            try:
                self._bind()
                self.fast = True
            except Exception:  # any internal-API mismatch: ordinary launches (same results)
                self.fast = False

    def _bind(self):
        import numpy as np
        from taichi.lang import impl
        from taichi.types import ndarray_type, primitive_types

        k = self.kernel._primal
        if k.return_type is not None or len(k.arguments) != len(self.args):
            raise TypeError("kernels with a return value are not prepared")
        key = k.ensure_compiled(*self.args)
        t_kernel = k.compiled_kernels[key]
        ctx = t_kernel.make_launch_context()
        for i, (a, arg) in enumerate(zip(self.args, k.arguments)):
            ann = arg.annotation
            if isinstance(ann, ndarray_type.NdarrayType):
                want = (np.float64 if ann.dtype == primitive_types.f64
                        else np.int32 if ann.dtype == primitive_types.i32 else None)
                if not (isinstance(a, np.ndarray) and a.flags.c_contiguous and a.ndim == ann.ndim
                        and want is not None and a.dtype == want):
                    raise TypeError(f"argument {i}: a C-contiguous float64 or int32 array (as annotated) of "
                                    f"ndim {ann.ndim} is needed")
                ctx.set_arg_external_array_with_shape((i,), int(a.ctypes.data), a.nbytes, a.shape, 0)
            elif id(ann) in primitive_types.real_type_ids:
                ctx.set_arg_float((i,), float(a))
            elif id(ann) in primitive_types.integer_type_ids:
                ctx.set_arg_int((i,), int(a))
            else:
                raise TypeError(f"argument {i}: unsupported annotation {ann}")
        prog = impl.get_runtime().prog
        self._compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        self._prog = prog
        self._ctx = ctx

    def launch(self):
        if self.fast:
            self._prog.launch_kernel(self._compiled, self._ctx)
        else:
            self.kernel(*self.args)
