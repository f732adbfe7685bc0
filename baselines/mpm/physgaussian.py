"""PhysGaussian baseline (Xie et al., CVPR 2024) on our MLS-MPM.

What the original does: treats 3D Gaussian splats as MPM particles (splat centres =
particles, volume from a particle-filling step), simulates them with MLS-MPM under a
*user-specified* homogeneous material (E, nu, density; fixed-corotated elasticity for
elastic objects) and deforms each kernel's covariance with the particle's deformation
gradient, Sigma' = F Sigma F^T, for rendering.

What we changed for 3D point supervision, and why:

- particles are the scene's sample points (splat centres for GS scenes, points for PC /
  resampled mesh scenes) with the scene's per-point volume and mass (``density`` in the
  config overrides the mass with density * volume); no interior filling, because every
  method here is scored on the same sample points;
- the material is predefined in the config (``E``, ``nu``, ``density``) and **never fitted**:
  ``fit`` only builds the grid / model (that is what this baseline is: physics with a guessed
  material);
- outputs are point positions on the sample points; for GS scenes the covariance update is
  returned by :meth:`PhysGaussianMethod.covariances` (no rendering loss, no rasteriser);
- ``future`` starts from the last observed frames (positions, finite-difference velocity,
  least-squares deformation gradient, see :mod:`baselines.mpm.common`), because the original
  only ever simulates from rest.
"""
from __future__ import annotations

import time

import numpy as np

from baselines.mpm.common import model_for_scene, rollout_segment
from baselines.mpm.config import PhysGaussianConfig, config_dict, resolve_config
from gdcore.methods import Fitted, NotApplicable, check_rollout


def model_info(model) -> dict:
    return {"grid_shape": list(model.shape), "dx_m": model.dx, "grid_origin_m": [float(o) for o in model.origin],
            "n_particles": model.n_particles, "floor_z": model.floor_z, "constitutive_model": model.model,
            "n_fixed": int(model.fixed.sum())}


def skipped_work(scene, extra=()) -> list[str]:
    sk = list(extra)
    if scene.floor is None:
        sk.append("no floor contact (scene has no floor)")
    if not scene.fixed.any():
        sk.append("no fixed-particle boundary (scene has no fixed points)")
    if scene.representation != "gaussians" or scene.gaussians is None:
        sk.append("no covariance update (input is not splats)")
    return sk


class MPMMethodBase:
    """Shared rollout/covariance wrappers of the MPM baselines (PhysGaussian, DiffMPM): they
    differ only in how ``fit`` chooses the material."""

    def rollout(self, fitted: Fitted, scene, segment: str) -> np.ndarray:
        return rollout_fitted(fitted, scene, segment)

    def covariances(self, fitted: Fitted, scene, segment: str) -> np.ndarray:
        """Deformed splat covariances Sigma'_t = F_t Sigma F_t^T (T,G,3,3) m^2 of a GS scene."""
        return covariances_fitted(self, fitted, scene, segment)


class PhysGaussianMethod(MPMMethodBase):
    """MLS-MPM with a predefined homogeneous material (see module docstring)."""

    name = "physgaussian"

    def fit(self, scene, config: dict | None = None, seed: int = 0) -> Fitted:
        """No fitting: builds the MPM model (grid fitted to the scene) for the given material."""
        cfg = resolve_config(PhysGaussianConfig, config)
        t0 = time.perf_counter()
        model = model_for_scene(scene, cfg.mpm, cfg.density)
        info = {
            "E_Pa": cfg.E, "nu": cfg.nu, "density": cfg.density if cfg.density is not None else "scene mass",
            "material": "predefined (not fitted)", **model_info(model),
            "setup_time_s": time.perf_counter() - t0,
            "skipped": skipped_work(scene, ["no material fitting (PhysGaussian uses a predefined material)"]),
            "config": config_dict(cfg),
        }
        payload = {"cfg": cfg, "model": model, "E": cfg.E, "nu": cfg.nu, "fingerprint": scene.fingerprint(), "F": {}}
        return Fitted(self.name, payload, info)

    @staticmethod
    def budget_sweep():
        return [(f"grid{n}", {"mpm": {"n_grid": n}}) for n in (24, 32, 40, 48)]


def rollout_fitted(fitted: Fitted, scene, segment: str) -> np.ndarray:
    p = fitted.payload
    if p["fingerprint"] != scene.fingerprint():
        raise ValueError("this fitted MPM model belongs to another scene (fingerprint mismatch)")
    cfg = p["cfg"]
    gs = scene.representation == "gaussians" and scene.gaussians is not None
    X, Fs, st = rollout_segment(p["model"], cfg.mpm, p["E"], p["nu"], scene, segment, cfg.future_start,
                                cfg.neighbours, record_F=gs)
    if gs:
        p["F"][segment] = Fs  # kept for covariances(); (T,N,3,3)
    fitted.info.setdefault("rollouts", {})[segment] = {"substeps": st["substeps"],
                                                        "max_substeps_per_frame": st["max_per_frame"],
                                                        "frames_over_cfl": st["frames_over_cfl"],
                                                        "start": st["start"]}
    return check_rollout(X, scene, segment)


def covariances_fitted(method, fitted: Fitted, scene, segment: str) -> np.ndarray:
    if scene.representation != "gaussians" or scene.gaussians is None:
        raise NotApplicable("no covariance update (input is not splats)")
    if segment not in fitted.payload["F"]:
        method.rollout(fitted, scene, segment)
    F = fitted.payload["F"][segment]
    S = np.asarray(scene.gaussians.covariances, float)
    return np.einsum("tnij,njk,tnlk->tnil", F, S, F)
