"""A fitted model made ready to simulate: the model file, its scene, the calibrated solver.

``gdgen simulate`` (:mod:`gdgen.sim.cli`) and ``gdgen view MODEL`` (:mod:`gdgen.viewer`) both
start here, so a what-if in the viewer runs exactly the solver the command line runs."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Simulation:
    """A fitted model ready to simulate (what ``gdgen simulate`` and ``gdgen view MODEL`` run).

    scene: the scene it was fitted to; fit: the :class:`gdgen.fit.FitResult`; solver: the
    :class:`gdgen.sim.ReducedSolver` with the calibrated stiffness scale and damping; cal: the
    calibration record (``stiffness_scale``, ``damping`` s, ``loss``, ``fallback``...)."""

    scene: object
    fit: object
    solver: object
    cal: dict

    def forces(self, force, mask) -> np.ndarray | None:
        """Per-point forces (N,3) N: the total ``force`` (3,) N split equally over ``mask`` (N,) bool."""
        if force is None:
            return None
        mask = np.asarray(mask, bool)
        if mask.shape != (self.scene.n_points,) or not mask.any():
            raise ValueError(f"force mask: expected a ({self.scene.n_points},) bool mask with at least one point")
        f = np.zeros((self.scene.n_points, 3))
        f[mask] = np.asarray(force, float) / mask.sum()
        return f


def prepare_simulation(model_path, scene_spec=None, *, preset: str = "default", stiffness_scale=None,
                       damping=None, log=print) -> Simulation:
    """Load ``model_path`` and its scene (``scene_spec``, default the model's scene name),
    calibrate the stiffness scale and damping on the scene's observed window unless
    ``stiffness_scale`` is given or there is none, and build the solver."""
    from gdgen.fit import load_model
    from gdgen.method import (ReducedMethodConfig, calibrated_solver_config, solver_and_calib_configs,
                              solver_overrides)
    from gdgen.sim.calibrate import calibrate, make_solver
    from scenes.resolve import load_scene

    res = load_model(model_path)
    scene_name = scene_spec or res.scene_name
    if not scene_name:
        raise ValueError(f"{model_path}: model names no scene; pass --scene NAME_OR_FILE")
    scene = load_scene(scene_name)
    res = load_model(model_path, scene)  # refuses a model of another scene
    model = res.reduced_model()
    if res.material is None:  # geometry-only (Simplicits-like) model: isotropic constant E
        model.E = np.asarray(model.E, float).copy()
    cfg = ReducedMethodConfig.from_dict({"preset": preset})
    solver_cfg, calib_cfg = solver_and_calib_configs(cfg)
    if stiffness_scale is not None:
        cal = {"stiffness_scale": stiffness_scale, "damping": damping or 0.0, "loss": float("nan")}
    elif scene.observed is not None:
        log(f"calibrating stiffness scale and damping on '{scene.name}' observed window ...")
        cal = calibrate(model, scene, solver_cfg, calib_cfg)
        log(f"  s = {cal['stiffness_scale']:.4g}, damping = {cal['damping']:.4g} s, "
            f"loss {cal['loss']:.4g} ({cal['evaluations']} rollouts, {cal['time_s']:.1f} s)")
        if cal.get("fallback"):  # the rollouts need the more robust solver the search fell back to
            log(f"  calibration fallback: {cal['fallback']}; simulating with {solver_overrides(cal)}")
    else:
        cal = {"stiffness_scale": 1.0, "damping": damping or 0.0, "loss": float("nan")}
    if damping is not None:
        cal["damping"] = damping
    solver = make_solver(model, scene, calibrated_solver_config(solver_cfg, cal))
    return Simulation(scene, res, solver, cal)
