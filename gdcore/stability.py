"""Numerical stability sweep of every solver: which inputs stay finite and bounded, which are
detected as diverged, and which fail silently (the command line is ``scripts/stress.py``).

Solvers (each driven through its own public API, no method fitting):

- ``reduced``: :class:`gdgen.sim.ReducedSolver` (backward-Euler Newton over handle DOFs) on a
  hand-made :func:`gdgen.sim.synthetic.smooth_model` of J Gaussian-RBF handles;
- ``mpm``: :class:`baselines.mpm.mls_mpm.MPMSolver` + ``run_frames`` (explicit MLS-MPM, CFL
  substeps capped at ``max_substeps`` per frame, fixed-corotated);
- ``spring_mass``: :class:`baselines.spring_mass.solver.SpringMassSolver.simulate_safe`
  (symplectic Euler with Spring-Gaus's substep-halving recovery) on a k-nearest spring
  network over the same points, spring stiffness k = E h (N/m) for lattice spacing h, dashpots
  at damping ratio 0.05.

Body: a 0.1 m cube sampled by a 6^3 lattice (h = 1/60 m, 216 points, density 1000 kg/m^3);
``fixed`` starts clamp the x = min face (a cantilever loaded by the acceleration), free
starts let it fall. The acceleration a (m/s^2) points along -z (gravity up to 100 g).

Axes swept (blocks of products, defaults where an axis is not in a block): Young's modulus E
in [1e2, 1e9] Pa, Poisson ratio nu in [0, 0.49], frame time step dt in [1e-4, 1/30] s,
acceleration up to 100 g, handles J in [1, 32] (reduced only), start state: ``rest``
(cantilever from rest), ``inverted`` (free body mirrored in z: F = diag(1,1,-1), det F = -1;
for a spring network this is just a rest state, springs know only lengths), ``compressed``
(free body scaled to 30 % about its centre: det F = 0.027), ``outside_grid`` (MPM only: the
body starts 10 grid extents away from the grid it was built for).

Each run simulates ``--frames`` frames and is classified:

=================  ===========================================================================
``ok``             finite and bounded: displacement <= 1/2 a t^2 + 5 body diagonals; total
                   mechanical energy (kinetic + elastic - load work) never more than
                   0.5 max(|E_0|, M a L) above its start (the integrators dissipate or
                   oscillate by O(h)); from rest, max singular value of F <= 1 + max(1,
                   20 rho a L / E) (the static strain of the load is ~ rho a L / E, dynamics
                   at most double it, so a stiff body stretched 2x is a silent blow-up)
``diverged``       the solver raised :class:`gdcore.methods.Diverged` (detected: fine)
``rejected``       the solver refused the input up front with ValueError (detected: fine)
``SILENT_NAN``     non-finite output returned without an error (a bug)
``large``          finite, past that bound, but the load is extreme for the material: body
                   stress rho a L over E > 10 (L the body size), where stretches of 100x are
                   physical for a hyperelastic solid; not a solver failure
``UNBOUNDED``      finite but past the bound without an error at a moderate load (a silent
                   blow-up: a bug)
``SILENT_CLAMP``   MPM: particles outside the grid were moved into it without an error
``CRASH``          any other exception (a bug)
=================  ===========================================================================

``plan(blocks, solvers)`` lists the runs of a sweep, ``execute(run, n_frames)`` runs and
classifies one, ``markdown(...)`` tabulates them. This module sits above every solver (it
drives gdgen.sim and the baselines); nothing in the packages imports it.
"""
from __future__ import annotations

import itertools
import math
import os
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

G0 = 9.81
SIZE = 0.1  # m, cube edge
N_AXIS = 6  # lattice points per axis
DENSITY = 1000.0  # kg/m^3
ENERGY_GAIN = 0.5  # allowed rise of the total energy, x max(|E_0|, M a L)
STRAIN_FACTOR = 20.0  # allowed strain: max(1, STRAIN_FACTOR x the static load strain rho a L / E)
DISP_BODIES = 5.0  # displacement bound beyond free fall, in body diagonals

