"""The Ray executor of :mod:`gdcore.scheduler`: a run's tasks on Ray workers.

Imported only when a run asks for more than one worker or for a cluster
(:func:`gdcore.scheduler.make_executor`), so nothing else imports Ray.

- Where: the cluster at ``address`` (``--ray-address`` or ``$RAY_ADDRESS``); else the Ray
  instance this process already started (``ray.init`` by the caller); else a local instance
  with ``workers`` CPUs whose workers run at the caller's priority (no niceness increment;
  Ray's default adds 15), started here and shut down by :meth:`RayExecutor.close`. On a
  cluster every node needs this package (the same checkout) and the run directory on a
  filesystem all nodes see: a task writes its cache entry there as a sequential run does.
- At most ``workers`` tasks are in flight; each is submitted with its ``num_cpus`` and its
  ``memory`` (bytes; capped at the largest node's memory so that it can always be placed),
  and runs with :func:`gdcore.jobs.thread_env` of its CPUs.
- A worker that dies under a task (killed, crashed, out of memory) gets the task once more
  (``max_retries=1``); a task that fails again, or raises, is an ``Outcome`` with the reason.
- Interrupted (Ctrl-C, or the consumer stops early): the tasks in flight are cancelled with
  ``force=True``; the processes a task started die with it (``PR_SET_PDEATHSIG``), so no
  half-written entry gets committed and the locks are released.
"""
from __future__ import annotations

import logging
import os

import ray
from ray import exceptions as rex

from gdcore.jobs import PARENT_ENV, Outcome, thread_env

#: how many times a task whose worker died is run again
MAX_RETRIES = 1


def _call(fn, payload, threads):
    """Runs in the Ray worker: the task's thread counts and parent pid in the environment the
    processes it starts inherit, then the same ``fn`` a sequential run calls."""
    os.environ.update(thread_env(threads))
    os.environ[PARENT_ENV] = str(os.getpid())
    return fn(payload, threads)


_remote_call = ray.remote(max_retries=MAX_RETRIES)(_call)


class RayExecutor:
    """``workers`` tasks in flight on Ray (see the module docstring)."""

    in_process = False

    def __init__(self, workers: int, address: str | None = None):
        self.workers = int(workers)
        address = address or os.environ.get("RAY_ADDRESS") or None
        self._owned = False
        if ray.is_initialized():
            self._place = "this process's Ray instance"
        elif address:
            ray.init(address=address, logging_level=logging.WARNING)
            self._place = f"cluster {address}"
        else:
            # Ray adds 15 to its workers' niceness by default; a method worker they start then
            # yields to every other process, and on a shared machine a run on Ray is several
            # times slower than the same run sequential (at the caller's niceness)
            ray.init(num_cpus=self.workers, include_dashboard=False, logging_level=logging.WARNING,
                     _system_config={"worker_niceness": 0})
            self._owned = True
            self._place = "local"
        mems = [n.get("Resources", {}).get("memory", 0.0) for n in ray.nodes() if n.get("Alive")]
        self._max_memory = max(mems) if mems else 0.0

    def where(self) -> str:
        return f"on Ray, {self._place}, {self.workers} worker{'s' if self.workers != 1 else ''}"

    def _submit(self, fn, job):
        r = job.resources
        opts = {"num_cpus": r.num_cpus, "name": job.label[:200]}
        mem = float(r.memory_mb) * 2 ** 20
        if self._max_memory > 0:
            mem = min(mem, self._max_memory)
        if mem > 0:
            opts["memory"] = int(mem)
        return _remote_call.options(**opts).remote(fn, job.payload, r.num_cpus)

    @staticmethod
    def _outcome(ref) -> Outcome:
        try:
            return Outcome(value=ray.get(ref))
        except rex.RayTaskError as e:  # fn raised: its own exception is the reason
            cause = e.cause if getattr(e, "cause", None) is not None else e
            return Outcome(error=f"{type(cause).__name__}: {' '.join(str(cause).split())[:500]}", traceback=str(e))
        except rex.OutOfMemoryError as e:
            return Outcome(error=f"out of memory: Ray stopped the task's worker ({_first_line(e)})")
        except rex.WorkerCrashedError as e:
            return Outcome(error=f"its Ray worker died (killed or crashed) on {MAX_RETRIES + 1} attempts "
                                 f"({_first_line(e)})")
        except rex.TaskCancelledError:
            return Outcome(error="cancelled")
        except rex.RayError as e:  # node lost, object lost, ...
            return Outcome(error=f"Ray: {type(e).__name__}: {_first_line(e)}")

    def run(self, fn, jobs):
        it = iter(jobs)
        pending: dict = {}
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < self.workers:
                    job = next(it, None)
                    if job is None:
                        exhausted = True
                    else:
                        pending[self._submit(fn, job)] = job
                if not pending:
                    return
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    yield pending.pop(ref), self._outcome(ref)
        except BaseException:  # Ctrl-C, SIGTERM, or the consumer closed us: stop what is running
            for ref in pending:
                ray.cancel(ref, force=True)
            if pending:
                ray.wait(list(pending), num_returns=len(pending), timeout=30)
            raise

    def close(self) -> None:
        if self._owned and ray.is_initialized():
            ray.shutdown()
        self._owned = False


def _first_line(e: BaseException) -> str:
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return lines[0][:300] if lines else type(e).__name__
