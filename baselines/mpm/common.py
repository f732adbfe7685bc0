"""Scene -> MPM glue shared by the PhysGaussian and DiffMPM baselines.

Segment semantics follow :mod:`gdcore.methods`. For ``future`` the start state is taken from
the tracked observation (``future_start="observed"``): positions = last observed frame,
velocity = second-order backward difference (3 x_T - 4 x_{T-1} + x_{T-2}) / (2 dt), and the
deformation gradient F (and APIC C = velocity gradient) from a weighted least-squares fit
over each point's k rest neighbours,

    F_p = argmin_F sum_j w_j |(x_j - x_p) - F (X_j - X_p)|^2  (Tikhonov-regularised towards
    the identity in directions the neighbourhood does not span, e.g. along a rope),

i.e. the same MLS estimate MPM uses for its own affine field. With untracked observations
(no correspondence) or ``future_start="simulated"`` the solver continues its own observed
rollout instead (its own F, v, C at the last observed frame).
"""
from __future__ import annotations

import numpy as np

from baselines.mpm.config import MPMConfig
from baselines.mpm.mls_mpm import MPMControl, MPMModel, MPMSolver, build_model, run_frames
from gdcore.geometry import knn
from gdcore.methods import NotApplicable


def scene_mass(scene, density: float | None) -> np.ndarray:
    """Per-point mass (N,) kg: the scene's, or density * scene.volume when a density is set."""
    if density is None:
        return np.asarray(scene.mass, float)
    if not density > 0:
        raise ValueError(f"density must be > 0 kg/m^3, got {density}")
    return float(density) * np.asarray(scene.volume, float)


def observed_extent_points(scene) -> np.ndarray | None:
    """All observed positions (M,3) m (tracked or not) used to size the grid, or None."""
    obs = scene.observed
    if obs is None:
        return None
    if obs.tracked:
        return np.asarray(obs.points, float).reshape(-1, 3)
    return np.concatenate([np.asarray(f, float).reshape(-1, 3) for f in obs.frames])


def model_for_scene(scene, cfg: MPMConfig, density: float | None) -> MPMModel:
    """Grid auto-fitted to rest + observed frames (+ margin, + floor); scene's volume/fixed mask."""
    if scene.n_points < 1:
        raise NotApplicable("scene has no sample points")
    if not (np.asarray(scene.volume) > 0).all():
        raise NotApplicable("MPM needs a positive volume for every point")
    return build_model(scene.rest_points, scene_mass(scene, density), scene.volume, scene.fixed, cfg,
                       floor=scene.floor, extra_points=observed_extent_points(scene))


def _lsq_gradient(X: np.ndarray, Y: np.ndarray, k: int, reg: float = 1e-6) -> np.ndarray:
    """Per-point least-squares gradient G_p (N,3,3) with (Y_j - Y_p) ~ G_p (X_j - X_p) over k neighbours.

    Weights w_j = 1 / (|X_j - X_p|^2 + h^2); regularisation reg * mean|dX|^2 * I added to both
    normal matrices, which pulls unconstrained directions to the identity (for Y = x) and
    is negligible where the neighbourhood spans 3D.
    """
    N = len(X)
    k = int(min(max(k, 4), N))
    idx = knn(X, X, k)[1]  # column 0: the point itself (dX = dY = 0, no contribution)
    dX = X[idx] - X[:, None]  # (N,k,3)
    dY = Y[idx] - Y[:, None]
    r2 = (dX**2).sum(-1)
    h2 = np.median(r2[:, 1:]) if k > 1 else 1.0
    w = 1.0 / (r2 + h2)
    A = np.einsum("nk,nki,nkj->nij", w, dY, dX)
    B = np.einsum("nk,nki,nkj->nij", w, dX, dX)
    lam = reg * np.einsum("nii->n", B)[:, None, None] / 3.0 + 1e-300
    return A, B, lam


