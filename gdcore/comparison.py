"""The comparison runner behind ``scripts/compare.py``: every method, one scene, one metric, timed.

Each method runs in its own worker process (``python -m gdcore.comparison worker ...``) so that

- its peak memory is its own (the table's "peak RSS" is the worker's ``ru_maxrss``: Python,
  Torch and Taichi allocations together; workers start with glibc's ``MALLOC_ARENA_MAX=2``
  unless the environment sets it, see :func:`worker_env`),
- a crash or a Taichi runtime left in a bad state cannot take the other methods down,
- a finished method's result is on disk (``DIR/methods/<method>/result.json`` plus its
  predictions) before the next one starts, so an interrupted run loses nothing.

Each row is a task (:class:`MethodTask`: scene, method, seed, variant) run by :func:`run_task`
(that is :func:`run_method`) on an executor of :mod:`gdcore.scheduler`: one after another in
this process, or ``--workers N`` at a time on Ray, where a Ray worker calls the same function in
the same run directory; a scene's table (:func:`plan_comparison`, :func:`finish_comparison`) is
the same wherever its rows ran, and :func:`run_scenes` streams the rows of many scenes (a suite)
through one executor.

A rerun takes a row from that cache entry (:mod:`gdcore.cache`) only if it was made by the same
code (:mod:`gdcore.provenance`: package version + the method's source files) for the same scene
content and config, and every file reads back with the sha256 recorded when it was written;
otherwise it says which file or input differs and recomputes. Each row says which code made
it (``code_version``) and whether it was ``cached``; the run's report lists what it wrote, what
it kept from the cache and what it did not write and why.

Scoring (``gdcore.metrics``): Chamfer on coordinates divided by the rest bounding-box diagonal
(sum of the two mean squared NN distances), averaged over frames, and the tracked L2 where
the segment is tracked. Every rollout is a physics rollout of the fitted system from its initial
state (``gdcore.methods``). The kinematic fit of per-frame free handles (GDGen's eigenmodes) is
reported in its own column, never as reconstruction.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gdcore.cache import Entry, cache_inputs, cache_key, scene_digest, write_npz_atomic
from gdcore.io import write_json_atomic, write_text_atomic
from gdcore.methods import method_names
from gdcore.metrics import score_segment
from gdcore.provenance import CodeVersion, code_version, run_provenance
from scenes.export import check_formats, export_scene_sequence, parse_formats
from gdcore.jobs import DEFAULT_MEMORY_MB, Job, Outcome, Resources, die_with_parent
from gdcore.scheduler import (Executor, Progress, SequentialExecutor, add_worker_arguments, executor_from_args,
                              run_jobs)
from scenes.registry import TABLE_SCENES
from scenes.resolve import load_scene

SEGMENTS = ("observed", "future", "novel")

#: exit codes of ``compare.py``
EXIT_COMPLETE, EXIT_INCOMPLETE, EXIT_BAD_INPUT = 0, 1, 2


# --------------------------------------------------------------------------- scenes
def scene_list(spec: str) -> list[str]:
    """``all`` -> the paper's table scenes; otherwise the one spec (:func:`scenes.resolve.load_scene`)."""
    if spec == "all":
        return list(TABLE_SCENES)
    return [spec]


# --------------------------------------------------------------------------- trivial predictors
def trivial_predictions(scene) -> dict[str, dict[str, np.ndarray]]:
    """The table's floor: the static rest shape, and for ``future`` the last observed frame held."""
    out: dict[str, dict[str, np.ndarray]] = {"static_rest": {}, "hold_last": {}}
    for name, seg in scene.segments().items():
        out["static_rest"][name] = np.repeat(scene.rest_points[None], seg.n_frames, axis=0)
    if scene.future is not None and scene.observed is not None and scene.observed.tracked:
        out["hold_last"]["future"] = np.repeat(scene.observed.points[-1][None], scene.future.n_frames, axis=0)
    return out


def score_predictions(scene, preds: dict[str, np.ndarray]) -> dict[str, dict]:
    diag = scene.bbox_diag
    return {name: score_segment(p, scene.segment(name), diag) for name, p in preds.items()}


# --------------------------------------------------------------------------- worker
def _safe(method: str) -> str:
    """A method name usable as a file name ("pkg.mod:Factory" -> "pkg.mod_Factory")."""
    return method.replace(":", "_").replace("/", "_")


