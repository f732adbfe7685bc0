"""Where a run's tasks execute: one after another in this process, or spread over Ray workers.

A run (one scene's table, a suite, a budget sweep) is a stream of independent tasks. Each is
a :class:`gdcore.jobs.Job`: a label for the progress line, a picklable payload, and the
:class:`~gdcore.jobs.Resources` it holds while it runs. An executor calls
``fn(payload, threads)`` for every job and yields ``(job, Outcome)`` as each one finishes:

- :class:`SequentialExecutor` (``--workers 1``): in order, in this process, ``threads=None``
  (the thread counts of the environment are left as they are);
- ``gdcore.ray_executor.RayExecutor`` (``--workers N > 1`` or ``--ray-address``): at most N
  jobs in flight on a local Ray instance or an existing cluster; each declares its CPUs and
  memory and runs with the thread counts of Torch, Taichi and the BLAS libraries set from its
  CPUs (:func:`gdcore.jobs.thread_env`). Ray is imported only on that path
  (:func:`make_executor`).

``fn`` is the same function on both paths, so a task computes the same thing wherever it runs.
A task that raises, runs out of memory or loses its worker is an
:class:`~gdcore.jobs.Outcome` with an ``error`` and the other tasks go on. :func:`run_jobs`
draws one progress bar for the run (tasks done / total, ETA) and prints each failure as it
happens.
"""
from __future__ import annotations

import sys
import traceback
from typing import Any, Callable, Iterable, Iterator, Protocol

from gdcore.jobs import INSTALL_HINT, Job, Outcome


class Executor(Protocol):
    workers: int
    in_process: bool  # fn runs in this process (it need not be picklable)

    def where(self) -> str:
        """Where the tasks run, e.g. ``on Ray, local, 2 workers``."""

    def run(self, fn: Callable[[Any, int | None], Any], jobs: Iterable[Job]) -> Iterator[tuple[Job, Outcome]]:
        """``fn(job.payload, threads)`` for every job; yields (job, outcome) as each finishes."""

    def close(self) -> None:
        """Release what the executor started."""


def _one_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {' '.join(str(e).split())}"


class SequentialExecutor:
    """Every job in order, in this process: ``fn(payload, None)`` (``fn`` may be a closure)."""

    workers = 1
    in_process = True

    def where(self) -> str:
        return "in this process, one at a time"

    def run(self, fn, jobs):
        for job in jobs:
            try:
                value = fn(job.payload, None)
            except Exception as e:  # one task's error is its row's reason, the others still run
                yield job, Outcome(error=_one_line(e), traceback=traceback.format_exc())
                continue
            yield job, Outcome(value=value)

    def close(self) -> None:
        pass


def add_worker_arguments(p) -> None:
    """``--workers N`` and ``--ray-address ADDR`` (see :func:`make_executor`)."""
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="run N tasks (scene x method x seed x variant) at a time on Ray: a local Ray instance, or the "
                        f"cluster of --ray-address; 1 (default): one after another in this process ({INSTALL_HINT})")
    p.add_argument("--ray-address", default=None, metavar="ADDR",
                   help="an existing Ray cluster (e.g. ray://head:10001 or head:6379; default $RAY_ADDRESS when "
                        "--workers > 1); its nodes need this package and the output directory on a shared filesystem")


def executor_from_args(args) -> "Executor":
    """:func:`make_executor` of the ``--workers`` / ``--ray-address`` flags."""
    return make_executor(args.workers, args.ray_address)


def make_executor(workers: int = 1, address: str | None = None) -> Executor:
    """``workers`` 1 and no ``address``: :class:`SequentialExecutor`. Otherwise a Ray executor
    with ``workers`` jobs in flight: on the cluster at ``address`` when given, else on a local
    Ray instance it starts (or the one this process already started). Raises ValueError (one
    line) for ``workers < 1`` or when Ray is not installed."""
    if workers < 1:
        raise ValueError(f"--workers: expected a positive number of parallel tasks, got {workers}")
    if workers == 1 and not address:
        return SequentialExecutor()
    try:
        import ray  # noqa: F401  (only to say clearly that it is missing)
    except ImportError:
        raise ValueError(f"--workers {workers}: Ray is not installed ({INSTALL_HINT})") from None
    from gdcore.ray_executor import RayExecutor

    return RayExecutor(workers, address)


class Progress:
    """One bar for a run (tasks done / total, ETA) on stderr, and one line per failed task."""

    def __init__(self, total: int, desc: str = "tasks", enabled: bool = True, log: Callable[[str], None] | None = None):
        from tqdm import tqdm

        self.total = total
        self.enabled = enabled
        self.failed = 0
        self.log = log or _log_stderr
        self._bar = tqdm(total=total, desc=desc, unit="task", disable=not enabled, file=sys.stderr)

    def done(self, label: str, failure: str | None = None) -> None:
        if failure:
            self.failed += 1
            self.log(f"failed: {label}: {' '.join(str(failure).split())[:300]}")
        self._bar.set_postfix_str(label if not self.failed else f"{label}; {self.failed} failed")
        self._bar.update(1)

    def drop(self, n: int) -> None:
        """``n`` planned tasks will not run (their scene could not be built)."""
        self.total -= n
        self._bar.total = self.total
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()


def _log_stderr(msg: str) -> None:
    from tqdm import tqdm

    tqdm.write(msg, file=sys.stderr)


def run_jobs(executor: Executor, fn: Callable[[Any, int | None], Any], jobs: Iterable[Job], progress: Progress,
             failure: Callable[[Outcome], str | None] | None = None) -> Iterator[tuple[Job, Outcome]]:
    """The executor's (job, outcome) stream with the progress bar kept: first the line saying
    where the tasks run (``8 tasks on Ray, local, 2 workers``), then one bar step per finished
    task and a line for each failure (``failure(outcome)``: why the outcome counts as failed,
    None if it does not; default: its ``error``)."""
    failure = failure or (lambda o: o.error)
    if progress.enabled:
        progress.log(f"{progress.total} task{'s' if progress.total != 1 else ''} {executor.where()}")
    try:
        for job, outcome in executor.run(fn, jobs):
            progress.done(job.label, failure(outcome))
            yield job, outcome
    finally:
        progress.close()
