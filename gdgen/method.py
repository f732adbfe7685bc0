"""GDGen as a :mod:`gdcore.methods` method: fit (``gdgen.fit.fit_gdgen``), calibrate, simulate.

fit: observation-driven eigenmodes + anisotropic material field (Torch, :mod:`gdgen.fit`),
then the global stiffness scale and strain-rate damping calibrated on the observed window
(:mod:`gdgen.sim.calibrate`: once for rollouts from rest, once more for continuations,
which the ``future`` rollout uses). rollout: the reduced anisotropic backward-Euler Newton
simulator (:class:`gdgen.sim.ReducedSolver`) on the scene's sample points; ``covariances``
gives Sigma' = F Sigma F^T for splat scenes.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from gdcore.methods import Fitted, check_rollout


@dataclass
class ReducedMethodConfig:
    """Typed config of :class:`GDGenMethod` / SimplicitsMethod.

    ``fit``: overrides of :class:`gdgen.fit.FitConfig` (its ``preset`` follows ours);
    ``solver``: overrides of :class:`gdgen.sim.SolverConfig`; ``calib``: overrides of
    :class:`gdgen.sim.calibrate.CalibConfig`; ``future``: overrides of
    :class:`gdgen.sim.future.FutureConfig` (the future rollout's start, settled-scene
    equilibrium and blow-up guard); ``guard``: overrides of
    :class:`gdgen.sim.guard.GuardConfig` (the observed and novel rollouts' guard: a diverged
    rollout rerun with more substeps, then held at rest); ``calibrate``: False keeps s = 1, gamma = 0
    (s = stiffness_scale, gamma = damping then)."""

    preset: str = "default"
    fit: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    calib: dict = field(default_factory=dict)
    future: dict = field(default_factory=dict)
    guard: dict = field(default_factory=dict)
    calibrate: bool = True
    calibrate_future: bool = True   # separate (s, gamma) for the future rollout (continuation fit)
    stiffness_scale: float = 1.0
    damping: float = 0.0
    progress: bool = False
    # GDGen: when the fit found a joint (FitConfig.joint_anchors), fit once more without joint
    # anchors and keep the model whose calibrated observed-window loss is lower (a clamped
    # elastic rod's still points near the clamp can look like a hinge; see gdgen.fit.anchors)
    joint_selection: bool = True
    # ... unless the joint is clear-cut: the moving part turns as one rigid body about it (its
    # rigid-turn residual, gdgen.fit.joint_rigidity, below this). A rigid turn about still
    # points by the fixed body is a hinge, not a clamp, and the second fit cannot win there
    # (cabinet: residual 0.015, anchors 10x better; clamped rod: residual 1.0). 0: always both fits
    joint_rigid_tol: float = 0.1

    @classmethod
    def from_dict(cls, config: dict | None) -> "ReducedMethodConfig":
        config = dict(config or {})
        names = {f.name for f in fields(cls)}
        bad = [k for k in config if k not in names]
        if bad:
            raise ValueError(f"unknown config key(s) {bad}; known: {sorted(names)}")
        cfg = cls(**config)
        if cfg.preset not in ("default", "quick"):
            raise ValueError(f"unknown preset '{cfg.preset}' (use 'default' or 'quick')")
        from gdgen.sim.calibrate import CalibConfig
        from gdgen.sim.config import SolverConfig
        from gdgen.sim.future import FutureConfig
        from gdgen.sim.guard import GuardConfig

        for key, klass in (("solver", SolverConfig), ("calib", CalibConfig), ("future", FutureConfig),
                           ("guard", GuardConfig)):
            sub = getattr(cfg, key)
            if not isinstance(sub, dict):
                raise ValueError(f"config '{key}': expected a dict of overrides, got {type(sub).__name__}")
            known = {f.name for f in fields(klass)}
            bad = [k for k in sub if k not in known]
            if bad:
                raise ValueError(f"unknown {key} config key(s) {bad}; known: {sorted(known)}")
        sv = cfg.solver
        for k in ("n_cubature", "substeps", "max_iter", "n_grid"):
            for d in (cfg.solver, cfg.calib):
                if k in d and (not isinstance(d[k], (int, np.integer)) or d[k] < 1):
                    raise ValueError(f"config {k}: expected an integer >= 1, got {d[k]!r}")
        for k in ("tol", "c_fix", "c_floor", "friction_eps", "stiffness_scale"):
            if k in sv and not (np.isfinite(sv[k]) and sv[k] > 0):
                raise ValueError(f"config solver.{k}: expected a finite number > 0, got {sv[k]!r}")
        if "damping" in sv and not (np.isfinite(sv["damping"]) and sv["damping"] >= 0):
            raise ValueError(f"config solver.damping: expected a finite number >= 0, got {sv['damping']!r}")
        if not (isinstance(cfg.joint_rigid_tol, (int, float)) and 0 <= cfg.joint_rigid_tol < math.inf):
            raise ValueError(f"config joint_rigid_tol: expected a finite number >= 0, got {cfg.joint_rigid_tol!r}")
        if not (np.isfinite(cfg.stiffness_scale) and cfg.stiffness_scale > 0) or not cfg.damping >= 0:
            raise ValueError("config stiffness_scale must be > 0 and damping >= 0")
        for key, klass in (("future", FutureConfig), ("guard", GuardConfig)):
            try:
                klass(**getattr(cfg, key)).validate()
            except (TypeError, ValueError) as exc:
                raise ValueError(f"config {key}: {exc}") from None
        return cfg


def solver_and_calib_configs(cfg: ReducedMethodConfig):
    from gdgen.sim.calibrate import CalibConfig
    from gdgen.sim.config import SolverConfig

    if cfg.preset == "quick":
        sc = SolverConfig(n_cubature=200, max_iter=15)
        cc = CalibConfig(n_grid=4, n_golden=1, damping_grid=(0.0,), calib_cubature=64, calib_max_iter=6,
                         calib_frames=10)
    else:
        sc = SolverConfig(n_cubature=600)
        cc = CalibConfig(n_grid=7, n_golden=3, calib_cubature=200)
    return replace(sc, **cfg.solver), replace(cc, **cfg.calib)


def solver_overrides(*cals: dict) -> dict:
    """The SolverConfig fields the rollouts of the calibrations ``cals`` need (their
    ``"solver_overrides"``, set when a calibration fell back to a more robust solver, see
    :func:`gdgen.sim.calibrate.calibrate`; later calibrations win)."""
    out = {}
    for c in cals:
        out.update(c.get("solver_overrides") or {})
    return out


def calibrated_solver_config(solver_cfg, cal: dict, *under: dict):
    """``solver_cfg`` for rollouts under the calibration ``cal``: its stiffness scale and damping
    and the solver settings its rollouts need (:func:`solver_overrides`). ``under``: the
    calibrations ``cal`` ran on top of (a continuation calibration on the main one's
    settings), whose overrides apply first."""
    return replace(solver_cfg, stiffness_scale=cal["stiffness_scale"], damping=cal["damping"],
                   **solver_overrides(*under, cal))


def fit_reduced(name: str, scene, model, cfg: ReducedMethodConfig, info: dict, seed: int) -> Fitted:
    """Calibrate a ReducedModel on the scene's observed window and package the Fitted."""
    from gdgen.sim.calibrate import calibrate

    solver_cfg, calib_cfg = solver_and_calib_configs(cfg)
    solver_cfg = replace(solver_cfg, seed=int(seed))
    skipped = list(info.get("skipped", []))
    if scene.floor is None:
        skipped.append("no floor contact (scene has no floor)")
    if not np.asarray(scene.fixed).any():
        skipped.append("no fixed DOFs (no fixed points)")
    cal_future = None
    if cfg.calibrate and scene.observed is not None:
        cal = calibrate(model, scene, solver_cfg, calib_cfg)
        if cfg.calibrate_future:
            from gdgen.sim.calibrate import calibrate_continuation

            # on the solver settings the main calibration's rollouts need (its fallback's)
            cal_future = calibrate_continuation(model, scene, replace(solver_cfg, **solver_overrides(cal)),
                                                calib_cfg, main=cal)
    else:
        cal = {"stiffness_scale": cfg.stiffness_scale, "damping": cfg.damping, "loss": float("nan")}
        skipped.append("no calibration (disabled or no observed window)")
    # a calibration that fell back to a more robust solver names the settings its rollouts need
    future_cfg = None if cal_future is None else calibrated_solver_config(solver_cfg, cal_future, cal)
    solver_cfg = calibrated_solver_config(solver_cfg, cal)
    if cal_future is None:
        future_cfg = solver_cfg
    from gdgen.sim.calibrate import make_solver

    probe = make_solver(model, scene, solver_cfg)
    if probe.n_removed:
        skipped.append(f"fixed DOFs removed ({probe.n_removed} of {probe.K} per axis)")
    if scene.representation != "gaussians":
        skipped.append("no covariance update (input is not splats)")
    for label, c in (("calibration", cal), ("future calibration", cal_future or {})):
        if c.get("fallback"):  # every candidate of the search diverged: what was done instead
            skipped.append(f"{label} fallback: {c['fallback']}")
    info = dict(info)
    info.update({
        "stiffness_scale": cal["stiffness_scale"],
        "E_iso_median_Pa": float(np.median(np.asarray(model.E)[:, 0]) * cal["stiffness_scale"]),
        "damping_s": cal["damping"], "calibration_loss": cal["loss"],
        "calibration": {k: v for k, v in cal.items() if k not in ("stiffness_scale", "damping", "loss")},
        "J": int(model.n_handles - 1), "skipped": skipped, "solver": asdict(solver_cfg),
    })
    if cal_future is not None:
        info.update({"future_stiffness_scale": cal_future["stiffness_scale"], "future_damping_s": cal_future["damping"],
                     "future_calibration_loss": cal_future["loss"],
                     "future_calibration_time_s": cal_future["time_s"],
                     "future_calibration_fallback": cal_future.get("fallback")})
    from gdgen.sim.future import FutureConfig
    from gdgen.sim.guard import GuardConfig

    payload = {"model": model, "solver_cfg": solver_cfg, "future_cfg": future_cfg,
               "future": FutureConfig(**cfg.future).validate(), "guard": GuardConfig(**cfg.guard).validate(),
               "fit": info.pop("_fit", None)}
    return Fitted(method=name, payload=payload, info=info)