SOLVERS = ("reduced", "mpm", "spring_mass")
OK_STATUSES = ("ok", "large")
LOAD_RATIO_EXTREME = 10.0  # rho a L / E above which huge deformations are physical
DETECTED_STATUSES = ("diverged", "rejected")
BUG_STATUSES = ("SILENT_NAN", "UNBOUNDED", "SILENT_CLAMP", "CRASH")

NOMINAL = {"E": 1e5, "nu": 0.3, "dt": 1 / 30, "acc_g": 1.0, "J": 8, "start": "rest"}

E_FULL = [1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8, 1e9]
DT_FULL = [1e-4, 1e-3, 1e-2, 1 / 30]
NU_FULL = [0.0, 0.3, 0.45, 0.49]
ACC_FULL = [1.0, 10.0, 100.0]
J_FULL = [1, 2, 4, 8, 16, 32]

#: blocks: (name, {axis: values}); every block is a product over its axes, others nominal
FULL_BLOCKS = [
    ("E x dt", {"E": E_FULL, "dt": DT_FULL}),
    ("E x nu", {"E": E_FULL, "nu": NU_FULL}),
    ("E x acceleration", {"E": E_FULL, "acc_g": ACC_FULL}),
    ("nu x acceleration", {"nu": NU_FULL, "acc_g": ACC_FULL}),
    ("J x E", {"J": J_FULL, "E": [1e2, 1e5, 1e9]}),
    ("start x E", {"start": ["inverted", "compressed", "outside_grid"], "E": [1e2, 1e4, 1e6, 1e9]}),
    ("start x dt", {"start": ["inverted", "compressed"], "dt": [1e-4, 1e-2, 1 / 30]}),
    ("extreme corner", {"E": [1e2, 1e9], "nu": [0.49], "acc_g": [100.0], "dt": [1e-4, 1 / 30]}),
]
QUICK_BLOCKS = [
    ("E x dt", {"E": [1e2, 1e5, 1e9], "dt": [1e-3, 1 / 30]}),
    ("nu / acceleration", {"nu": [0.0, 0.49], "acc_g": [100.0]}),
    ("J", {"J": [1, 32]}),
    ("start", {"start": ["inverted", "outside_grid"]}),
]


@dataclass
class Run:
    solver: str
    E: float
    nu: float
    dt: float
    acc_g: float
    J: int
    start: str
    status: str = ""
    reason: str = ""
    max_disp_m: float | None = None
    bound_m: float | None = None
    max_stretch: float | None = None
    wall_s: float = 0.0
    stats: dict = field(default_factory=dict)
    blocks: list = field(default_factory=list)

    def key(self):
        return (self.solver, self.E, self.nu, self.dt, self.acc_g, self.J if self.solver == "reduced" else 0, self.start)


# ---------------------------------------------------------------------------- body
def body():
    """(points (N,3) m, per-point volume m^3, spacing h m, fixed mask (N,) = the x-min face)."""
    from gdgen.sim.synthetic import lattice_box

    X, vol = lattice_box([SIZE] * 3, N_AXIS, centre=(0.0, 0.0, 0.5))
    h = SIZE / N_AXIS
    fixed = X[:, 0] < X[:, 0].min() + 0.5 * h
    return X, vol, h, fixed


def start_state(start: str, X: np.ndarray):
    """(x0 (N,3), F0 (3,3) or None, use_fixed) of a start state (see module docstring)."""
    c = X.mean(0)
    if start == "rest":
        return X.copy(), None, True
    if start == "inverted":
        x0 = X.copy()
        x0[:, 2] = 2 * c[2] - x0[:, 2]
        return x0, np.diag([1.0, 1.0, -1.0]), False
    if start == "compressed":
        return c + 0.3 * (X - c), 0.3 * np.eye(3), False
    if start == "outside_grid":
        return X.copy(), None, False  # the offset is applied by the MPM runner (needs its grid)
    raise ValueError(f"unknown start '{start}'")


