"""Hand-made ReducedModels and self-consistent synthetic scenes (tests, benchmarks).

All positions in m, moduli in Pa, densities in kg/m^3.
"""
from __future__ import annotations

import numpy as np

from gdgen.reduced_model import ReducedModel
from gdgen.sim.system import dirichlet_gate


def lattice_box(extents, n_per_axis, centre=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, float]:
    """Regular lattice of points (N,3) filling a box; returns (points, spacing^3 volume)."""
    ext = np.asarray(extents, float)
    n = np.asarray(n_per_axis if np.ndim(n_per_axis) else [n_per_axis] * 3, int)
    h = ext / n
    axes = [(np.arange(k) + 0.5) * hk - e / 2 for k, hk, e in zip(n, h, ext)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3) + np.asarray(centre, float)
    return g, float(np.prod(h))


def rbf_weights(points: np.ndarray, centres: np.ndarray, radius: float):
    """Gaussian RBF weights w (N,J+1) with the constant column 0 and their exact gradient
    grad_w (N,J+1,3): w_j = exp(-|x - c_j|^2 / (2 r^2))."""
    d = points[:, None, :] - centres[None]                       # (N,J,3)
    w = np.exp(-np.sum(d**2, -1) / (2 * radius**2))              # (N,J)
    gw = -d / radius**2 * w[..., None]
    n = len(points)
    return (np.concatenate([np.ones((n, 1)), w], 1),
            np.concatenate([np.zeros((n, 1, 3)), gw], 1))


def model_from_weights(points, w, grad_w, point_volume, density=1000.0, E=(1e5, 0, 0, 0), nu=0.3, axes=None):
    n = len(points)
    E = np.asarray(E, float)
    E = np.tile(E, (n, 1)) if E.ndim == 1 else E
    vol = np.full(n, float(point_volume))
    return ReducedModel(rest_points=np.asarray(points, float), w=np.asarray(w, float), grad_w=np.asarray(grad_w, float),
                        volume=vol, mass=density * vol, E=E, nu=nu, axes=np.eye(3) if axes is None else axes)


def smooth_model(points, point_volume, n_handles=8, seed=0, E=(1e5, 0, 0, 0), density=1000.0, nu=0.3):
    """J Gaussian RBF handles at farthest-point-sampled centres, radius ~ spacing of centres."""
    rng = np.random.default_rng(seed)
    idx = [int(rng.integers(len(points)))]
    d = np.linalg.norm(points - points[idx[0]], axis=1)
    for _ in range(n_handles - 1):
        idx.append(int(np.argmax(d)))
        d = np.minimum(d, np.linalg.norm(points - points[idx[-1]], axis=1))
    centres = points[idx]
    diag = float(np.linalg.norm(points.max(0) - points.min(0)))
    radius = diag / max(2.0, n_handles ** (1 / 3) * 1.5)
    w, gw = rbf_weights(points, centres, radius)
    return model_from_weights(points, w, gw, point_volume, density, E, nu)


def gate_weights(points, w, grad_w, fixed, ramp):
    """Weights built knowing a Dirichlet boundary: w_j -> g w_j for j >= 1 (the constant column
    0 is kept), g(x) = S(d(x) / ramp), d the distance to the nearest ``fixed`` point, S(t) =
    3t^2 - 2t^3 (1 for t >= 1); returns (w, grad_w) with grad (g w_j) = g grad w_j + w_j grad g.
    Every gated column vanishes on the fixed points, so pinning them removes only the constant
    handle's 4 directions per axis. points (N,3) m, w (N,J+1), grad_w (N,J+1,3) 1/m, fixed (N,)
    bool, ramp (m) > 0."""
    P = np.asarray(points, float)
    gt, dg = dirichlet_gate(P, P[np.asarray(fixed, bool)], ramp)
    wg = np.array(w, float)
    gw = np.array(grad_w, float)
    gw[:, 1:] = gt[:, None, None] * gw[:, 1:] + wg[:, 1:, None] * dg[:, None, :]
    wg[:, 1:] *= gt[:, None]
    return wg, gw