def rollout_reduced(fitted: Fitted, scene, segment: str) -> np.ndarray:
    from gdgen.sim.calibrate import segment_rollout

    t0 = time.perf_counter()
    cfg = fitted.payload["solver_cfg"]
    if segment == "future":
        cfg = fitted.payload.get("future_cfg", cfg)
    res = segment_rollout(fitted.payload["model"], scene, segment, cfg, future=fitted.payload.get("future"),
                          guard=fitted.payload.get("guard"))
    fitted.info.setdefault("newton", {})[segment] = dict(res.stats.summary(), time_s=time.perf_counter() - t0)
    if segment == "future" and res.report:  # the start estimate, settled detection and blow-up guard
        fitted.info["future_start"] = res.report
    # what the rollout guard (gdgen.sim.guard) did, in the info and the row's skipped items
    guard = {k: res.report[k] for k in ("retry", "retry_reason", "blowup") if k in res.report}
    if guard:
        fitted.info.setdefault("guard", {})[segment] = guard
        skipped = fitted.info.setdefault("skipped", [])
        notes = []
        if "retry" in guard:
            notes.append(f"{segment} rollout {guard['retry']}")
        if "blowup" in guard:
            notes.append(f"{segment} rollout held at its start pose (blow-up: {guard['blowup']})")
        skipped.extend(n for n in notes if n not in skipped)
    fitted.payload.setdefault("Zs", {})[segment] = res.Z  # (T,3,K) for covariances()
    return check_rollout(res.points, scene, segment)