def estimate_deformation(rest: np.ndarray, x: np.ndarray, k: int, max_stretch: float = 1.5) -> np.ndarray:
    """F (N,3,3) from rest (N,3) -> current (N,3) positions (see module docstring), with the
    principal stretches clamped to [1/max_stretch, max_stretch]."""
    A, B, lam = _lsq_gradient(rest, x, k)
    eye = np.eye(3)[None]
    F = np.linalg.solve((B + lam * eye).transpose(0, 2, 1), (A + lam * eye).transpose(0, 2, 1)).transpose(0, 2, 1)
    # Neighbourhoods that straddle a hinge or two separate bodies give spurious stretch (seen
    # on cabinet: det F up to 15), and an (almost) inverted estimate would start MPM with an
    # exploding stress. Keep each estimate's rotation and clamp its principal stretches to
    # [1/max_stretch, max_stretch]; inverted estimates keep only the rotation.
    U, S, Vt = np.linalg.svd(F)
    flip = np.linalg.det(U @ Vt) < 0
    U[flip, :, -1] *= -1
    S[flip, -1] *= -1
    S = np.clip(S, 1.0 / max_stretch, max_stretch)
    S[np.linalg.det(F) < 0.05] = 1.0
    return np.einsum("nij,nj,njk->nik", U, S, Vt)


def estimate_velocity_gradient(x: np.ndarray, v: np.ndarray, k: int) -> np.ndarray:
    """APIC C ~ grad v (N,3,3) 1/s from positions (N,3) and velocities (N,3)."""
    A, B, lam = _lsq_gradient(x, v, k)
    return np.linalg.solve((B + lam * np.eye(3)[None]).transpose(0, 2, 1), A.transpose(0, 2, 1)).transpose(0, 2, 1)


def future_start_state(scene, k: int) -> dict:
    """Start state {'x','v','C','F'} at observed.time[-1] estimated from the tracked observation."""
    obs = scene.observed
    P = np.asarray(obs.points, float)
    t = np.asarray(obs.time, float)
    if len(P) >= 3:
        dt = t[-1] - t[-2]
        v = (3 * P[-1] - 4 * P[-2] + P[-3]) / (2 * dt)
    elif len(P) == 2:
        v = (P[-1] - P[-2]) / (t[-1] - t[-2])
    else:
        v = np.zeros_like(P[-1])
    v[scene.fixed] = 0.0
    x = P[-1].copy()
    return {"x": x, "v": v, "F": estimate_deformation(scene.rest_points, x, k),
            "C": estimate_velocity_gradient(x, v, k)}


def rollout_segment(model: MPMModel, cfg: MPMConfig, E: float, nu: float, scene, segment: str,
                    future_start: str = "observed", k: int = 12, record_F: bool = False,
                    progress: bool = False):
    """Physics rollout of one segment: (positions (T,N,3) m, F (T,N,3,3) or None, stats dict)."""
    seg = scene.segment(segment)
    if seg is None:
        raise NotApplicable(f"scene has no '{segment}' segment")
    N = scene.n_points
    solver = MPMSolver(model, n_slots=2)
    control = MPMControl(np.asarray(seg.gravity, float), seg.external_force(N))
    times = np.asarray(seg.time, float)
    if segment in ("observed", "novel"):
        state0 = {"x": scene.rest_points}
        X, Fs, st = run_frames(solver, state0, times, times[0], control, E, nu, cfg, record_F, progress)
        st["start"] = "rest"
        return X, Fs, st
    obs = scene.observed
    if obs is None:
        raise NotApplicable("future needs the observed segment to start from")
    t0 = float(obs.time[-1])
    if future_start == "observed" and obs.tracked:
        state0 = future_start_state(scene, k)
        how = "last observed frames (x, finite-difference v, least-squares F and C)"
    else:
        ctl_obs = MPMControl(np.asarray(obs.gravity, float), obs.external_force(N))
        ot = np.asarray(obs.time, float)
        run_frames(solver, {"x": scene.rest_points}, ot, ot[0], ctl_obs, E, nu, cfg, False, progress)
        state0 = solver.get_state(_last_slot(solver))
        solver = MPMSolver(model, n_slots=2)
        how = "own observed rollout continued (F, v, C of the simulation)"
    X, Fs, st = run_frames(solver, state0, times, t0, control, E, nu, cfg, record_F, progress)
    st["start"] = how
    return X, Fs, st


def _last_slot(solver: MPMSolver) -> int:
    return solver.last_slot
