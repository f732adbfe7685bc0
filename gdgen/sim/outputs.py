"""Writing simulation results: sample points (observation HDF5 + .npy), mesh vertices, 3DGS
PLY sequences (Sigma' = F Sigma F^T) and an Open3D snapshot.

Every file is written atomically (:func:`gdcore.io.atomic_path`)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from gdgen.sim.reduced_solver import ReducedSolver
from gdgen.sim.system import gradient_basis, point_basis


def _save_npy(path: Path, arr: np.ndarray) -> None:
    from gdcore.io import atomic_path

    tmp, commit = atomic_path(str(path))
    with open(tmp, "wb") as f:
        np.save(f, arr)
    commit()


def deformation_gradients(Zs: np.ndarray, points: np.ndarray, w: np.ndarray, grad_w: np.ndarray,
                          enrichment=None) -> np.ndarray:
    """F (T,M,3,3) at ``points`` (M,3) m with the model's weights w (M,J+1) and grad_w (M,J+1,3)
    1/m, for DOFs Zs (T,3,K); ``enrichment``: the solver system's
    :class:`gdgen.sim.system.PinEnrichment` when it has one (``SolverConfig.pin_enrich``)."""
    G = gradient_basis(points, w, grad_w)                 # (M,K,3)
    if enrichment is not None:
        G = np.concatenate([G, enrichment.gradient_columns(points, point_basis(points, w), G)], 1)
    if Zs.shape[-1] != G.shape[1]:
        raise ValueError(f"deformation_gradients: Zs has {Zs.shape[-1]} DOFs per axis but the weights give "
                         f"{G.shape[1]} (a solver with SolverConfig.pin_enrich adds columns: pass its "
                         f"system's enrichment)")
    return np.eye(3)[None, None] + np.einsum("tap,mpb->tmab", Zs, G)


def mesh_vertex_basis(fit, vertices: np.ndarray, enrichment=None) -> np.ndarray:
    """h (V,K): the fitted model's weights (``fit`` a :class:`gdgen.fit.FitResult`,
    :meth:`~gdgen.fit.FitResult.model_weights`) at the rest mesh vertices (V,3) m, in the DOF layout of :func:`gdgen.sim.system.point_basis`, plus the
    columns of the solver system's ``enrichment`` (``SolverConfig.pin_enrich``) when it has one."""
    V = np.asarray(vertices, float)
    w, _ = fit.model_weights(V)
    hb = point_basis(V, w)
    if enrichment is not None:
        hb = np.concatenate([hb, enrichment.point_columns(V, hb)], 1)
    return hb


def mesh_vertex_frames(fit, vertices: np.ndarray, Zs: np.ndarray, basis: np.ndarray | None = None,
                       enrichment=None) -> np.ndarray:
    """Mesh vertices (T,V,3) m for DOFs Zs (T,3,K), x' = x + sum_p h_p(x) Z_p; ``basis``: a
    precomputed :func:`mesh_vertex_basis` (the fit's eigenmodes are evaluated otherwise)."""
    V = np.asarray(vertices, float)
    hv = mesh_vertex_basis(fit, V, enrichment) if basis is None else basis
    return V[None] + np.einsum("np,tap->tna", hv, Zs)


def write_outputs(out_dir, scene, solver: ReducedSolver, Zs: np.ndarray, *, fit=None, gravity=None,
                  forces=None, label: str = "simulated", snapshot: bool = True) -> dict:
    """Write everything a rollout produces under ``out_dir``; returns {kind: path or message}.

    Zs (T,3,K) DOFs from :meth:`ReducedSolver.rollout` (frame 0 = start state). ``fit``: a
    :class:`gdgen.fit.FitResult` (eigenmodes at mesh vertices / splat centres) or None (then
    the model's weights at the sample points are used where those coincide)."""
    from scenes.observation import write_observation
    from scenes.scene import Segment

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict = {}
    pts = solver.frames_to_points(Zs)
    _save_npy(out / "points.npy", pts.astype(np.float32))
    written["points"] = str(out / "points.npy")
    g = np.asarray(scene.gravity if gravity is None else gravity, float)
    seg = Segment(time=np.arange(len(pts)) * scene.dt, gravity=g, points=pts,
                  description=f"{label} by gdgen simulate")
    sc = dataclasses.replace(scene, observed=seg, future=None, novel=None)
    if sc.mesh is not None:
        sc = dataclasses.replace(sc, mesh=dataclasses.replace(sc.mesh, observed_vertices=None))
    write_observation(str(out / "prediction.h5"), sc)
    written["observation"] = str(out / "prediction.h5")
    if scene.mesh is not None:
        if fit is not None:
            verts = mesh_vertex_frames(fit, scene.mesh.vertices, Zs, enrichment=solver.system.enrichment)
            _save_npy(out / "mesh_vertices.npy", verts.astype(np.float32))
            _save_npy(out / "mesh_faces.npy", np.asarray(scene.mesh.faces, np.int64))
            written["mesh"] = str(out / "mesh_vertices.npy")
        else:
            written["mesh"] = "skipped: no eigenmode field to evaluate at the mesh vertices"
    if scene.gaussians is not None:
        try:
            from scenes.gaussians import write_gs_ply_sequence
        except ImportError:
            written["gaussians"] = "skipped: scenes.gaussians.write_gs_ply_sequence is not available"
        else:
            # the sample points are the splat centres (same order): F from the model's weights
            m = solver.model
            F = deformation_gradients(Zs, m.rest_points, m.w, m.grad_w, solver.system.enrichment)
            paths = write_gs_ply_sequence(out / "splats", scene.gaussians, pts, F)
            written["gaussians"] = f"{len(paths)} PLYs in {out / 'splats'}"
    if snapshot:
        try:
            from gdcore.snapshots import snapshot_grid

            ids = np.unique(np.linspace(0, len(pts) - 1, min(6, len(pts))).astype(int))
            snapshot_grid({label: [pts[i] for i in ids]}, out / "snapshot.png", frame_ids=list(ids))
            written["snapshot"] = str(out / "snapshot.png")
        except Exception as exc:  # headless rendering unavailable: say so, keep the data
            written["snapshot"] = f"skipped: {type(exc).__name__}: {exc}"
    return written
