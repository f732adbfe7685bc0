"""A run's tasks as data: what one task is (:class:`Job`), what it holds while it runs
(:class:`Resources`), what it gave back (:class:`Outcome`), and the environment of the
processes a task starts (:func:`thread_env`, :func:`die_with_parent`).

Shared by the executors of :mod:`gdcore.scheduler` (the sequential one there, the Ray one in
:mod:`gdcore.ray_executor`) and the runners that build their tasks.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from typing import Any

#: the memory (MB) a task declares when nothing measured its peak yet
DEFAULT_MEMORY_MB = 1024.0
#: set by a Ray task for the processes it starts: the pid they must not outlive (see
#: :func:`die_with_parent`)
PARENT_ENV = "GDGEN_DIE_WITH_PARENT"
#: how to get Ray, in the one-line error of a run that asks for it without it
INSTALL_HINT = "install with pip install -e '.[cluster]'"


@dataclass(frozen=True)
class Resources:
    """What one task holds while it runs: CPU cores and resident memory (MB)."""

    num_cpus: int = 1
    memory_mb: float = DEFAULT_MEMORY_MB


@dataclass(frozen=True)
class Job:
    """One task of a run: ``label`` (progress and failure lines), ``payload`` (the argument of
    the executor's ``fn``; picklable) and the ``resources`` it declares."""

    label: str
    payload: Any
    resources: Resources = field(default_factory=Resources)


@dataclass(frozen=True)
class Outcome:
    """What a task gave back: ``value`` (``fn``'s return), or ``error`` (one line: why there is
    no value) with the ``traceback`` where there is one."""

    value: Any = None
    error: str | None = None
    traceback: str | None = None


#: the fewest threads Taichi's CPU backend is given: with ``cpu_max_num_threads=1`` the MPM
#: kernels of DiffMPM ran more than 7x slower than with 2 (a zoo door, quick preset: no fit
#: within 400 s against 57 s), so a one-CPU task keeps two Taichi threads
MIN_TAICHI_THREADS = 2


def thread_env(n: int) -> dict[str, str]:
    """The environment that keeps a process to about ``n`` threads: OpenMP / Torch intra-op
    (``OMP_NUM_THREADS``), MKL and OpenBLAS get ``n``; Taichi's CPU backend
    (``GDGEN_TI_THREADS``, read by :func:`gdcore.runtime.ensure_init` as
    ``cpu_max_num_threads``) gets ``max(n, MIN_TAICHI_THREADS)``."""
    n = max(1, int(n))
    return {"OMP_NUM_THREADS": str(n), "MKL_NUM_THREADS": str(n), "OPENBLAS_NUM_THREADS": str(n),
            "GDGEN_TI_THREADS": str(max(n, MIN_TAICHI_THREADS))}


def die_with_parent() -> None:
    """In a process started by a Ray task (``$GDGEN_DIE_WITH_PARENT`` = the task's pid): die
    with SIGKILL when that parent dies (Linux ``PR_SET_PDEATHSIG``), so a cancelled or killed
    task leaves no process behind. Elsewhere (the variable unset, not Linux): nothing."""
    want = os.environ.get(PARENT_ENV)
    if not want or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != int(want):  # the parent died before the request took effect
        os._exit(1)