def _peak_rss_mb() -> float:
    """This process's peak resident set (MB). VmHWM belongs to the process image, so unlike
    ru_maxrss it does not inherit the parent's peak across fork+exec."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0  # kB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


#: glibc malloc arenas of a worker process (:func:`worker_env`)
MALLOC_ARENAS = "2"


def worker_env(base: dict | None = None) -> dict:
    """The environment of a method's worker process: ``base`` (default ``os.environ``) with
    ``MALLOC_ARENA_MAX`` = :data:`MALLOC_ARENAS` unless it is set there. glibc gives each
    thread that allocates its own arena (up to 8 per core) and returns little of them. A
    worker runs the Torch fit beside Taichi's thread pool: GDGen's peak RSS on a 2000-point
    scene was 1041 and 1064 MB with the default, 813 and 1004 MB with 2 arenas (runs at load
    10-14), with the same results (the allocator only decides where memory comes from)."""
    env = dict(os.environ if base is None else base)
    env.setdefault("MALLOC_ARENA_MAX", MALLOC_ARENAS)
    return env


def write_predictions(path: Path, scene, preds: dict[str, np.ndarray]) -> None:
    """DIR/predictions/<method>.h5: the scene's rest state plus predicted segments, same shapes
    and point order as the ground truth (an observation file: `gdgen validate` reads it)."""
    from dataclasses import replace

    from scenes.observation import write_observation

    segs = {}
    for name, p in preds.items():
        gt = scene.segment(name)
        segs[name] = replace(gt, points=np.asarray(p), frames=None)
    write_observation(path, scene, segments=segs)


def run_worker(method: str, scene_spec: str, out_dir: str, seed: int, arch: str, preset: str,
               overrides: dict | None = None, tag: str | None = None) -> dict:
    """Fit one method and roll out every segment; writes its prediction files (atomically) and
    returns its result record with their checksums (``files``); the caller commits the record as
    the entry's result.json. ``tag`` names the output folder (several configs of one method)."""
    from gdcore.methods import Diverged, NotApplicable, check_rollout, get_method
    from gdcore.runtime import compile_breakdown, compile_seconds, ensure_init

    ensure_init(arch)
    scene = load_scene(scene_spec)
    config = {"preset": preset, **(overrides or {})}
    rec: dict = {"method": method, "status": "ok", "reason": "", "segments": {}, "seed": seed, "preset": preset,
                 "config": config}
    out = Path(out_dir)
    preds: dict[str, np.ndarray] = {}
    try:
        m = get_method(method)
        c_start = compile_seconds()[0]
        t0, c0 = time.perf_counter(), c_start
        fitted = m.fit(scene, dict(config), seed)
        c1 = compile_seconds()[0]
        # times without Taichi's kernel compilation (reported on its own: compile_time_s)
        rec["fit_time_s"] = time.perf_counter() - t0 - (c1 - c0)
        rec["info"] = fitted.info
        for name in SEGMENTS:
            seg = scene.segment(name)
            if seg is None:
                continue
            if name == "future" and scene.observed is None:
                continue
            t0, c0 = time.perf_counter(), compile_seconds()[0]
            try:
                p = check_rollout(m.rollout(fitted, scene, name), scene, name)
            except NotApplicable as e:
                rec["segments"][name] = {"status": "n/a", "reason": str(e)}
                continue
            except Exception as e:  # a failed rollout: "-" with the reason, others still run
                # diverged: the method's answer (kept in the cache); any other error is retried
                rec["segments"][name] = {"status": "failed", "reason": f"{type(e).__name__}: {e}",
                                         "diverged": isinstance(e, Diverged)}
                continue
            dt = time.perf_counter() - t0 - (compile_seconds()[0] - c0)
            preds[name] = p
            rec["segments"][name] = {"status": "ok", "rollout_time_s": dt, **score_segment(p, seg, scene.bbox_diag)}
    except NotApplicable as e:
        rec.update(status="n/a", reason=str(e))
    except Exception as e:
        rec.update(status="failed", reason=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    tag = tag or method
    entry = Entry(out, _safe(tag))
    written = []
    if preds:
        write_predictions(entry.path(entry.h5), scene, preds)
        write_npz_atomic(entry.path(entry.npz), preds)  # for snapshots
        written = [entry.h5, entry.npz]
    rec["files"] = entry.file_records(written)  # hashed from disk: what a later run checks
    if "fit_time_s" in rec:
        rec["compile_time_s"] = compile_seconds()[0] - c_start
        rec["compile_slowest_s"] = compile_breakdown(top=5)  # kernel -> seconds (this worker process)
    rec["peak_rss_mb"] = _peak_rss_mb()
    return rec


# --------------------------------------------------------------------------- runner
def _versions() -> dict:
    from importlib import metadata

    v = {"python": platform.python_version()}
    # package metadata, not imports: importing torch/open3d/mujoco just for a version string
    # costs ~15 s on a loaded machine
    for mod, dists in (("numpy", ["numpy"]), ("torch", ["torch"]), ("taichi", ["taichi"]), ("scipy", ["scipy"]),
                       ("open3d", ["open3d-cpu", "open3d"]), ("mujoco", ["mujoco"]), ("h5py", ["h5py"]),
                       ("trimesh", ["trimesh"])):
        v[mod] = None
        for dist in dists:
            try:
                v[mod] = metadata.version(dist)
                break
            except metadata.PackageNotFoundError:
                continue
    try:
        v["gdgen_commit"] = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                           cwd=os.path.dirname(__file__)).stdout.strip() or None
    except OSError:
        v["gdgen_commit"] = None
    return v


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "hostname_hash": hashlib.sha1(platform.node().encode()).hexdigest()[:8]}


def scene_needs(scene) -> list[str]:
    """What the scene does not need, for results.json's ``skipped`` (methods add their own)."""
    s = []
    if scene.floor is None:
        s.append("no floor contact (scene has no floor)")
    if scene.representation != "gaussians":
        s.append("no covariance updates (input is not splats)")
    if scene.observed is None:
        s.append("no observation: no fitting against trajectories, no material network")
    elif scene.observed.tracked:
        s.append("tracked points: L2 loss instead of Chamfer for fitting")
    if not scene.fixed.any():
        s.append("no fixed points")
    return s


def _log_stderr(msg: str) -> None:
    from tqdm import tqdm

    tqdm.write(msg, file=sys.stderr)  # on its own line, even under a progress bar


def method_code_version(method: str) -> CodeVersion:
    """:func:`gdcore.provenance.code_version`; a method module that is not there is bad input."""
    try:
        return code_version(method)
    except ModuleNotFoundError as e:
        raise ValueError(f"--methods {method}: {e}") from None