def classify(run: Run, x: np.ndarray, x0: np.ndarray, t_total: float, F: np.ndarray | None = None,
             energy: np.ndarray | None = None, mass: float = 0.0) -> None:
    """Set run.status from a returned trajectory x (T,N,3), deformation gradients F
    (T,N,3,3) and total mechanical energy per frame (T,) J (kinetic + elastic - load work).

    Bounded means: displacement <= 1/2 a t^2 + 5 body diagonals; total energy never above its
    start by more than ENERGY_GAIN x max(|E_0|, M a L) (backward Euler and MPM dissipate,
    symplectic Euler oscillates by O(h): a real gain is a blow-up); and, from rest, max
    singular value of F <= 1 + max(1, 20 rho a L / E). Past a bound at an extreme load
    (rho a L / E > 10) the run is ``large``, else ``UNBOUNDED``.
    """
    diag = math.sqrt(3) * SIZE
    a = run.acc_g * G0
    run.bound_m = 0.5 * a * t_total**2 + DISP_BODIES * diag
    if not np.isfinite(x).all() or (F is not None and not np.isfinite(F).all()) or (
            energy is not None and not np.isfinite(energy).all()):
        run.status, run.reason = "SILENT_NAN", "non-finite output returned without Diverged"
        return
    run.max_disp_m = float(np.abs(x - x0[None]).max())
    run.max_stretch = None
    load = load_ratio(run)
    stretch_bound = 1.0 + max(1.0, STRAIN_FACTOR * load)
    if F is not None:
        sv = np.linalg.svd(F.reshape(-1, 3, 3), compute_uv=False)
        run.max_stretch = float(sv.max())
    why = None
    if energy is not None:
        scale = max(abs(float(energy[0])), mass * a * SIZE, 1e-12)
        gain = float(np.max(energy) - energy[0])
        run.stats["energy_gain_rel"] = gain / scale
        if gain > ENERGY_GAIN * scale:
            why = f"energy grew by {gain:.3g} J (scale {scale:.3g} J)"
    if why is None and run.max_disp_m > run.bound_m:
        why = f"displacement {run.max_disp_m:.3g} m > bound {run.bound_m:.3g} m"
    if why is None and run.start == "rest" and run.max_stretch is not None and run.max_stretch > stretch_bound:
        why = f"stretch {run.max_stretch:.3g} > {stretch_bound:.3g}"
    if why is None:
        run.status = "ok"
        return
    if load > LOAD_RATIO_EXTREME:
        run.status, run.reason = "large", f"{why}; load rho a L / E = {load:.3g}"
    else:
        run.status, run.reason = "UNBOUNDED", f"{why}; load rho a L / E = {load:.3g}"


def load_ratio(run: Run) -> float:
    """Dimensionless load rho a L / E: body stress from the acceleration over the modulus."""
    return DENSITY * run.acc_g * G0 * SIZE / run.E


# ---------------------------------------------------------------------------- solvers
def run_reduced(run: Run, n_frames: int) -> None:
    from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
    from gdgen.sim.synthetic import smooth_model

    X, vol, h, fixed = body()
    model = smooth_model(X, vol, n_handles=run.J, seed=0, E=(run.E, 0, 0, 0), density=DENSITY, nu=run.nu)
    x0, F0, use_fixed = start_state(run.start, X)
    solver = ReducedSolver(model, run.dt, fixed=fixed if use_fixed else None, floor=None,
                           config=SolverConfig(n_cubature=N_AXIS**3))
    Z0 = None
    if run.start != "rest":
        Z0 = solver.project_points(x0)
        x0 = solver.positions(Z0)
    Zs, Vs = solver.rollout(n_frames, np.array([0.0, 0.0, -run.acc_g * G0]), Z0=Z0)
    x = solver.frames_to_points(Zs)
    F = np.stack([solver.deformation_gradients(Z) for Z in Zs])
    Fext = solver.external_load(np.array([0.0, 0.0, -run.acc_g * G0]))
    energy = np.array([0.5 * float(np.sum((V @ solver.M) * V)) + solver.elastic(Z, 0)[0] - float(np.sum(Fext * Z))
                       for Z, V in zip(Zs, Vs)])
    run.stats = dict(solver.newton_summary(), det_F0_min=float(np.linalg.det(F[0]).min()))
    classify(run, x, x0, (n_frames - 1) * run.dt, F, energy, float(solver.mass.sum()))
    conv = run.stats.get("converged_fraction", 1.0)
    if run.status == "ok" and conv < 1.0:
        run.reason = f"Newton converged in {conv:.0%} of steps (cap {solver.cfg.max_iter} iterations)"


