"""Simplicits baseline (Modi et al. 2024) in this codebase.

What the original does: trains a neural skinning-weight field w(x) from geometry alone by
minimising the (stable Neo-Hookean) elastic energy of random handle transforms plus an
orthogonality loss, with one user-given constant isotropic Young's modulus; it then
simulates with 12 DOFs per handle (affine), implicit Euler + Newton over cubature points.

What we changed, and why:
- weights: :func:`gdgen.fit.fit_eigenmodes_geometry_only` (the shared geometry-only trainer:
  random affine perturbations, the paper's Neo-Hookean energy, ortho loss), so the only
  differences from GDGen are the observation-driven eigenmodes and the anisotropic field;
- simulation: the shared reduced solver :class:`gdgen.sim.ReducedSolver` (same integrator,
  contact, damping, fixed points), isotropic constant E, no anisotropic term;
- material: the original takes E from the user; here its single global stiffness (and the
  strain-rate damping) are calibrated on the observed window exactly as GDGen's scalars are
  (:mod:`gdgen.sim.calibrate`), so the comparison is fair on 3D point supervision.
"""
from __future__ import annotations

import numpy as np

from gdgen.method import ReducedMethodConfig, ReducedOrderMethod


class SimplicitsMethod(ReducedOrderMethod):
    """Geometry-only eigenmodes, one isotropic E, shared reduced solver (see module doc)."""

    name = "simplicits"

    def eigenmodes(self, scene, cfg: ReducedMethodConfig, seed: int):
        from gdgen.fit import fit_eigenmodes_geometry_only

        fit_over = dict(cfg.fit, preset=cfg.preset)
        fit_over.setdefault("isotropic", True)
        res = fit_eigenmodes_geometry_only(scene, fit_over, seed=seed, progress=cfg.progress)
        model = res.reduced_model()
        E = np.asarray(model.E, float).copy()
        E[:, 1:] = 0.0  # isotropic only
        model.E = E
        info = {"skipped": list(res.info.get("skipped", [])) + ["no anisotropic stiffness (isotropic constant E)"]}
        return res, model, info

    @staticmethod
    def budget_sweep():
        return [("J4-steps300", {"fit": {"n_handles": 4, "steps_notraj": 300}}),
                ("J8-default", {}), ("J16-default", {"fit": {"n_handles": 16}})]


__all__ = ["SimplicitsMethod"]