def run_method(scene, scene_spec: str, method: str, out: Path, *, seed: int, arch: str, preset: str,
               overrides: dict | None = None, force: bool = False, tag: str | None = None, log=None,
               code: CodeVersion | None = None) -> dict:
    """One method on one scene in a worker process, cached in ``out/methods/<tag or method>/``
    (:mod:`gdcore.cache`). Returns the row: the entry's record plus ``cached`` (taken from the
    cache, not computed now), ``code_version`` and, when an entry was there but not trusted,
    ``cache_miss`` (which file and why). ``log(line)`` reports misses and waits (stderr).
    ``code``: the method's :class:`~gdcore.provenance.CodeVersion` (computed if not given)."""
    log = log or _log_stderr
    tag = tag or method
    out = Path(out)
    entry = Entry(out, _safe(tag))
    code = code or method_code_version(method)
    inputs = cache_inputs(method, scene_digest(scene, scene_spec), seed=seed, preset=preset, arch=arch,
                          overrides=overrides, code=code.as_dict())
    key = cache_key(inputs)
    miss = None
    with entry.lock(on_wait=lambda: log(f"{tag}: waiting for another run that holds {entry.rel(entry.dir)}/")) as fd:
        if force:
            miss = "--force"
        else:
            rec, why = entry.read(key, inputs)
            if rec is not None and not row_failure(rec):
                rec["cached"] = True
                return rec
            if rec is not None:
                why = f"{entry.rel(entry.result)}: the cached attempt failed ({row_failure(rec)})"
            if why:
                miss = why
                log(f"{tag}: not taken from the cache: {why}; recomputing")
        entry.clear()
        t0 = time.perf_counter()
        cmd = [sys.executable, "-m", "gdcore.comparison", "worker", "--method", method, "--scene", scene_spec,
               "--out", str(out), "--seed", str(seed), "--arch", arch, "--preset", preset, "--tag", tag,
               "--config", json.dumps(overrides or {}), "--cache-inputs", json.dumps(inputs)]
        # the worker inherits the lock: it lasts until the worker exits, even if this process dies
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=None, text=True, pass_fds=(fd,), env=worker_env())
        wall = time.perf_counter() - t0
        rec, why = entry.read(key, inputs)
        if rec is None:
            entry.clear()  # files of an unfinished entry would stand beside a "failed" row
            reason = (f"worker exited with code {proc.returncode}" if proc.returncode != 0
                      else f"the worker's result does not verify: {why}")
            rec = {"method": method, "status": "failed", "reason": reason, "segments": {}, "files": {},
                   "cache_key": key, "cache_inputs": inputs, "code_version": code.label}
        elif proc.returncode != 0:
            log(f"{tag}: worker exited with code {proc.returncode} after committing its result (kept: it verifies)")
        rec["worker_wall_s"] = wall
        rec = entry.commit(rec)
    rec["cached"] = False
    if miss:
        rec["cache_miss"] = miss
    return rec


def parse_variant(text: str) -> tuple[str, str, dict]:
    """``TAG=METHOD:JSON`` -> (tag, method, overrides), e.g.
    ``gdgen+gate=gdgen:{"fit": {"dirichlet_gate": true}}``: an extra table row of METHOD with
    those config overrides (the JSON is the method's config dict, as ``fit(scene, config)`` takes)."""
    tag, sep, rest = text.partition("=")
    cut = rest.find(":{")  # METHOD may itself be package.module:Factory
    method, js = (rest[:cut], rest[cut + 1:]) if cut >= 0 else (rest, "")
    if not sep or cut < 0 or not tag.strip() or not method.strip():
        raise ValueError(f"--variant {text!r}: expected TAG=METHOD:JSON, e.g. 'gdgen+gate=gdgen:{{\"fit\": {{}}}}'")
    try:
        overrides = json.loads(js)
    except json.JSONDecodeError as e:
        raise ValueError(f"--variant {tag}: the config after ':' is not JSON ({e.msg} at column {e.colno})") from None
    if not isinstance(overrides, dict):
        raise ValueError(f"--variant {tag}: the config must be a JSON object, got {type(overrides).__name__}")
    if method.strip() not in method_names() and ":" not in method:
        raise ValueError(f"--variant {tag}: unknown method {method.strip()!r}; choose from {', '.join(method_names())}")
    return tag.strip(), method.strip(), overrides


@dataclass(frozen=True, eq=False)
class MethodTask:
    """One row of one scene's table: ``method`` as row ``tag`` (with config ``overrides``, a
    variant) on the scene ``scene_spec`` (a registry name or observation file the worker
    reads) with ``seed``, cached in ``out/methods/<tag>/``. ``code``: the method's code version
    (computed once per run). Run by :func:`run_task` wherever an executor puts it."""

    scene_spec: str
    out: str
    method: str
    tag: str
    seed: int
    preset: str
    arch: str
    overrides: dict | None = None
    force: bool = False
    code: CodeVersion | None = None
    scene: str = ""  # the scene's name, for progress lines


def run_task(task: MethodTask, threads: int | None = None, *, log=None, scenes: dict | None = None) -> dict:
    """:func:`run_method` of ``task``: the one function every executor calls
    (:mod:`gdcore.scheduler`). ``threads``: the CPUs the task holds (the executor has set the
    thread counts of the environment the worker inherits), or None. In-process callers may
    pass ``log`` and ``scenes`` ({scene_spec: Scene} already read); elsewhere the scene is
    read from its spec."""
    scene = (scenes or {}).get(task.scene_spec)
    if scene is None:
        scene = load_scene(task.scene_spec)
    rec = run_method(scene, task.scene_spec, task.method, Path(task.out), seed=task.seed, arch=task.arch,
                     preset=task.preset, overrides=task.overrides, force=task.force, tag=task.tag, code=task.code,
                     log=log)
    if task.overrides:
        rec["variant_of"] = task.method
    return rec


def task_function(executor: Executor, log=None, scenes: dict | None = None):
    """The function ``executor`` runs for each task: :func:`run_task`; in this process with
    the run's ``log`` and the scenes it has read already ({scene_spec: Scene})."""
    if getattr(executor, "in_process", False):
        return functools.partial(run_task, log=log, scenes=scenes)
    return run_task


def task_resources(task: MethodTask) -> Resources:
    """One CPU, and the memory of the task's entry's measured peak RSS (from any earlier run of
    it, 25% over) or :data:`gdcore.jobs.DEFAULT_MEMORY_MB`."""
    entry = Entry(Path(task.out), _safe(task.tag))
    try:
        peak = float(json.loads(entry.result.read_text()).get("peak_rss_mb") or 0.0)
    except (OSError, ValueError, TypeError, AttributeError):
        peak = 0.0
    return Resources(num_cpus=1, memory_mb=1.25 * peak if peak > 0 else DEFAULT_MEMORY_MB)


def task_job(task: MethodTask) -> Job:
    return Job(f"{task.scene}/{task.tag}" if task.scene else task.tag, task, task_resources(task))