def covariances_reduced(fitted: Fitted, scene, segment: str) -> np.ndarray:
    """Deformed splat covariances Sigma'_t = F_t Sigma F_t^T (T,G,3,3) m^2 of a GS scene, F from
    the reduced DOFs of the last ``rollout`` of ``segment`` at the splat centres (= sample points)."""
    from gdgen.sim.outputs import deformation_gradients

    if scene.gaussians is None:
        raise ValueError(f"scene '{scene.name}' has no Gaussian splats")
    Zs = fitted.payload.get("Zs", {}).get(segment)
    if Zs is None:
        rollout_reduced(fitted, scene, segment)
        Zs = fitted.payload["Zs"][segment]
    m = fitted.payload["model"]
    cfg = fitted.payload["solver_cfg"] if segment != "future" else fitted.payload.get("future_cfg",
                                                                                      fitted.payload["solver_cfg"])
    enrichment = None
    if cfg.pin_enrich > 0:  # the rollout's system appended gated columns (SolverConfig.pin_enrich)
        from gdgen.sim.system import ReducedSystem

        enrichment = ReducedSystem(m, scene.fixed, cfg).enrichment
    F = deformation_gradients(Zs, m.rest_points, m.w, m.grad_w, enrichment)
    S = np.asarray(scene.gaussians.covariances, float)
    return F @ S[None] @ np.swapaxes(F, -1, -2)


class ReducedOrderMethod:
    """Shared shape of the eigenmode methods (GDGen, Simplicits): ``eigenmodes(scene, cfg,
    seed) -> (FitResult, ReducedModel, info)`` is what differs; calibration
    (:func:`fit_reduced`) and the reduced-solver rollouts are the same."""

    name = "reduced"

    def eigenmodes(self, scene, cfg: ReducedMethodConfig, seed: int):  # pragma: no cover - abstract
        raise NotImplementedError

    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted:
        cfg = ReducedMethodConfig.from_dict(config)
        t0 = time.perf_counter()
        res, model, info = self.eigenmodes(scene, cfg, seed)
        info = {"fit_time_s": time.perf_counter() - t0, "final_losses": res.info.get("final_losses", {}), **info}
        fitted = fit_reduced(self.name, scene, model, cfg, info, seed)
        fitted.payload["fit"] = res
        fitted.info["total_fit_time_s"] = time.perf_counter() - t0
        return fitted

    def rollout(self, fitted: Fitted, scene, segment: str) -> np.ndarray:
        return rollout_reduced(fitted, scene, segment)

    def covariances(self, fitted: Fitted, scene, segment: str) -> np.ndarray:
        return covariances_reduced(fitted, scene, segment)