def two_cube_model(n_per_axis=8, size=0.1, E_iso=1e3, E_aniso=(1e3, 1e3, 1e7), joint=0.4, nu=0.3,
                   E_bottom=1e7, density=1000.0):
    """The appendix two-cube experiment: a bottom cube [-s,0]^3 and a top cube [0,s]^3 that
    touch at one corner (the origin), s = ``size`` m.

    Handle 1 drives the top cube: w_1 = 0 on the bottom cube and, on the top cube, the C1
    smoothstep S(r / rho) of the distance r to the corner (S(t) = 3t^2 - 2t^3, 1 for t >= 1),
    rho = ``joint`` * s: the points within rho of the corner form the joint. Handle 0 is the
    constant handle. E per point (Pa): the top cube gets (E_iso, E_aniso_x, _y, _z) -- by
    default soft in x-y, stiff along z --, the bottom cube E_bottom everywhere.
    Returns (model, fixed mask = the bottom cube)."""
    bot, v = lattice_box([size] * 3, n_per_axis, centre=(-size / 2, -size / 2, -size / 2))
    top, _ = lattice_box([size] * 3, n_per_axis, centre=(size / 2, size / 2, size / 2))
    X = np.concatenate([bot, top])
    is_top = X[:, 2] > 0
    rho = joint * size
    r = np.linalg.norm(X, axis=1)
    t = np.clip(r / rho, 0.0, 1.0)
    S = 3 * t**2 - 2 * t**3
    dS = np.where(t < 1.0, (6 * t - 6 * t**2) / rho, 0.0)
    w1 = np.where(is_top, S, 0.0)
    gw1 = np.where(is_top[:, None], dS[:, None] * X / np.maximum(r, 1e-12)[:, None], 0.0)
    w = np.stack([np.ones(len(X)), w1], 1)
    gw = np.stack([np.zeros_like(X), gw1], 1)
    E = np.where(is_top[:, None], np.r_[E_iso, E_aniso][None], np.full(4, float(E_bottom))[None])
    model = model_from_weights(X, w, gw, v, density, E, nu)
    return model, ~is_top


def synthetic_scene(model: ReducedModel, fixed=None, *, name="synthetic", dt=1 / 30, n_obs=20, n_future=10,
                    n_novel=15, gravity=(0.0, 0.0, -9.81), novel_gravity=(0.0, 0.0, -9.81), novel_force=(0.0, 0.0, 0.0),
                    force_mask=None, floor=None, damping=0.0, n_cubature=10**9):
    """A tracked Scene whose observed/future/novel segments are simulated by the reduced
    solver itself from ``model`` (ground truth for calibration and method smoke tests).

    observed: n_obs frames from rest (frame 0 = rest) under ``gravity``; future: the next
    n_future frames of the same run; novel: n_novel frames from rest under ``novel_gravity``
    and ``novel_force`` (N, split over ``force_mask``)."""
    from scenes.scene import Segment, make_scene
    from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig

    n = len(model.rest_points)
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    solver = ReducedSolver(model, dt, fixed=fixed, floor=floor,
                           config=SolverConfig(n_cubature=n_cubature, damping=damping))
    g = np.asarray(gravity, float)
    Zs, _ = solver.rollout(n_obs + n_future, g)
    x = solver.frames_to_points(Zs)
    t = np.arange(n_obs + n_future) * dt
    obs = Segment(time=t[:n_obs], gravity=g, points=x[:n_obs])
    fut = Segment(time=t[n_obs:], gravity=g, points=x[n_obs:])
    mask = np.ones(n, bool) if force_mask is None else np.asarray(force_mask, bool)
    nov_seg = Segment(time=np.arange(n_novel) * dt, gravity=np.asarray(novel_gravity, float), points=None,
                      force=np.asarray(novel_force, float), force_mask=mask)
    Zn, _ = solver.rollout(n_novel, nov_seg.gravity, nov_seg.external_force(n))
    nov_seg.points = solver.frames_to_points(Zn)
    return make_scene(name, "points", model.rest_points, mass=model.mass, volume=model.volume, fixed=fixed,
                      gravity=g, dt=dt, floor=floor, observed=obs, future=fut, novel=nov_seg)