def task_row(task: MethodTask, outcome: Outcome) -> dict:
    """The table row of a finished task: the record :func:`run_task` returned, or, when the
    task gave none (it raised, its worker died, it ran out of memory), a failed row with the
    reason (not committed to the cache: a rerun computes it)."""
    if outcome.error is None:
        return outcome.value
    rec = {"method": task.method, "status": "failed", "reason": outcome.error, "segments": {}, "files": {},
           "code_version": task.code.label if task.code else None, "cached": False}
    if outcome.traceback:
        rec["traceback"] = outcome.traceback
    if task.overrides:
        rec["variant_of"] = task.method
    return rec


def row_outcome_failure(outcome: Outcome) -> str | None:
    """Why a finished task's row is not a complete answer (progress lines), or None."""
    return outcome.error or row_failure(outcome.value)


@dataclass(eq=False)
class ScenePlan:
    """One scene's table in the making: its ``results`` record (filled as rows arrive) and the
    ``tasks`` that fill it, in table order."""

    scene: object
    out: Path
    results: dict
    tasks: list[MethodTask]
    formats: tuple = ()  # --export formats (scenes.export), checked against the scene
    snapshot_errors: bool = False  # snapshots.png coloured by point error

    def jobs(self) -> list[Job]:
        return [task_job(t) for t in self.tasks]

    def record(self, task: MethodTask, rec: dict) -> None:
        """Add a finished row; results.json is rewritten (rows in table order): nothing lost."""
        rows = self.results["methods"]
        rows[task.tag] = rec
        order = [t.tag for t in self.tasks]
        self.results["methods"] = {t: rows[t] for t in order if t in rows}
        write_json_atomic(self.out / "results.json", self.results)

    @property
    def complete(self) -> bool:
        return all(t.tag in self.results["methods"] for t in self.tasks)