def run_mpm(run: Run, n_frames: int) -> None:
    from baselines.mpm.config import MPMConfig
    from baselines.mpm.mls_mpm import MPMControl, MPMSolver, build_model, elastic_energy_density, run_frames

    X, vol, h, fixed = body()
    x0, F0, use_fixed = start_state(run.start, X)
    cfg = MPMConfig(n_grid=24, max_substeps=64)
    model = build_model(X, DENSITY * np.full(len(X), vol), np.full(len(X), vol),
                        fixed if use_fixed else np.zeros(len(X), bool), cfg)
    if run.start == "outside_grid":
        lo, hi = model.interior()
        x0 = X + 10.0 * (hi - lo)[None] * np.array([1.0, 0.0, 0.0])
    solver = MPMSolver(model, n_slots=2)
    times = np.arange(n_frames) * run.dt
    state0 = {"x": x0}
    if F0 is not None:
        state0["F"] = np.tile(F0, (len(X), 1, 1))
    control = MPMControl(np.array([0.0, 0.0, -run.acc_g * G0]))
    x, F, st = run_frames(solver, state0, times, 0.0, control, run.E, run.nu, cfg, record_F=True)
    run.stats = {"substeps": st["substeps"], "max_substeps_per_frame": st["max_per_frame"],
                 "cfl_substeps_per_frame": model.cfl_substeps(run.E, run.nu, 0.0, run.dt, cfg),
                 "max_stable_E_Pa": model.max_stable_E(run.nu, 0.0, run.dt, cfg)}
    if run.start == "outside_grid" and np.isfinite(x).all():
        lo, hi = model.interior()
        moved = float(np.abs(x[-1] - x0).max())
        if moved > run.acc_g * G0 * ((n_frames - 1) * run.dt) ** 2 + DISP_BODIES * math.sqrt(3) * SIZE:
            run.status = "SILENT_CLAMP"
            run.reason = f"particles starting outside the grid were moved {moved:.3g} m into it, no error"
            run.max_disp_m = moved
            return
    m = model.mass
    g = np.array([0.0, 0.0, -run.acc_g * G0])
    v = np.zeros_like(x)
    v[1:] = (x[1:] - x[:-1]) / run.dt  # frame-difference velocity (the solver keeps v per substep only)
    el = np.array([float(model.vol @ elastic_energy_density(Ft, run.E, run.nu, model.model)) for Ft in F]) \
        if np.isfinite(F).all() else np.full(len(F), np.nan)
    energy = 0.5 * np.einsum("n,tni->t", m, v * v) + el - np.einsum("n,tni,i->t", m, x, g)
    classify(run, x, x0, (n_frames - 1) * run.dt, F, energy, float(m.sum()))


