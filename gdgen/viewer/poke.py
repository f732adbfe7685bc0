"""What-if simulations of a fitted model: pick a region, push it, let gravity act.

:class:`Poke` holds one :class:`gdgen.sim.prepare.Simulation` (the model, its scene and the
calibrated :class:`gdgen.sim.ReducedSolver`, built once) and runs
:meth:`gdgen.sim.ReducedSolver.simulate` from the rest state for each request: the same solver
``gdgen simulate`` runs, so a what-if answers what the command line would. A region is the
sample points within a radius of a chosen point, or one part id where the scene has parts; the
total force (N) is split equally over it (:meth:`~gdgen.sim.prepare.Simulation.forces`).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np


@dataclass
class WhatIf:
    """One what-if result.

    points (T,N,3) m (frame 0 = rest); vertices (T,V,3) m mesh vertices or None; mask (N,)
    bool the pushed points; force (3,) N total; gravity (3,) m/s^2; seconds: wall time of the
    rollout plus the mesh vertices and splats; newton: the rollout's Newton statistics;
    diverged: None or why the rollout stopped early (the frames before are kept); covariances:
    (T,N,3,3) m^2 splat covariances F Sigma F^T (the model's deformation gradient at the splat
    centres, as ``gdgen simulate`` writes them) or None for a scene without splats."""

    points: np.ndarray
    vertices: np.ndarray | None
    mask: np.ndarray
    force: np.ndarray
    gravity: np.ndarray
    seconds: float
    newton: dict
    diverged: str | None = None
    covariances: np.ndarray | None = None


class Poke:
    """What-ifs on one prepared simulation (thread safe: one rollout at a time)."""

    def __init__(self, sim):
        from gdgen.sim.outputs import mesh_vertex_basis

        self.sim = sim
        self.scene = sim.scene
        self.rest = np.asarray(sim.solver.X, float)
        self._lock = threading.Lock()
        mesh = self.scene.mesh
        self._basis = None if mesh is None else mesh_vertex_basis(sim.fit, mesh.vertices, sim.solver.system.enrichment)

    @property
    def faces(self) -> np.ndarray | None:
        return None if self.scene.mesh is None else np.asarray(self.scene.mesh.faces, np.int64)

    @property
    def parts(self) -> list[int]:
        """The scene's part ids (empty where it has none)."""
        return [] if self.scene.part is None else sorted(set(np.asarray(self.scene.part).astype(int).tolist()))

    def region(self, centre: int, radius: float) -> np.ndarray:
        """(N,) bool: the sample points within ``radius`` m of sample point ``centre``."""
        n = len(self.rest)
        if not 0 <= int(centre) < n:
            raise ValueError(f"region: point index {centre} outside 0..{n - 1}")
        return np.linalg.norm(self.rest - self.rest[int(centre)], axis=1) <= max(float(radius), 0.0)

    def part_region(self, part: int) -> np.ndarray:
        """(N,) bool: the sample points with part id ``part``."""
        if self.scene.part is None:
            raise ValueError(f"region: scene '{self.scene.name}' has no part ids")
        mask = np.asarray(self.scene.part).astype(int) == int(part)
        if not mask.any():
            raise ValueError(f"region: no point has part id {part} (ids: {self.parts})")
        return mask

    def simulate(self, mask: np.ndarray, force, gravity, n_frames: int = 60) -> WhatIf:
        """``n_frames`` frames from rest under ``gravity`` (3,) m/s^2 and the total ``force``
        (3,) N on ``mask``; a diverged rollout returns the frames before it with the reason."""
        force = np.asarray(force, float).reshape(3)
        gravity = np.asarray(gravity, float).reshape(3)
        if not (np.isfinite(force).all() and np.isfinite(gravity).all()):
            raise ValueError("what-if: force and gravity must be finite")
        if int(n_frames) < 2:
            raise ValueError(f"what-if: frames: expected at least 2, got {n_frames}")
        from gdgen.sim.outputs import deformation_gradients, mesh_vertex_frames

        mask = np.asarray(mask, bool)
        forces = self.sim.forces(force, mask) if np.any(force != 0) else None
        solver = self.sim.solver
        with self._lock:
            t0 = time.perf_counter()
            res = solver.simulate(int(n_frames), solver.control(gravity, forces), raise_diverged=False)
            verts = None
            if self._basis is not None and len(res.Z):
                verts = mesh_vertex_frames(self.sim.fit, self.scene.mesh.vertices, res.Z, basis=self._basis)
            cov = None
            g = self.scene.gaussians
            if g is not None and len(g.centres) == len(self.rest) and len(res.Z):
                m = solver.model  # the sample points are the splat centres (same order)
                F = deformation_gradients(res.Z, m.rest_points, m.w, m.grad_w, solver.system.enrichment)
                cov = F @ np.asarray(g.covariances, float)[None] @ np.swapaxes(F, -1, -2)
            seconds = time.perf_counter() - t0
        pts = res.points if len(res.points) else self.rest[None]
        return WhatIf(np.asarray(pts, float), verts, mask, force, gravity, seconds, res.stats.summary(),
                      res.diverged, cov)
