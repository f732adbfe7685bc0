"""Typed configs of the MLS-MPM solver and its two baselines.

``config`` dicts passed to ``fit`` are overrides of these dataclasses; the special key
``"preset"`` selects ``"default"`` or ``"quick"`` (tiny budgets for smoke tests) first.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


@dataclass
class MPMConfig:
    """Numerical settings of the solver (shared by both baselines).

    Grid: cell size dx = max(dx_per_spacing * h, extent / (n_grid - 2 pad)) with h the
    median nearest-neighbour spacing of the rest points, so there are ~dx_per_spacing^3
    particles per cell for a solid and no axis has more than ``n_grid`` cells. The domain is
    the bbox of the rest points and the observed frames, grown by ``margin`` (fraction of
    the rest bbox diagonal, at least 3 cells) and extended down to the floor if there is one.
    Substeps: dt_sub = cfl * dx / (v_max + c_p), c_p = sqrt((lam + 2 mu) / rho_min) the
    P-wave speed (>= sqrt(E/rho)), at most ``max_substeps`` per frame (beyond that E is
    clipped to the stiffest value the budget keeps stable, reported in info).
    """

    model: str = "fixed_corotated"  # or "neo_hookean"
    n_grid: int = 40  # max cells along any axis
    dx_per_spacing: float = 2.0
    margin: float = 0.5  # fraction of the rest bbox diagonal added on each side
    bound: int = 3  # node layers of the slip box boundary on each face
    cfl: float = 0.4
    max_substeps: int = 64  # per frame
    over_cfl: str = "raise"  # CFL needs > max_substeps: "raise" Diverged, or "allow" (run above the bound)
    min_substeps: int = 1
    fixed_radius: float = 1.0  # grid nodes within this many cells of a fixed particle are held
    # the floor: a penalty force on the particles ("contact"), a position projection on the particles
    # with grid support one cell down ("particle"), or grid nodes at the plane ("grid"): see mls_mpm.FLOOR_MODES
    floor_mode: str = "contact"
    contact_stiffness: float = 0.25  # "contact": spring per particle, x m_p / dt^2 (omega dt = 0.5)
    contact_damping: float = 1.0  # "contact": damping ratio of that spring


@dataclass
class PhysGaussianConfig:
    """PhysGaussian: a predefined (not fitted) homogeneous elastic material."""

    E: float = 1e5  # Young's modulus, Pa
    nu: float = 0.3  # Poisson ratio
    density: float | None = None  # kg/m^3; None = use the scene's per-point mass
    mpm: MPMConfig = None  # type: ignore[assignment]
    future_start: str = "observed"  # "observed": state from the last observed frames; "simulated": continue own rollout
    neighbours: int = 12  # k for the least-squares F / velocity-gradient estimate of the future start

    def __post_init__(self):
        # the material is fixed, so the substep budget must cover its CFL count (duck/torus at
        # E = 1e5 Pa need 71-73 per 1/30 s frame; the count adapts, so easy scenes pay nothing)
        if self.mpm is None:
            self.mpm = MPMConfig(max_substeps=128)
        elif isinstance(self.mpm, dict):
            self.mpm = replace(MPMConfig(max_substeps=128), **self.mpm)


@dataclass
class DiffMPMConfig:
    """DiffMPM: global log E (and nu) fitted by differentiable MLS-MPM + Adam."""

    E_init: float = 1e5  # Pa
    nu_init: float = 0.3
    fit_nu: bool = True
    nu_max: float = 0.45
    E_min: float = 1e2
    E_max: float = 1e8
    density: float | None = None
    # Adam iterations. ~7 s each on cabinet on an idle 2-core machine, so 6 fit inside the
    # wall-time cap there; at load ~3 an iteration takes ~11 s and the cap cuts the fit after 4
    # (the table footnotes it). Cabinet, observed / future / novel Chamfer: 12 iterations 0.00362 / 0.0217 / 0.00842,
    # 6: 0.00364 / 0.00687 / 0.00838 (the fitted E softens with more iterations; static rest
    # 0.0037 / 0.0093 / 0.0083)
    iters: int = 6
    max_fit_seconds: float = 45.0  # wall-clock cap on the Adam loop (info["budget_cut"] says when it cut it)
    lr: float = 0.2  # Adam step on log E (and on the nu logit)
    fit_frames: int | None = 20  # first observed frames simulated in the fit (None = all)
    checkpoint_frames: bool = True  # backward recomputes each frame's substeps from frame checkpoints (memory)
    frame_stride: int = 1  # loss on every k-th frame
    max_loss_points: int | None = 2000  # loss on a random subset of points (seeded)
    mpm: MPMConfig = None  # type: ignore[assignment]
    neighbours: int = 12
    future_start: str = "observed"

    def __post_init__(self):
        if self.mpm is None:
            self.mpm = MPMConfig(max_substeps=40)
        elif isinstance(self.mpm, dict):
            self.mpm = replace(MPMConfig(max_substeps=40), **self.mpm)


_QUICK = {
    PhysGaussianConfig: {"mpm": {"n_grid": 24, "max_substeps": 64}},  # E is fixed: the CFL count must fit
    DiffMPMConfig: {"iters": 3, "fit_frames": 8, "max_loss_points": 300, "mpm": {"n_grid": 20, "max_substeps": 12}},
}


def resolve_config(cls, config: dict | None):
    """Build ``cls`` from a preset plus overrides; unknown keys raise ValueError.

    Nested ``mpm`` overrides may be given as a dict ``{"mpm": {"n_grid": 32}}`` or flat with
    the prefix ``"mpm."`` (``{"mpm.n_grid": 32}``).
    """
    config = dict(config or {})
    preset = config.pop("preset", "default")
    if preset not in ("default", "quick"):
        raise ValueError(f"unknown preset '{preset}' (default | quick)")
    base = dict(_QUICK.get(cls, {})) if preset == "quick" else {}
    mpm_over = dict(base.pop("mpm", {}))
    for k in list(config):
        if k.startswith("mpm."):
            mpm_over[k[4:]] = config.pop(k)
    if isinstance(config.get("mpm"), dict):
        mpm_over.update(config.pop("mpm"))
    names = {f.name for f in fields(cls)}
    mpm_names = {f.name for f in fields(MPMConfig)}
    bad = [k for k in list(config) + list(mpm_over) if k not in names and k not in mpm_names]
    if bad:
        raise ValueError(f"{cls.__name__}: unknown config key(s) {bad}")
    # flat MPM keys are accepted for convenience (e.g. {"n_grid": 32})
    for k in list(config):
        if k in mpm_names and k not in names:
            mpm_over[k] = config.pop(k)
    base.update(config)
    obj = cls(**base)
    obj.mpm = replace(obj.mpm, **mpm_over)
    check_config(obj)
    return obj


def check_config(cfg) -> None:
    """One ValueError naming the key for values no run can use (E <= 0, nu outside [0, 0.5),
    zero substeps, a grid too small for the boundary layers, ...)."""
    import math

    def num(obj, name, lo=None, lo_open=True, hi=None, hi_open=True, integer=False, optional=False, prefix=""):
        if not hasattr(obj, name):
            return  # a field this version of the config does not have
        v = getattr(obj, name)
        if v is None and optional:
            return
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        if integer:
            ok = ok and isinstance(v, int)
        if ok and lo is not None:
            ok = v > lo if lo_open else v >= lo
        if ok and hi is not None:
            ok = v < hi if hi_open else v <= hi
        if not ok:
            rng = f"{'(' if lo_open else '['}{lo}, {hi if hi is not None else 'inf'}{')' if hi_open else ']'}"
            raise ValueError(f"{type(cfg).__name__}: {prefix}{name}: expected {'an integer' if integer else 'a number'} "
                             f"in {rng} (got {v!r})")

    m = cfg.mpm
    num(m, "n_grid", 2 * (m.bound + 1) + 4 if isinstance(m.bound, int) else 0, False, integer=True, prefix="mpm.")
    num(m, "bound", 1, False, integer=True, prefix="mpm.")
    num(m, "dx_per_spacing", 0, prefix="mpm.")
    num(m, "margin", 0, False, prefix="mpm.")
    num(m, "cfl", 0, True, 1, False, prefix="mpm.")
    num(m, "min_substeps", 1, False, integer=True, prefix="mpm.")
    num(m, "max_substeps", max(1, m.min_substeps) if isinstance(m.min_substeps, int) else 1, False, integer=True,
        prefix="mpm.")
    num(m, "fixed_radius", 0, False, prefix="mpm.")
    if getattr(m, "floor_mode", "contact") not in ("contact", "particle", "grid"):
        raise ValueError(f"{type(cfg).__name__}: mpm.floor_mode: expected 'contact', 'particle' or 'grid' "
                         f"(got {m.floor_mode!r})")
    num(m, "contact_stiffness", 0, True, 1, False, prefix="mpm.")
    num(m, "contact_damping", 0, False, prefix="mpm.")
    if m.over_cfl not in ("raise", "allow"):
        raise ValueError(f"{type(cfg).__name__}: mpm.over_cfl: expected 'raise' or 'allow' (got {m.over_cfl!r})")
    num(cfg, "density", 0, optional=True)
    num(cfg, "neighbours", 4, False, integer=True)
    if hasattr(cfg, "E"):  # PhysGaussian
        num(cfg, "E", 0)
        num(cfg, "nu", 0, False, 0.5)
    else:  # DiffMPM
        num(cfg, "E_init", 0)
        num(cfg, "E_min", 0)
        num(cfg, "E_max", cfg.E_min if isinstance(cfg.E_min, (int, float)) else 0)
        num(cfg, "nu_init", 0, False, 0.5)
        num(cfg, "nu_max", 0, False, 0.5)
        num(cfg, "iters", 0, False, integer=True)
        num(cfg, "lr", 0)
        num(cfg, "fit_frames", 2, False, integer=True, optional=True)
        num(cfg, "frame_stride", 1, False, integer=True)
        num(cfg, "max_loss_points", 1, False, integer=True, optional=True)


def config_dict(cfg) -> dict:
    return asdict(cfg)