def plan_comparison(scene_spec: str, methods: list[str], out_dir: str | os.PathLike, *, seed: int = 0,
                    arch: str = "cpu", preset: str = "default", force: bool = False,
                    variants: list[tuple[str, str, dict]] | None = None,
                    command: list[str] | str | None = None, exports=None,
                    snapshot_errors: bool = False) -> ScenePlan:
    """Read the scene, score the trivial predictors and list the tasks of its table (one per
    method and variant); see :func:`run_comparison`. A format of ``exports`` the scene cannot
    provide is a ``ValueError`` here, before any method runs."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = load_scene(scene_spec)
    formats = check_formats(exports, scene) if exports else ()
    results: dict = {
        "scene": scene.name, "scene_spec": scene_spec, "representation": scene.representation,
        "n_points": scene.n_points, "frames": {k: s.n_frames for k, s in scene.segments().items()},
        "bbox_diag_m": scene.bbox_diag, "seed": seed, "preset": preset, "arch": arch,
        "metric": "Chamfer: sum over both directions of the mean squared NN distance, coordinates / rest bbox "
                  "diagonal, mean over frames; L2: mean tracked point distance / rest bbox diagonal",
        "provenance": run_provenance(command),
        "versions": _versions(), "machine": _machine(), "skipped": scene_needs(scene), "methods": {},
    }
    # trivial predictors: the floor of every table
    triv = trivial_predictions(scene)
    results["trivial"] = {k: score_predictions(scene, v) for k, v in triv.items()}
    runs = [(m, m, None) for m in methods] + [tuple(v) for v in (variants or [])]
    codes = {m: method_code_version(m) for m in dict.fromkeys(r[1] for r in runs)}  # once per run
    # absolute paths: a Ray worker need not share this process's working directory
    spec = os.path.abspath(scene_spec) if os.path.exists(scene_spec) else str(scene_spec)
    tasks = [MethodTask(scene_spec=spec, out=str(out.resolve()), method=method, tag=tag, seed=seed,
                        preset=preset, arch=arch, overrides=overrides or None, force=force, code=codes[method],
                        scene=scene.name)
             for tag, method, overrides in runs]
    return ScenePlan(scene, out, results, tasks, formats=tuple(formats), snapshot_errors=snapshot_errors)


def run_comparison(scene_spec: str, methods: list[str], out_dir: str | os.PathLike, *, seed: int = 0,
                   arch: str = "cpu", preset: str = "default", force: bool = False, progress: bool = True,
                   variants: list[tuple[str, str, dict]] | None = None, snapshots: bool = True,
                   command: list[str] | str | None = None, log=None, executor: Executor | None = None,
                   exports=None, snapshot_errors: bool = False) -> dict:
    """Run ``methods`` on one scene; write results.json, results.md, predictions/, snapshots.png.
    ``variants``: extra rows (tag, method, config overrides), see :func:`parse_variant`.
    ``command``: the command line recorded in ``provenance`` (default ``sys.argv``).
    ``exports``: formats of :mod:`scenes.export` (e.g. ``"ply,obj"``): every row's predicted
    segments are also written to ``DIR/exports/<row>/<segment>/`` (:func:`export_predictions`).
    ``snapshot_errors``: snapshots.png's method rows coloured by point error.
    ``executor``: where the rows are computed (:mod:`gdcore.scheduler`; default one after
    another in this process); the table is the same wherever they run.

    ``results["outputs"]`` says what this run wrote (``written``), which prediction files are
    a cached entry's (``from_cache``, checksums verified) and what was not written and why
    (``skipped``); a snapshot that fails is a ``log`` warning line, never an exception."""
    plan = plan_comparison(scene_spec, methods, out_dir, seed=seed, arch=arch, preset=preset, force=force,
                           variants=variants, command=command, exports=exports, snapshot_errors=snapshot_errors)
    for _, res in run_scenes([(scene_spec, lambda: plan, len(plan.tasks))], executor=executor,
                             desc=plan.results["scene"], progress=progress, snapshots=snapshots, log=log):
        if isinstance(res, Exception):
            raise res
        return res
    raise AssertionError("run_scenes gave no result")  # pragma: no cover (one maker, one result)


def run_scenes(makers, *, executor: Executor | None = None, desc: str = "tasks", progress: bool = True,
               snapshots: bool = True, log=None):
    """Several scenes' tables through one executor, the rows of all scenes in one stream (so a
    suite keeps every worker busy), with one progress bar over all of them.

    ``makers``: a sequence of (key, make, n) with ``make()`` -> :class:`ScenePlan` (called when
    the executor asks for the scene's tasks) and ``n`` the rows planned for it. Yields (key,
    results) as each scene's table completes (:func:`finish_comparison`), or (key, exception)
    for a scene that could not be planned or finished. KeyboardInterrupt propagates."""
    log = log or _log_stderr
    executor = executor or SequentialExecutor()
    makers = list(makers)
    scenes: dict = {}  # scene_spec -> Scene read already, for in-process executors
    owner: dict = {}  # task -> (key, plan)
    ready: list[tuple] = []
    bar = Progress(sum(n for _, _, n in makers), desc=desc, enabled=progress, log=log)

    def finish(key, plan):
        try:
            ready.append((key, finish_comparison(plan, snapshots=snapshots, log=log)))
        except Exception as e:  # a disk error of one scene's report: the other scenes go on
            ready.append((key, e))

    def jobs():
        for key, make, n in makers:
            try:
                plan = make()
            except Exception as e:  # the scene cannot be read or built: its rows never run
                bar.drop(n)
                ready.append((key, e))
                continue
            bar.drop(n - len(plan.tasks))
            scenes.update({t.scene_spec: plan.scene for t in plan.tasks})
            owner.update({t: (key, plan) for t in plan.tasks})
            if not plan.tasks:
                finish(key, plan)
            yield from plan.jobs()

    for job, outcome in run_jobs(executor, task_function(executor, log, scenes), jobs(), bar, row_outcome_failure):
        task = job.payload
        key, plan = owner.pop(task)
        plan.record(task, task_row(task, outcome))
        if plan.complete:
            scenes.pop(task.scene_spec, None)
            finish(key, plan)
        yield from _drain(ready)
    yield from _drain(ready)


def _drain(ready: list):
    while ready:
        yield ready.pop(0)


def finish_comparison(plan: ScenePlan, *, snapshots: bool = True, log=None) -> dict:
    """Once every row of ``plan`` is in: results.md, snapshots.png and the ``outputs`` block
    of results.json; returns the results record."""
    log = log or _log_stderr
    scene, out, results = plan.scene, plan.out, plan.results
    outputs: dict = {"written": ["results.json", "results.md"], "from_cache": [], "skipped": {}}
    for tag, rec in results["methods"].items():
        preds = [f for f in rec.get("files", {}) if f.startswith("predictions/")]
        (outputs["from_cache"] if rec.get("cached") else outputs["written"]).extend(preds)
        if not preds:
            why = (f"{rec.get('status')}: {rec.get('reason')}" if rec.get("status") != "ok"
                   else "no segment was rolled out")
            outputs["skipped"][f"predictions/{_safe(tag)}.h5"] = why
    if plan.formats:
        export_predictions(scene, out, results["methods"], plan.formats, outputs, log)
    write_text_atomic(out / "results.md", results_markdown(results))
    png = out / "snapshots.png"
    try:
        if not snapshots:
            raise _Skipped("not requested: --no-snapshots")
        left_out = render_snapshots(scene, out, results["methods"], colour_by_error=plan.snapshot_errors)
        results["snapshots"] = str(png)
        outputs["written"].append("snapshots.png")
        for tag, why in left_out.items():
            log(f"warning: snapshots.png: row {tag} left out: {why}")
    except Exception as e:  # rendering is a report artefact: the table is complete without it
        why = str(e) if isinstance(e, _Skipped) else f"not rendered: {type(e).__name__}: {' '.join(str(e).split())}"
        if png.exists():  # an older picture next to this table would show other results
            png.unlink()
            why += "; the older snapshots.png was removed"
        results["snapshots"] = why
        outputs["skipped"]["snapshots.png"] = why
        if not isinstance(e, _Skipped):
            log(f"warning: snapshots.png {why}")
    results["outputs"] = outputs
    write_json_atomic(out / "results.json", results)
    return results


def export_predictions(scene, out: Path, methods: dict[str, dict], formats, outputs: dict, log) -> None:
    """Each row's predicted segments (read from its cache entry, checksums verified) in
    ``formats`` under ``out/exports/<row>/<segment>/`` (:func:`scenes.export.export_scene_sequence`:
    mesh vertices and splats follow the predicted sample points by the local affine fit).
    The row's folder is emptied first. Appends the folders to ``outputs["written"]``; a row that cannot be exported is a ``log``
    warning and an ``outputs["skipped"]`` entry with the reason."""
    for tag, rec in methods.items():
        if not any(f.startswith("predictions/") for f in rec.get("files", {})):
            continue  # the row has no predictions: already listed under skipped
        rel = f"exports/{_safe(tag)}/"
        try:
            shutil.rmtree(out / rel, ignore_errors=True)  # files of an earlier export would mix with these
            preds = Entry(out, _safe(tag)).load_predictions(rec)
            for seg, p in preds.items():
                written = export_scene_sequence(out / "exports" / _safe(tag) / seg, formats, scene, p)
                n = sum(len(v) for v in written.values())
                outputs["written"].append(f"{rel}{seg}/ ({n} files: {','.join(written)})")
        except Exception as e:  # an export is an extra output: the table stands without it
            why = f"not exported: {type(e).__name__}: {' '.join(str(e).split())}"
            outputs["skipped"][rel] = why
            log(f"warning: {rel} {why}")


class _Skipped(Exception):
    """An output deliberately not written (the message says why)."""


def row_failure(rec: dict) -> str | None:
    """Why a row is not a complete answer (None if it is): the method failed (a crash, a killed
    worker) or a rollout raised something other than :class:`~gdcore.methods.Diverged`. An
    ``n/a`` method or segment and a diverged rollout are answers: the table shows their reason."""
    if rec.get("status") not in ("ok", "n/a"):
        return rec.get("reason") or str(rec.get("status"))
    for name, seg in (rec.get("segments") or {}).items():
        if seg.get("status") == "failed" and not seg.get("diverged"):
            return f"{name}: {seg.get('reason')}"
    return None


def incomplete_rows(results: dict) -> dict[str, str]:
    """{row: reason} of the rows that are not a complete answer (:func:`row_failure`)."""
    return {tag: why for tag, rec in results.get("methods", {}).items() if (why := row_failure(rec))}


def outputs_report(results: dict, out: str | os.PathLike) -> list[str]:
    """The lines saying what a run wrote, what it kept from the cache and what it did not write."""
    o = results.get("outputs") or {}
    lines = [f"wrote {out}/" + ", ".join(o.get("written", []))]
    if o.get("from_cache"):
        lines.append("kept from the cache (written by an earlier run, checksums verified): " + ", ".join(o["from_cache"]))
    for name, why in (o.get("skipped") or {}).items():
        lines.append(f"not written: {name} ({why})")
    return lines


def render_snapshots(scene, out: Path, methods: dict[str, dict], n_cols: int = 5,
                     colour_by_error: bool = False) -> dict[str, str]:
    """DIR/snapshots.png: rows = ground truth + each method, columns = frames of the first
    tracked segment, each from the two views of :data:`gdcore.snapshots.VIEWS` (shared cameras).
    A mesh scene's rows are its mesh (vertices following the points through
    :class:`scenes.mesh_skinning.MeshSkinning`, the observed vertices for the ground truth where
    the scene has them), lit (:func:`gdcore.snapshots.render_mesh`); a splat scene's points take the splat colours. ``colour_by_error``:
    the method rows are points coloured by their distance to the ground truth
    (:func:`gdcore.metrics.point_errors`, viridis from 0 to the largest 95th-percentile error
    shown, written in the title). ``methods``: {row: record}; a row's predictions are read from
    its entry and checked against the record's sha256. Returns {row: why} of the rows with a
    result that could not be shown."""
    from gdcore.metrics import point_errors
    from gdcore.snapshots import VIEWS, error_colours, scene_colours, snapshot_grid

    segs = [n for n in SEGMENTS if scene.segment(n) is not None and scene.segment(n).tracked]
    if not segs:
        raise ValueError("no tracked segment to show")
    seg = segs[0]
    gt = scene.segment(seg).points
    T = len(gt)
    ids = sorted(set(np.linspace(0, T - 1, n_cols).round().astype(int).tolist()))
    points = {"ground truth": [gt[t] for t in ids]}
    left_out = {}
    for m, rec in methods.items():
        entry = Entry(out, _safe(m))
        if rec.get("status") != "ok" or entry.npz not in rec.get("files", {}):
            continue
        try:
            preds = entry.load_predictions(rec)
        except (OSError, ValueError) as e:
            left_out[m] = str(e)
            continue
        if seg in preds:
            points[m] = [preds[seg][t] for t in ids]
    base = scene_colours(scene)
    rows, colours, faces, title = dict(points), {k: base for k in points}, {}, None
    if colour_by_error:
        errs = {m: [point_errors(p, gt[t]) for p, t in zip(fr, ids)] for m, fr in points.items() if m != "ground truth"}
        scale = max([float(np.percentile(e, 95)) for v in errs.values() for e in v] or [0.0])
        colours.update({m: [error_colours(e, scale) for e in v] for m, v in errs.items()})
        title = f"{scene.name} {seg}: methods coloured by point error, viridis 0 .. {scale * 1000:.3g} mm"
    if scene.mesh is not None:
        from scenes.mesh_skinning import MeshSkinning

        skin = MeshSkinning.fit(scene.rest_points, scene.mesh.vertices)
        ov = scene.mesh.observed_vertices
        for k, fr in points.items():
            if colour_by_error and k != "ground truth":
                continue  # error colours live on the points
            if k == "ground truth" and seg == "observed" and ov is not None and len(ov) == T:
                rows[k] = [np.asarray(ov[t], float) for t in ids]
            else:
                rows[k] = list(skin.deform(np.stack(fr)))
            faces[k] = np.asarray(scene.mesh.faces)
            colours[k] = None if base is None or len(base) != len(rows[k][0]) else base
    snapshot_grid(rows, out / "snapshots.png", frame_ids=ids, colours=colours, faces=faces or None, views=VIEWS,
                  title=title, floor_z=None if scene.floor is None else scene.floor.z, lit=True)
    return left_out


# --------------------------------------------------------------------------- tables
class _Notes:
    """Footnotes for "-" cells: each distinct reason once, cells refer to it as "- [n]"."""

    def __init__(self):
        self.reasons: list[str] = []

    def ref(self, reason: str) -> str:
        reason = " ".join(str(reason).split())[:300]
        if reason not in self.reasons:
            self.reasons.append(reason)
        return f"- [{self.reasons.index(reason) + 1}]"

    def lines(self) -> list[str]:
        return [f"[{i + 1}] {r}" for i, r in enumerate(self.reasons)]


def _cell(rec: dict | None, seg: str, metric: str = "chamfer", notes: _Notes | None = None) -> str:
    notes = notes or _Notes()
    if rec is None:
        return "-"
    if rec.get("status") != "ok":
        return notes.ref(f"{rec.get('method', '')}: {rec.get('reason') or rec.get('status')}")
    s = rec.get("segments", {}).get(seg)
    if s is None:
        return "-"
    if s.get("status") != "ok":
        return notes.ref(f"{rec.get('method', '')} {seg}: {s.get('reason') or s.get('status')}")
    v = s.get(metric)
    return "-" if v is None else f"{v:.4f}"


def results_markdown(results: dict) -> str:
    """One scene's tables: Chamfer (and L2) per segment, kinematic fit, times, memory."""
    segs = [s for s in SEGMENTS if s in results["frames"]]
    lines = [f"## {results['scene']} [{results['representation']}], N = {results['n_points']}, "
             f"frames {results['frames']}, seed {results['seed']}, preset {results['preset']}", "",
             "Chamfer (x1, coordinates / rest bbox diagonal) of physics rollouts; L2 = mean tracked distance / diagonal.", ""]
    hdr = ["method"] + [f"{s} CD" for s in segs] + [f"{s} L2" for s in segs] + \
          ["kinematic-fit CD", "compile s", "fit s", "rollout s", "peak RSS MB", "code", "cached"]
    lines += ["| " + " | ".join(hdr) + " |", "|" + "---|" * len(hdr)]
    for name, tr in results["trivial"].items():
        row = [f"*{name}*"]
        for metric in ("chamfer", "l2"):
            for s in segs:
                v = tr.get(s, {}).get(metric)
                row.append("-" if v is None else f"{v:.4f}")
        row += ["-", "0", "0", "0", "-", "-", "-"]
        lines.append("| " + " | ".join(row) + " |")
    notes = _Notes()
    for m, rec in results["methods"].items():
        row = [m] + [_cell(rec, s, "chamfer", notes) for s in segs] + [_cell(rec, s, "l2", notes) for s in segs]
        kin = (rec.get("info") or {}).get("kinematic_fit") if rec.get("status") == "ok" else None
        row.append(f"{kin['chamfer']:.4f}" if isinstance(kin, dict) and "chamfer" in kin else "-")
        row.append(f"{rec['compile_time_s']:.1f}" if "compile_time_s" in rec else "-")
        row.append(f"{rec['fit_time_s']:.1f}" if "fit_time_s" in rec else "-")
        rt = [s.get("rollout_time_s", 0.0) for s in rec.get("segments", {}).values() if s.get("status") == "ok"]
        row.append(f"{sum(rt):.1f}" if rt else "-")
        row.append(f"{rec['peak_rss_mb']:.0f}" if "peak_rss_mb" in rec else "-")
        row.append(rec.get("code_version") or "-")
        row.append("yes" if rec.get("cached") else "no")
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines += notes.lines()
    if notes.reasons:
        lines.append("")
    if results.get("skipped"):
        lines.append("Skipped for this scene: " + "; ".join(results["skipped"]) + ".")
    for m, rec in results["methods"].items():
        if rec.get("cache_miss"):
            lines.append(f"- {m} recomputed: {rec['cache_miss']}")
    for m, rec in results["methods"].items():
        cut = (rec.get("info") or {}).get("budget_cut")
        if cut:
            lines.append(f"- {m} fit cut short by its budget: {cut}")
    for m, rec in results["methods"].items():
        sk = (rec.get("info") or {}).get("skipped")
        if sk:
            lines.append(f"- {m} skipped: " + "; ".join(map(str, sk)))
    return "\n".join(lines) + "\n"