def run_spring(run: Run, n_frames: int) -> None:
    from baselines.spring_mass.network import make_springs
    from baselines.spring_mass.solver import SpringMassSolver, SpringSystem

    X, vol, h, fixed = body()
    x0, F0, use_fixed = start_state(run.start, X)
    m = np.full(len(X), DENSITY * vol)
    springs, L0 = make_springs(X, 10, 1.8 * h)
    system = SpringSystem(X, m, fixed if use_fixed else np.zeros(len(X), bool), springs, L0)
    k = run.E * h  # N/m: a lattice spring of length h carrying stress E over area h^2 at strain 1
    c = 2 * 0.05 * math.sqrt(k * m[0])  # damping ratio 0.05
    theta_k = np.full(len(X), math.log(k))
    theta_c = np.full(len(X), math.log(c))
    solver = SpringMassSolver(system, None, cfl=0.5, min_substeps=2, max_substeps=64, max_halvings=4)
    g = np.array([0.0, 0.0, -run.acc_g * G0])
    x, v = solver.simulate_safe(theta_k, theta_c, x0, np.zeros_like(x0), g, np.zeros_like(x0), n_frames, run.dt,
                                math.sqrt(3) * SIZE)
    run.stats = {"substeps_per_frame": solver.last_substeps,
                 "stable_substeps_per_frame": int(math.ceil(run.dt * sum(system.max_rates(theta_k, theta_c))
                                                            / (2 * 0.5)))}
    energy = system.energy(x, v, theta_k, g, np.zeros_like(x0))
    classify(run, x, x0, (n_frames - 1) * run.dt, None, energy, float(m.sum()))


RUNNERS = {"reduced": run_reduced, "mpm": run_mpm, "spring_mass": run_spring}


def applicable(solver: str, p: dict) -> bool:
    if solver != "reduced" and p["J"] != NOMINAL["J"]:
        return False  # J is the reduced solver's axis
    if solver == "spring_mass" and p["nu"] != NOMINAL["nu"]:
        return False  # a spring network has no Poisson ratio
    if solver != "mpm" and p["start"] == "outside_grid":
        return False  # only MPM has a grid
    return True


def plan(blocks, solvers) -> list[Run]:
    runs: dict = {}
    for name, axes in blocks:
        keys = list(axes)
        for combo in itertools.product(*(axes[k] for k in keys)):
            p = dict(NOMINAL, **dict(zip(keys, combo)))
            for s in solvers:
                if not applicable(s, p):
                    continue
                r = Run(s, float(p["E"]), float(p["nu"]), float(p["dt"]), float(p["acc_g"]), int(p["J"]), p["start"])
                r = runs.setdefault(r.key(), r)
                if name not in r.blocks:
                    r.blocks.append(name)
    return list(runs.values())


def execute(run: Run, n_frames: int) -> Run:
    """Run one configuration and classify it (never raises)."""
    from gdcore.methods import Diverged

    t0 = time.perf_counter()
    try:
        RUNNERS[run.solver](run, n_frames)
    except Diverged as e:
        run.status, run.reason = "diverged", str(e)[:200]
    except ValueError as e:
        run.status, run.reason = "rejected", str(e)[:200]
    except Exception as e:  # a crash is a bug: keep the message and where it came from
        tb = traceback.extract_tb(e.__traceback__)[-1]
        run.status = "CRASH"
        run.reason = f"{type(e).__name__}: {str(e)[:160]} ({os.path.basename(tb.filename)}:{tb.lineno})"
    run.wall_s = time.perf_counter() - t0
    return run


# ---------------------------------------------------------------------------- report
_SYMBOL = {"ok": "ok", "large": "large", "diverged": "D", "rejected": "R", "SILENT_NAN": "NaN!", "UNBOUNDED": "UNB!",
           "SILENT_CLAMP": "CLAMP!", "CRASH": "CRASH!"}


def format_number(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, float) and abs(v - 1 / 30) < 1e-12:
        return "1/30"
    return f"{v:g}"