class GDGenMethod(ReducedOrderMethod):
    """GDGen: eigenmodes + anisotropic E fitted to the observed window, reduced Newton simulation."""

    name = "gdgen"

    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted:
        """Fit (eigenmodes, material, calibration); with a joint found and ``joint_selection``,
        also the fit without joint anchors, keeping the lower calibrated observed-window loss,
        unless the joint is clear-cut (:meth:`rigid_turn_residual` below ``joint_rigid_tol``)."""
        t0 = time.perf_counter()
        fitted = super().fit(scene, config, seed)
        cfg = ReducedMethodConfig.from_dict(config)
        if not (cfg.joint_selection and cfg.calibrate and fitted.payload["model"].joint_anchors is not None):
            return fitted
        rho = self.rigid_turn_residual(scene, cfg)
        joint = fitted.payload["fit"].info.get("joint")
        if rho < cfg.joint_rigid_tol:
            fitted.info["joint_selection"] = {"joint": joint, "rigid_turn_residual": rho,
                                              "loss_with_anchors": float(fitted.info["calibration_loss"]),
                                              "loss_without": None, "kept": "anchors",
                                              "why": f"clear-cut joint (rigid-turn residual {rho:.3g} < "
                                                     f"{cfg.joint_rigid_tol:g}): no fit without anchors"}
            return fitted
        plain_cfg = dict(config or {})
        plain_cfg["fit"] = dict(plain_cfg.get("fit", {}), joint_anchors=False)
        plain = super().fit(scene, plain_cfg, seed)
        la, lp = float(fitted.info["calibration_loss"]), float(plain.info["calibration_loss"])
        keep = fitted if not lp < la else plain
        keep.info["joint_selection"] = {"joint": joint, "rigid_turn_residual": rho,
                                        "loss_with_anchors": la, "loss_without": lp,
                                        "kept": "anchors" if keep is fitted else "no anchors",
                                        "why": "the lower calibrated observed-window loss"}
        if keep is plain:
            keep.info["skipped"] = list(keep.info.get("skipped", [])) + [
                f"no joint anchors (the fit without them calibrates better: {lp:.4g} < {la:.4g})"]
        keep.info["total_fit_time_s"] = time.perf_counter() - t0
        return keep

    @staticmethod
    def rigid_turn_residual(scene, cfg: ReducedMethodConfig) -> float:
        """The observed motion's rigid-turn residual about the joint the fit detects
        (:func:`gdgen.fit.joint_rigidity.rigid_turn_residual`; inf without a tracked
        observation or a joint)."""
        from gdgen.fit.anchors import detect_joint
        from gdgen.fit.config import FitConfig
        from gdgen.fit.joint_rigidity import rigid_turn_residual

        obs = scene.observed
        if obs is None or not obs.tracked:
            return math.inf
        fit_cfg = FitConfig.coerce(dict(cfg.fit, preset=cfg.preset))
        joint, _ = detect_joint(scene.rest_points, obs.points, scene.fixed, scene.bbox_diag, fit_cfg.anchor_still,
                                fit_cfg.joint_detection)
        return math.inf if joint is None else rigid_turn_residual(scene.rest_points, obs.points, scene.fixed, joint)

    def eigenmodes(self, scene, cfg: ReducedMethodConfig, seed: int):
        from gdgen.fit import fit_gdgen

        res = fit_gdgen(scene, dict(cfg.fit, preset=cfg.preset), seed=seed, progress=cfg.progress)
        model = res.reduced_model()
        info = {"kinematic_fit": dict(res.kinematic_fit), "skipped": list(res.info.get("skipped", [])),
                "E_median_Pa": [float(v) for v in np.median(model.E, 0)]}
        return res, model, info

    @staticmethod
    def budget_sweep():
        return [("J4-steps600", {"fit": {"n_handles": 4, "steps_stage1": 400, "steps_stage2": 200}}),
                ("J8-steps900", {"fit": {"steps_stage1": 600, "steps_stage2": 300}}),
                ("J8-default", {}), ("J16-default", {"fit": {"n_handles": 16}})]
