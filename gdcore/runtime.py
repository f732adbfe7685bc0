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
import time

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

_ARCH: str | None = None

#: Taichi's ``advanced_optimization`` IR passes, off unless ``TI_ADVANCED_OPTIMIZATION=1``: with
#: them the reduced solver's Hessian kernel took 76 CPU s to compile, without 5 CPU s, and ran
#: the same (4.1 vs 3.2 ms a launch at 2,000 points, identical results); LLVM still optimises
#: the code. See docs/decisions.md ("Kernel compile time").
ADVANCED_OPTIMIZATION = False

#: Taichi compile time of this process: [seconds, specialisations] (see :func:`compile_seconds`)
_COMPILE = [0.0, 0]
_COMPILE_BY_KERNEL: dict[str, float] = {}  # kernel name (+ " (adjoint)") -> seconds
_LAUNCHED: set[int] = set()  # ids of the compiled kernels (C++ objects, kept alive by Taichi) launched once
_CLOCK_ON = False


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
        if not os.environ.get("TI_ADVANCED_OPTIMIZATION"):
            kwargs["advanced_optimization"] = ADVANCED_OPTIMIZATION
        if os.environ.get("GDGEN_TI_THREADS"):
            kwargs["cpu_max_num_threads"] = int(os.environ["GDGEN_TI_THREADS"])
        ti.init(arch=getattr(ti, arch), default_fp=ti.f64, offline_cache=True, log_level=ti.WARN, **kwargs)
        _ARCH = arch
        _install_compile_clock()
    elif arch != _ARCH:
        raise RuntimeError(f"Taichi already initialised on '{_ARCH}', cannot switch to '{arch}' in one process")
    return ti


def current_arch() -> str | None:
    """The initialised arch, or None before :func:`ensure_init`."""
    return _ARCH


def compile_seconds() -> tuple[float, int]:
    """(seconds, count) of Taichi kernel compilations in this process so far.

    A kernel specialisation (one kernel, one set of template arguments, forward or adjoint) is
    compiled on its first launch: Python AST -> Taichi IR (``Kernel.materialize``), then the
    backend compile (LLVM, or a load from the offline cache when it has the kernel). The clock
    adds the time of that materialisation and of the first launch of each specialisation (which
    includes one execution of the kernel: negligible next to a compile, the cost of not
    reaching into the backend). A warm offline cache makes these seconds the cache-load time.
    Later launches are not counted. Zero before :func:`ensure_init`, or if this Taichi's
    internals differ from the ones the clock wraps (taichi 1.7.x, pinned).
    """
    return _COMPILE[0], _COMPILE[1]


def compile_breakdown(top: int | None = None) -> dict[str, float]:
    """Seconds of :func:`compile_seconds` per kernel (adjoints named "NAME (adjoint)"), the
    slowest first; ``top``: only that many."""
    items = sorted(_COMPILE_BY_KERNEL.items(), key=lambda kv: -kv[1])
    return dict(items[:top] if top else items)


def _add_compile(seconds: float, count: int = 1, kernel=None) -> None:
    _COMPILE[0] += seconds
    _COMPILE[1] += count
    if kernel is not None:
        name = getattr(getattr(kernel, "func", None), "__name__", "?")
        if str(getattr(kernel, "autodiff_mode", "")).endswith("REVERSE"):
            name += " (adjoint)"
        _COMPILE_BY_KERNEL[name] = _COMPILE_BY_KERNEL.get(name, 0.0) + seconds


def _install_compile_clock() -> None:
    """Wrap ``Kernel.materialize`` and ``Kernel.launch_kernel`` (once per process) to time
    first launches; see :func:`compile_seconds`."""
    global _CLOCK_ON
    if _CLOCK_ON:
        return
    try:
        from taichi.lang.kernel_impl import Kernel
    except ImportError:
        return
    if not (hasattr(Kernel, "materialize") and hasattr(Kernel, "launch_kernel")):
        return
    materialize, launch_kernel = Kernel.materialize, Kernel.launch_kernel

    def timed_materialize(self, key=None, args=None, arg_features=None):
        if key is not None and key in self.compiled_kernels:
            return materialize(self, key, args, arg_features)
        t0 = time.perf_counter()
        try:
            return materialize(self, key, args, arg_features)
        finally:
            _add_compile(time.perf_counter() - t0, count=0, kernel=self)  # counted at its first launch

    def timed_launch(self, t_kernel, *args):
        if id(t_kernel) in _LAUNCHED:
            return launch_kernel(self, t_kernel, *args)
        _LAUNCHED.add(id(t_kernel))
        t0 = time.perf_counter()
        try:
            return launch_kernel(self, t_kernel, *args)
        finally:
            _add_compile(time.perf_counter() - t0, kernel=self)

    Kernel.materialize = timed_materialize
    Kernel.launch_kernel = timed_launch
    _CLOCK_ON = True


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
        first = id(t_kernel) not in _LAUNCHED
        _LAUNCHED.add(id(t_kernel))
        t0 = time.perf_counter()
        self._compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
        _add_compile(time.perf_counter() - t0, count=int(first), kernel=k)  # the compile if first (else a lookup)
        self._prog = prog
        self._ctx = ctx

    def launch(self):
        if self.fast:
            self._prog.launch_kernel(self._compiled, self._ctx)
        else:
            self.kernel(*self.args)