def markdown(runs: list[Run], blocks, n_frames: int, total_s: float) -> str:
    lines = ["# Solver stress sweep", "",
             f"{len(runs)} runs of {n_frames} frames, {total_s:.0f} s. Body: {SIZE} m cube, {N_AXIS}^3 lattice points, "
             f"{DENSITY:g} kg/m^3; acceleration along -z. Symbols: ok = finite and bounded; large = finite, "
             f"deformation past the bound at an extreme load rho a L / E > {LOAD_RATIO_EXTREME:g} (physical, not a "
             "failure); D = Diverged raised "
             "(detected); R = rejected up front (ValueError); NaN! / UNB! / CLAMP! / CRASH! = silent failure (bug).",
             f"Nominal values: E {NOMINAL['E']:g} Pa, nu {NOMINAL['nu']}, dt 1/30 s, a 1 g, J {NOMINAL['J']}, "
             "start rest (cantilever).", ""]
    by_key = {}
    for r in runs:
        for b in r.blocks:
            by_key.setdefault(b, []).append(r)
    for name, axes in blocks:
        rs = by_key.get(name, [])
        if not rs:
            continue
        keys = list(axes)
        lines += [f"## {name}", ""]
        for s in SOLVERS:
            srs = [r for r in rs if r.solver == s]
            if not srs or ("J" in keys and s != "reduced") or ("nu" in keys and s == "spring_mass"):
                continue  # the block's axis is not this solver's
            lines.append(f"**{s}**")
            lines.append("")
            if len(keys) == 2:
                rk, ck = keys[1], keys[0]  # rows: second axis, columns: first (E usually first)
                cols = [v for v in axes[ck] if any(getattr(r, ck) == v for r in srs)]
                rows = [v for v in axes[rk] if any(getattr(r, rk) == v for r in srs)]
                lines.append(f"| {rk} \\ {ck} | " + " | ".join(format_number(c) for c in cols) + " |")
                lines.append("|---|" + "---|" * len(cols))
                for rv in rows:
                    cells = []
                    for cv in cols:
                        m = [r for r in srs if getattr(r, rk) == rv and getattr(r, ck) == cv]
                        cells.append(_SYMBOL.get(m[0].status, m[0].status) if m else "")
                    lines.append(f"| {format_number(rv)} | " + " | ".join(cells) + " |")
            else:
                lines.append("| " + " | ".join(keys) + " | status | note |")
                lines.append("|" + "---|" * (len(keys) + 2))
                for r in srs:
                    lines.append("| " + " | ".join(format_number(getattr(r, k)) for k in keys) +
                                 f" | {_SYMBOL.get(r.status, r.status)} | {r.reason[:90]} |")
            lines.append("")
    bugs = [r for r in runs if r.status in BUG_STATUSES]
    lines += ["## Silent failures (bugs)", ""]
    if not bugs:
        lines.append("None: every run was finite and bounded or raised a clear error.")
    for r in bugs:
        lines.append(f"- {r.solver} E={r.E:g} nu={r.nu} dt={format_number(r.dt)} a={r.acc_g:g} g J={r.J} start={r.start}: "
                     f"**{r.status}** {r.reason}")
    det = [r for r in runs if r.status in DETECTED_STATUSES]
    lines += ["", "## Detected divergences / rejections", ""]
    for s in SOLVERS:
        d = [r for r in det if r.solver == s]
        if d:
            reasons = sorted({r.reason.split("(")[0][:80] for r in d})
            lines.append(f"- {s}: {len(d)} runs; " + "; ".join(reasons[:4]))
    counts = {s: {st: sum(1 for r in runs if r.solver == s and r.status == st)
                  for st in OK_STATUSES + DETECTED_STATUSES + BUG_STATUSES} for s in SOLVERS}
    lines += ["", "## Counts", "", "| solver | " + " | ".join(OK_STATUSES + DETECTED_STATUSES + BUG_STATUSES) + " |",
              "|---|" + "---|" * (len(OK_STATUSES + DETECTED_STATUSES + BUG_STATUSES))]
    for s, c in counts.items():
        if sum(c.values()):
            lines.append(f"| {s} | " + " | ".join(str(v) for v in c.values()) + " |")
    return "\n".join(lines) + "\n"