def paper_tables(all_results: list[dict], methods: list[str]) -> str:
    """Tables 1 and 2 of the paper (reconstruction and future Chamfer, methods x scenes), plus
    the new-force table and fit times, from several scenes' results."""
    scenes = [r["scene"] + f" [{r['representation']}]" for r in all_results]
    out = []
    for title, seg in (("Table 1: Chamfer of reconstruction (observed window, physics rollout)", "observed"),
                       ("Table 2: Chamfer of future prediction", "future"),
                       ("New-force table: Chamfer of the novel segment", "novel")):
        out += [f"### {title}", "", "| method | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
        for triv in ("static_rest", "hold_last"):
            cells = []
            for r in all_results:
                v = r["trivial"].get(triv, {}).get(seg, {}).get("chamfer")
                cells.append("-" if v is None else f"{v:.4f}")
            out.append(f"| *{triv}* | " + " | ".join(cells) + " |")
        notes = _Notes()
        for m in methods:
            out.append(f"| {m} | " + " | ".join(_cell(r["methods"].get(m), seg, "chamfer", notes) for r in all_results) + " |")
        out += [""] + notes.lines() + [""]
    out += ["### Compile time (s) / fit time without compile (s) / peak RSS (MB)", "", "| method | " + " | ".join(scenes) + " |", "|---|" + "---|" * len(scenes)]
    for m in methods:
        cells = []
        for r in all_results:
            rec = r["methods"].get(m, {})
            comp = f"{rec['compile_time_s']:.1f}" if "compile_time_s" in rec else "-"
            cells.append(f"{comp} / {rec['fit_time_s']:.1f} / {rec.get('peak_rss_mb', 0):.0f}" if "fit_time_s" in rec
                         else "-")
        out.append(f"| {m} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- CLI
EPILOG = """\
cache: DIR/methods/<method>/ keeps each finished method (result.json, written last, records the
sha256 of every file of the entry). A rerun takes a method from it only when the method, config,
seed, preset, arch, the scene's content and the code (package version + a hash of the method's
source files) are the same and every file reads back with its recorded checksum; otherwise it
recomputes and prints which file or input differed. Runs sharing DIR wait for each other per method.

exit codes:
  0    the table is complete: every row has results, a reason the method does not apply,
       or a diverged rollout (a result of that method)
  1    the table is incomplete: a method failed (a crash, a killed worker, a rollout error other
       than divergence) or an internal error; the finished rows are written, a rerun retries the rest
  2    bad input (unknown method or scene, unreadable scene file, bad --variant)
  130  interrupted (Ctrl-C); 143 terminated (SIGTERM): committed rows are kept
snapshots.png is a report artefact: when it cannot be rendered the run prints a warning and
the exit code still reflects the table."""


def add_run_arguments(p: argparse.ArgumentParser, out_default: str) -> None:
    """The flags a comparison run and a suite run share (``compare.py --scene`` / ``--suite``)."""
    p.add_argument("--methods", default=",".join(method_names()),
                   help=f"comma-separated subset of {','.join(method_names())} (default: all); an out-of-tree method "
                        "can be given as package.module:Factory")
    p.add_argument("--out", default=None, help=f"output directory (default {out_default})")
    p.add_argument("--seed", type=int, default=0, help="seed for every stochastic step (default 0)")
    p.add_argument("--arch", default="cpu", help="Taichi arch: cpu (default), cuda, vulkan, ...")
    p.add_argument("--quick", action="store_true", help="tiny budgets (smoke test; numbers are not the paper's)")
    p.add_argument("--force", action="store_true", help="recompute methods whose results are cached")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--no-snapshots", action="store_true", help="do not render snapshots.png (Open3D)")
    p.add_argument("--snapshot-errors", action="store_true",
                   help="colour the method rows of snapshots.png by per-point distance to the ground truth")
    p.add_argument("--variant", action="append", default=[], metavar="TAG=METHOD:JSON",
                   help="an extra row: METHOD with config overrides, e.g. "
                        "'gdgen+gate=gdgen:{\"fit\": {\"dirichlet_gate\": true}}' (repeatable)")
    add_worker_arguments(p)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="compare.py", epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Fit every method on a scene's observed window, roll each out (reconstruction, future, novel force) "
                    "as a physics simulation, and score all with one metric (Chamfer / rest bbox diagonal), timed.")
    p.add_argument("--scene", required=True,
                   help="a registry name (e.g. cabinet), 'all' (the paper's eight table scenes), or a path to an "
                        "observation HDF5 file")
    add_run_arguments(p, out_default="runs/<scene>/")
    # one scene's rollouts for a viewer (not a suite flag: a suite runs dozens of generated scenes)
    p.add_argument("--export", metavar="FORMATS", default=None,
                   help="also write every method's predicted segments to DIR/exports/<method>/<segment>/ in a "
                        "comma-separated subset of ply (points per frame), obj (mesh per frame), glb (one animated "
                        "glTF), gs (3DGS PLY per frame, splat scenes)")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "worker":
        wp = argparse.ArgumentParser(prog="gdcore.comparison worker")
        for a in ("--method", "--scene", "--out", "--arch", "--preset", "--tag"):
            wp.add_argument(a, required=True)
        wp.add_argument("--seed", type=int, required=True)
        wp.add_argument("--config", default="{}", help="JSON dict of config overrides")
        wp.add_argument("--cache-inputs", required=True, help="JSON of gdcore.cache.cache_inputs (the entry's key)")
        a = wp.parse_args(argv[1:])
        die_with_parent()  # started by a Ray task: do not outlive it
        inputs = json.loads(a.cache_inputs)
        rec = run_worker(a.method, a.scene, a.out, a.seed, a.arch, a.preset, json.loads(a.config), tag=a.tag)
        rec.update(cache_key=cache_key(inputs), cache_inputs=inputs, code_version=CodeVersion(**inputs["code"]).label)
        Entry(a.out, _safe(a.tag)).commit(rec)  # the commit marker, after every file of the entry
        return 0
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if _main_thread() else None
    try:
        return _main(argv)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised like Ctrl-C so the running worker is stopped and nothing half-done stays."""


def _raise_terminated(signum, frame):
    raise Terminated(signum)


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    bad = [m for m in methods if m not in method_names() and ":" not in m]
    if bad:
        print(f"error: --methods: unknown method(s) {', '.join(bad)}; choose from {', '.join(method_names())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    preset = "quick" if args.quick else "default"
    executor = None
    try:
        if args.export:
            parse_formats(args.export)  # an unknown name fails before any scene is loaded
        variants = [parse_variant(v) for v in args.variant]
        specs = scene_list(args.scene)
        incomplete = {}
        command = [sys.argv[0], *argv]
        makers = []
        for spec in specs:
            name = Path(spec).stem if os.path.exists(spec) else spec
            # one scene: --out DIR as given; several: DIR/<scene>/ (default runs/<scene>/)
            out = args.out if (args.out and len(specs) == 1) else os.path.join(args.out or "runs", name)
            make = functools.partial(plan_comparison, spec, methods, out, seed=args.seed, arch=args.arch,
                                     preset=preset, force=args.force, variants=variants, command=command,
                                     exports=args.export, snapshot_errors=args.snapshot_errors)
            if not makers:  # bad input (scene, method module) is one line before anything starts
                first = make()
                make = functools.partial(lambda p: p, first)
            makers.append((out, make, len(methods) + len(variants)))
        executor = executor_from_args(args)
        done = {}
        for out, r in run_scenes(makers, executor=executor, desc=Path(specs[0]).stem if len(specs) == 1 else "scenes",
                                 snapshots=not args.no_snapshots):
            if isinstance(r, Exception):
                raise r
            print(results_markdown(r))
            print("\n".join(outputs_report(r, out)), flush=True)
            incomplete.update({f"{r['scene']}/{k}" if len(specs) > 1 else k: v for k, v in incomplete_rows(r).items()})
            done[out] = r
        all_results = [done[out] for out, _, _ in makers if out in done]  # table order: the scenes' order
        if len(all_results) > 1:
            tables = paper_tables(all_results, methods + [v[0] for v in variants])
            base = Path(args.out or "runs")
            base.mkdir(parents=True, exist_ok=True)
            write_text_atomic(base / "tables.md", tables)
            print(tables)
            print(f"wrote {base}/tables.md")
    except (ValueError, KeyError, FileNotFoundError) as e:  # bad input (SceneError is a ValueError)
        if args.debug:
            raise
        msg = e.args[0] if isinstance(e, KeyError) and len(e.args) == 1 else str(e)
        print(f"error: {' '.join(str(msg).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as e:  # Ctrl-C or SIGTERM: the running worker was stopped with it
        term = isinstance(e, Terminated)
        print(f"error: {'terminated (SIGTERM)' if term else 'interrupted'}; finished methods are kept in their "
              "committed result.json, the method that was running is recomputed next time", file=sys.stderr)
        return 143 if term else 130
    except Exception as e:  # a bug: one line, traceback with --debug; finished methods are on disk
        if args.debug:
            raise
        print(f"error: internal error {type(e).__name__}: {' '.join(str(e).split())} "
              "(rerun with --debug for the traceback)", file=sys.stderr)
        return EXIT_INCOMPLETE
    finally:
        if executor is not None:
            executor.close()
    if incomplete:
        print(f"incomplete table: {len(incomplete)} row(s) without results: "
              + "; ".join(f"{k} ({' '.join(str(v).split())[:200]})" for k, v in incomplete.items())
              + "; a rerun retries them", file=sys.stderr)
        return EXIT_INCOMPLETE
    return EXIT_COMPLETE


if __name__ == "__main__":
    sys.exit(main())
