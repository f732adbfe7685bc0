"""MLS-MPM solver orchestration: static model, particle state buffers, substep driver.

Newton-style split: :class:`MPMModel` is static (grid placement, per-particle mass/volume,
fixed mask, floor), the particle state lives in slots of an :class:`MPMSolver` buffer, and
``solver.step(s_in, s_out, control, dt)`` advances slot ``s_in`` into slot ``s_out``. Forward
rollouts ping-pong two slots; the differentiable rollout of DiffMPM keeps one slot per
substep and runs :meth:`MPMSolver.step_grad` backwards (grid recomputed, as in difftaichi).
Kernels are in :mod:`baselines.mpm.kernels`.

Public API (used directly, without a Scene or fitting; SI units throughout, N particles):

- ``build_model(points (N,3) m, mass (N,) kg, vol (N,) m^3, fixed (N,) bool, MPMConfig,
  floor=None, extra_points=None) -> MPMModel``: grid fitted around the points; ``floor`` is
  any object with ``.z`` (m) and ``.friction`` (e.g. :class:`scenes.scene.Floor`), None for
  none; ``MPMConfig.model`` picks the constitutive model, ``floor_mode`` where the floor acts
  (``contact_stiffness``, ``contact_damping`` its penalty in the default ``"contact"``);
- ``MPMSolver(model, n_slots=2)``: ``set_material(E Pa, nu)``,
  ``set_control(MPMControl(gravity (3,) m/s^2, force (N,3) N or None))``,
  ``set_state(slot, x (N,3) m, v (N,3) m/s = 0, C (N,3,3) 1/s = 0, F (N,3,3) = I)``,
  ``step(s_in, s_out, control=None, dt s)``, ``get_state(slot) -> {'x','v','C','F'}``;
- ``model.wave_speed(E, nu)`` (m/s) and ``model.cfl_substeps(...)`` for a stable dt;
- ``run_frames(solver, state0, frame_times, t0, control, E, nu, cfg)``: rollout sampled at
  frame times with CFL substeps; ``total_energy(model, state, E, nu, gravity)`` (J).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from baselines.mpm import kernels as K
from baselines.mpm.config import MPMConfig
from gdcore.geometry import median_spacing
from gdcore.materials import lame
from gdcore.methods import Diverged
from gdcore.runtime import current_arch, ensure_init


#: Where the floor z = floor_z acts.
#:
#: - ``"contact"`` (default): a penalty force on the particles (:func:`kernels.floor_contact`).
#:   A particle's material reaches half its cell side r_p = vol_p^(1/3) / 2 below its centre;
#:   at depth d = floor_z + r_p - z_p > 0 it gets f_n = max(0, k d - c v_z), k =
#:   ``MPMConfig.contact_stiffness`` m_p / dt^2, c critically damping that spring for
#:   ``contact_damping`` = 1, and Coulomb friction. The force goes through P2G, so the grid and
#:   the deformation gradients see the support. At rest each contact particle carries its
#:   column: k d = n_col m_p g, d = n_col g dt^2 / contact_stiffness (a 10 cm cube of 8^3
#:   particles at dx = 2.5 cm: 0.19 mm, 0.19 % of its size). No grid floor; the particle
#:   projection of ``"particle"`` stays as a guard (no centre ever below the plane).
#: - ``"particle"``: on the material points, after G2P. A particle whose new position is
#:   below the plane is put on it; if it moves into the plane its normal velocity is removed
#:   and its tangential velocity reduced by Coulomb friction, v_t <- v_t max(0, 1 + mu_f v_n /
#:   |v_t|) (v_n < 0 the removed normal velocity). The grid floor condition acts on nodes
#:   :data:`FLOOR_NODE_DEPTH` cells below the plane. That grid support is a soft contact: the
#:   floor node reaches the lowest particles only through the tail of their B-spline stencil,
#:   so the lowest layer is crushed until its stress, times the small weight gradient, carries
#:   the weight (10 cm cube, E = 1e5 Pa: the bottom layer compressed 7 %, the centre of mass
#:   4.8 % of the size low; E-dependent, 0.1 % at 1e6 Pa, 18 % at 1e4 Pa).
#: - ``"grid"``: on grid nodes at or below the plane (the same friction law on node
#:   velocities), as in Taichi's mpm3d boundary. A particle feels the floor through every
#:   node of its quadratic B-spline stencil, which reaches 1.5 cells: bodies rest with their
#:   lowest particles about 1.1-1.25 cells above the plane. Kept to reproduce runs made with it.
FLOOR_MODES = ("contact", "particle", "grid")

#: floor_mode "particle": depth (cells) below the plane of the grid node layer that gets the
#: floor condition. One cell down, a particle on the plane still has a floor node in its
#: stencil (weight 1/8). The particle projection alone cannot hold a body: positions are
#: clamped but the grid velocity below the plane keeps moving down, F does not see the clamp
#: and the layers sink onto the plane (a 10 cm cube ends 5-7 cm high).
FLOOR_NODE_DEPTH = 1.0


@dataclass
class MPMControl:
    """Per-segment control: gravity (3,) m/s^2 and per-particle external force (N,3) N."""

    gravity: np.ndarray
    force: np.ndarray | None = None


@dataclass
class MPMModel:
    """Static description of one MPM problem.

    origin (3,) m: world position of grid node (0,0,0); dx (m) cell size; shape (nx,ny,nz)
    nodes; x_rest (N,3) m; mass (N,) kg; vol (N,) m^3; fixed (N,) bool; floor_z (m) or None
    (no floor code path at all); friction: Coulomb coefficient of the floor; model:
    constitutive model name; bound: slip-wall node layers; grid_fixed (nx,ny,nz) bool:
    nodes held at zero velocity because a fixed particle's stencil covers them;
    floor_mode: where the floor acts (see :data:`FLOOR_MODES`); contact_stiffness,
    contact_damping: the ``"contact"`` floor's spring (x m_p / dt^2) and damping ratio.
    """

    origin: np.ndarray
    dx: float
    shape: tuple
    x_rest: np.ndarray
    mass: np.ndarray
    vol: np.ndarray
    fixed: np.ndarray
    floor_z: float | None = None
    friction: float = 0.5
    model: str = "fixed_corotated"
    bound: int = 3
    grid_fixed: np.ndarray | None = None
    floor_mode: str = "contact"
    contact_stiffness: float = 0.25
    contact_damping: float = 1.0

    def __post_init__(self):
        if self.floor_mode not in FLOOR_MODES:
            raise ValueError(f"MPMModel.floor_mode: expected one of {FLOOR_MODES} (got {self.floor_mode!r})")

    @property
    def n_particles(self) -> int:
        return len(self.x_rest)

    @property
    def rho_min(self) -> float:
        return float(np.min(self.mass / self.vol))

    def interior(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space box particles are clamped to: [origin + dx, origin + (n-2) dx]."""
        n = np.asarray(self.shape, float)
        return self.origin + self.dx, self.origin + (n - 2) * self.dx

    def wave_speed(self, E: float, nu: float) -> float:
        """P-wave speed c_p = sqrt((lam + 2 mu)/rho) (m/s) for the lightest particle density."""
        mu, lam = lame(E, nu)
        return math.sqrt((lam + 2 * mu) / self.rho_min)

    def cfl_substeps(self, E: float, nu: float, v_max: float, frame_dt: float, cfg: MPMConfig) -> int:
        """Substeps per frame the CFL bound dt_sub <= cfl dx / (v_max + c_p) needs (not clipped)."""
        dt_cfl = cfg.cfl * self.dx / (v_max + self.wave_speed(E, nu))
        return max(int(math.ceil(frame_dt / dt_cfl - 1e-9)), cfg.min_substeps, 1)

    def substeps(self, E: float, nu: float, v_max: float, frame_dt: float, cfg: MPMConfig) -> int:
        """CFL substep count per frame, clipped to [min,max]_substeps."""
        return int(min(self.cfl_substeps(E, nu, v_max, frame_dt, cfg), cfg.max_substeps))

    def max_stable_E(self, nu: float, v_max: float, frame_dt: float, cfg: MPMConfig) -> float:
        """Largest E whose CFL substep fits in ``max_substeps`` per frame (Pa)."""
        c = cfg.cfl * self.dx * cfg.max_substeps / frame_dt - v_max
        if c <= 0:
            return 0.0
        fac = (1 - nu) / ((1 + nu) * (1 - 2 * nu))  # (lam + 2 mu) / E
        return c * c * self.rho_min / fac


def point_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance (m) of (N,3) points (1 m when undefined)."""
    h = median_spacing(points)
    return h if np.isfinite(h) else 1.0


def build_model(
    rest_points: np.ndarray,
    mass: np.ndarray,
    vol: np.ndarray,
    fixed: np.ndarray,
    cfg: MPMConfig,
    floor=None,
    extra_points: np.ndarray | None = None,
) -> MPMModel:
    """Fit a grid around the rest points (+ ``extra_points``, e.g. observed frames) and the floor.

    dx = max(cfg.dx_per_spacing * spacing, extent / (cfg.n_grid - 2 pad)), pad = bound + 1
    cells on every side beyond the margin. With a floor (``floor`` has ``.z``, ``.friction``)
    the domain reaches down to floor.z - pad dx so floor nodes exist; without one there is
    no floor code at all.
    """
    pts = np.asarray(rest_points, float)
    allp = pts if extra_points is None else np.concatenate([pts, np.asarray(extra_points, float).reshape(-1, 3)])
    allp = allp[np.isfinite(allp).all(1)]
    diag = float(np.linalg.norm(pts.max(0) - pts.min(0))) or 1.0
    lo = allp.min(0) - cfg.margin * diag
    hi = allp.max(0) + cfg.margin * diag
    floor_z = None
    if floor is not None:
        floor_z = float(floor.z)
        lo[2] = floor_z  # the floor is the bottom of the physical domain
        hi[2] = max(hi[2], floor_z + cfg.margin * diag)
    pad = cfg.bound + 1
    h = point_spacing(pts)
    ext = float((hi - lo).max())
    dx = max(cfg.dx_per_spacing * h, ext / max(cfg.n_grid - 2 * pad, 4))
    lo = lo - pad * dx
    shape = tuple(int(math.ceil(e / dx)) + 2 * pad for e in (hi - lo + pad * dx))
    shape = tuple(max(s, 2 * pad + 4) for s in shape)
    fixed = np.asarray(fixed, bool)
    grid_fixed = np.zeros(shape, bool)
    if fixed.any():
        # nodes whose B-spline stencil reaches a fixed particle: held at zero velocity
        X = (pts[fixed] - lo) / dx
        r = cfg.fixed_radius
        for Xp in X:
            a = np.clip(np.floor(Xp - r).astype(int), 0, np.array(shape) - 1)
            b = np.clip(np.ceil(Xp + r).astype(int), 0, np.array(shape) - 1)
            grid_fixed[a[0] : b[0] + 1, a[1] : b[1] + 1, a[2] : b[2] + 1] = True
    return MPMModel(
        origin=lo.astype(float),
        dx=float(dx),
        shape=shape,
        x_rest=pts.copy(),
        mass=np.asarray(mass, float).copy(),
        vol=np.asarray(vol, float).copy(),
        fixed=fixed.copy(),
        floor_z=floor_z,
        friction=float(getattr(floor, "friction", 0.5)) if floor is not None else 0.0,
        model=cfg.model,
        bound=cfg.bound,
        grid_fixed=grid_fixed,
        floor_mode=cfg.floor_mode,
        contact_stiffness=float(cfg.contact_stiffness),
        contact_damping=float(cfg.contact_damping),
    )


class MPMSolver:
    """Particle state buffer (``n_slots`` slots) + grid + the MLS-MPM substep.

    Memory: per slot 24 float64 per particle (x, v: 3; C, F: 9) = 192 B/particle, doubled
    when ``needs_grad``, plus 33 float64 per particle of P2G/G2P scratch (R, mom, affine,
    v_g, C_g; x2 for grads); grid 7 float64 + 1 int32 per node (x2 for grads).

    Public stepping API: :meth:`step` (one substep), :meth:`step_grad` (its adjoint), and the
    stages :meth:`p2g`, :meth:`grid_update`, :meth:`g2p` with :meth:`grid_arrays` to read the grid.
    """

    def __init__(self, model: MPMModel, n_slots: int = 2, needs_grad: bool = False):
        ensure_init(current_arch())  # join the process's Taichi runtime (default: start it on cpu)
        if model.model not in K.MODELS:
            raise ValueError(f"unknown constitutive model '{model.model}' (choose {list(K.MODELS)})")
        self.model = model
        self.n_slots = int(n_slots)
        self.needs_grad = needs_grad
        N = model.n_particles
        g = needs_grad
        self.x = ti.ndarray(K.vec3, (n_slots, N), needs_grad=g)
        self.v = ti.ndarray(K.vec3, (n_slots, N), needs_grad=g)
        self.C = ti.ndarray(K.mat3, (n_slots, N), needs_grad=g)
        self.F = ti.ndarray(K.mat3, (n_slots, N), needs_grad=g)
        self.grid_mv = ti.ndarray(K.vec3, model.shape, needs_grad=g)
        self.grid_m = ti.ndarray(ti.f64, model.shape, needs_grad=g)
        self.grid_v = ti.ndarray(K.vec3, model.shape, needs_grad=g)
        self.grid_fixed = ti.ndarray(ti.i32, model.shape)
        self.grid_fixed.from_numpy(model.grid_fixed.astype(np.int32))
        self.mass = ti.ndarray(ti.f64, (N,))
        self.mass.from_numpy(model.mass)
        self.vol = ti.ndarray(ti.f64, (N,))
        self.vol.from_numpy(model.vol)
        self.fixed = ti.ndarray(ti.i32, (N,))
        self.fixed.from_numpy(model.fixed.astype(np.int32))
        self.x_rest = ti.ndarray(K.vec3, (N,))
        self.x_rest.from_numpy(model.x_rest)
        self.fext = ti.ndarray(K.vec3, (N,), needs_grad=g)
        self.fext.fill(0.0)
        self.R = ti.ndarray(K.mat3, (N,), needs_grad=g)  # P2G scratch (K.polar_factor, K.p2g_stress)
        self.mom = ti.ndarray(K.vec3, (N,), needs_grad=g)
        self.affine = ti.ndarray(K.mat3, (N,), needs_grad=g)
        self.v_g = ti.ndarray(K.vec3, (N,), needs_grad=g)  # G2P scratch (K.g2p_gather)
        self.C_g = ti.ndarray(K.mat3, (N,), needs_grad=g)
        # floor_mode "contact": external + floor force, what P2G reads (else fext itself)
        self._contact = model.floor_z is not None and model.floor_mode == "contact"
        self._f_total = ti.ndarray(K.vec3, (N,), needs_grad=g) if self._contact else self.fext
        self.E = ti.ndarray(ti.f64, (1,), needs_grad=g)
        self.nu = ti.ndarray(ti.f64, (1,), needs_grad=g)
        self.gravity = np.array([0.0, 0.0, -9.81])
        # one-slot staging arrays for host <-> buffer copies
        self._sx = ti.ndarray(K.vec3, (N,))
        self._sv = ti.ndarray(K.vec3, (N,))
        self._sC = ti.ndarray(K.mat3, (N,))
        self._sF = ti.ndarray(K.mat3, (N,))
        self._model_id = K.MODELS[model.model]
        self.last_slot = 0  # slot holding the latest state after run_frames
        self._origin = K.vec3(*model.origin)
        # CPU forward P2G without atomics (K.p2g_binned): particle bins + scratch; GPUs keep the
        # atomic K.p2g_scatter (fast there), as does every backward pass
        self._binned = current_arch() == "cpu"
        nbins = int(np.prod([-(-s // K.BIN) for s in model.shape]))
        self._pbin = ti.ndarray(ti.i32, (N,))
        self._prank = ti.ndarray(ti.i32, (N,))
        self._order = ti.ndarray(ti.i32, (N,))
        self._bin_count = ti.ndarray(ti.i32, (nbins,))
        self._bin_start = ti.ndarray(ti.i32, (nbins + 1,))
        self.set_material(1e5, 0.3)

    # ------------------------------------------------------------- setup
    def set_material(self, E: float, nu: float):
        if not (0.0 <= nu < 0.5) or not (E > 0):
            raise ValueError(f"material needs E > 0 and 0 <= nu < 0.5, got E={E}, nu={nu}")
        self.E.from_numpy(np.array([E], float))
        self.nu.from_numpy(np.array([nu], float))

    def set_control(self, control: MPMControl):
        self.gravity = np.asarray(control.gravity, float).reshape(3)
        f = np.zeros((self.model.n_particles, 3)) if control.force is None else np.asarray(control.force, float)
        self.fext.from_numpy(f.reshape(self.model.n_particles, 3))

    def set_state(self, slot: int, x, v=None, C=None, F=None):
        """Write one slot. x, v (N,3); C, F (N,3,3); defaults v = 0, C = 0, F = I."""
        N = self.model.n_particles
        self._sx.from_numpy(np.asarray(x, float).reshape(N, 3))
        self._sv.from_numpy(np.zeros((N, 3)) if v is None else np.asarray(v, float).reshape(N, 3))
        self._sC.from_numpy(np.zeros((N, 3, 3)) if C is None else np.asarray(C, float).reshape(N, 3, 3))
        self._sF.from_numpy(np.tile(np.eye(3), (N, 1, 1)) if F is None else np.asarray(F, float).reshape(N, 3, 3))
        K.write_slot(slot, self.x, self.v, self.C, self.F, self._sx, self._sv, self._sC, self._sF)

    def get_state(self, slot: int) -> dict:
        """{'x','v' (N,3), 'C','F' (N,3,3)} of one slot (copies)."""
        K.read_slot(slot, self.x, self.v, self.C, self.F, self._sx, self._sv, self._sC, self._sF)
        return {"x": self._sx.to_numpy(), "v": self._sv.to_numpy(), "C": self._sC.to_numpy(), "F": self._sF.to_numpy()}

    def positions(self, slot: int) -> np.ndarray:
        return self.get_state(slot)["x"]

    # ------------------------------------------------------------- stepping
    def _floor_args(self):
        m = self.model
        return (m.floor_z is not None, float(m.floor_z or 0.0), float(m.friction))

    def clear_grid(self):
        K.clear_grid(self.grid_mv, self.grid_m)
        if self.needs_grad:
            K.clear_grad_scratch(self.grid_mv.grad, self.grid_m.grad, self.grid_v.grad, self.R.grad, self.mom.grad,
                                 self.affine.grad, self.v_g.grad, self.C_g.grad)

    def _stress_args(self, s_in, s_out, dt):
        return (s_in, s_out, self.v, self.C, self.F, self.R, self.mass, self.vol, self._f_total, self.E, self.nu,
                1.0 / self.model.dx, dt, self._model_id, self.mom, self.affine)

    @property
    def _corotated(self) -> bool:
        return self._model_id == K.FIXED_COROTATED

    def _scatter_args(self, s_in):
        return (s_in, self.x, self.mass, self.mom, self.affine, self._origin, 1.0 / self.model.dx,
                self.grid_mv, self.grid_m)

    def _particle_args(self, s_in, s_out, dt):
        return (s_in, s_out, self.v, self.C, self.F, self.mass, self.vol, self._f_total, self.E, self.nu,
                1.0 / self.model.dx, dt, self._model_id, self.mom, self.affine)

    def p2g(self, s_in: int, s_out: int, dt: float, binned: bool | None = None, differentiable: bool = False):
        """Particle-to-grid of slot ``s_in`` (writes F of slot ``s_out`` and the grid momentum and
        mass; read them with :meth:`grid_arrays`). ``binned``: scatter without grid atomics (the
        CPU forward default) or with atomics; ``differentiable``: the split kernels
        :meth:`step_grad` differentiates (atomic scatter). All give the same sums."""
        if differentiable:
            K.p2g_deform(s_in, s_out, self.C, self.F, dt)
            if self._corotated:
                K.polar_factor(s_out, self.F, self.R)
            K.p2g_stress(*self._stress_args(s_in, s_out, dt))
            binned = False
        else:
            K.p2g_particle(*self._particle_args(s_in, s_out, dt))
            binned = self._binned if binned is None else binned
        if binned:
            K.p2g_binned(*self._scatter_args(s_in), self._pbin, self._prank, self._order, self._bin_count,
                         self._bin_start)
        else:
            self.clear_grid()
            K.p2g_scatter(*self._scatter_args(s_in))

    def grid_arrays(self) -> dict:
        """{'m' (nx,ny,nz) kg, 'mv' (nx,ny,nz,3) kg m/s, 'v' (nx,ny,nz,3) m/s} of the grid (copies)."""
        return {"m": self.grid_m.to_numpy(), "mv": self.grid_mv.to_numpy(), "v": self.grid_v.to_numpy()}

    def _grid_args(self, dt):
        m = self.model
        has_floor, fz, fr = self._floor_args()
        # "grid": nodes at or below the plane; "particle": nodes FLOOR_NODE_DEPTH cells or more
        # below it (the half cell keeps that node layer in despite rounding); "contact": none
        node_z = fz if m.floor_mode == "grid" else fz - (FLOOR_NODE_DEPTH - 0.5) * m.dx
        return (self.grid_mv, self.grid_m, self.grid_fixed, self.grid_v, self._origin, m.dx, dt,
                K.vec3(*self.gravity), m.bound, has_floor and m.floor_mode != "contact", node_z, fr)

    def _gather_args(self, s_in):
        return (s_in, self.x, self.grid_v, self._origin, 1.0 / self.model.dx, self.v_g, self.C_g)

    def _particle_floor_args(self):
        """(particle floor compiled in, floor z m, friction) of the G2P kernels: the particle
        projection of floor_mode "particle", also the guard of "contact"."""
        has_floor, fz, fr = self._floor_args()
        return has_floor and self.model.floor_mode != "grid", fz, fr

    def _advect_args(self, s_in, s_out, dt):
        m = self.model
        return (s_in, s_out, self.x, self.v, self.C, self.v_g, self.C_g, self.fixed, self.x_rest, self._origin,
                m.dx, *(int(k) for k in m.shape), dt, *self._particle_floor_args())

    def grid_update(self, dt: float):
        """Grid velocities from the P2G momentum and mass, gravity and the grid boundary conditions."""
        K.grid_update(*self._grid_args(dt))

    def g2p(self, s_in: int, s_out: int, dt: float):
        """Grid-to-particle: slot ``s_out``'s x, v, C from the grid velocities and slot ``s_in``."""
        K.g2p(s_in, s_out, self.x, self.v, self.C, self.grid_v, self.fixed, self.x_rest, self._origin,
              1.0 / self.model.dx, dt, *self._particle_floor_args())

    def _contact_args(self, s_in, dt):
        m = self.model
        return (s_in, self.x, self.v, self.mass, self.vol, self.fext, self._f_total, float(m.floor_z),
                m.contact_stiffness, m.contact_damping, float(m.friction), dt)

    def step(self, s_in: int, s_out: int, control: MPMControl | None = None, dt: float = 1e-3):
        """Advance slot ``s_in`` by one substep ``dt`` (s) into slot ``s_out``."""
        if control is not None:
            self.set_control(control)
        if self._contact:
            K.floor_contact(*self._contact_args(s_in, dt))
        self.p2g(s_in, s_out, dt)
        self.grid_update(dt)
        self.g2p(s_in, s_out, dt)

    def step_grad(self, s_in: int, s_out: int, dt: float):
        """Backward of :meth:`step`: recompute the grid from slot s_in, then the kernels' adjoints.

        Accumulates into ``.grad`` of slot s_in (and E, nu, fext) from the grads of slot s_out.
        """
        if self._contact:
            K.floor_contact(*self._contact_args(s_in, dt))
        self.p2g(s_in, s_out, dt, differentiable=True)  # clears the grid and the scratch adjoints
        self.grid_update(dt)
        K.g2p_gather(*self._gather_args(s_in))  # the advect adjoint reads the gathered v, C
        K.g2p_advect.grad(*self._advect_args(s_in, s_out, dt))
        K.g2p_gather_adjoint(*self._gather_args(s_in)[:5], self.v_g.grad, self.C_g.grad, self.x.grad,
                             self.grid_v.grad)
        K.grid_update.grad(*self._grid_args(dt))
        K.p2g_scatter_adjoint(*self._scatter_args(s_in)[:7], self.grid_mv.grad, self.grid_m.grad, self.x.grad,
                              self.mom.grad, self.affine.grad)
        if self._contact:
            self._f_total.grad.fill(0.0)
        K.p2g_stress.grad(*self._stress_args(s_in, s_out, dt))
        if self._corotated:  # dL/dF through the polar factor (closed form)
            K.polar_adjoint(s_out, self.F, self.R, self.R.grad, self.F.grad)
        K.p2g_deform.grad(s_in, s_out, self.C, self.F, dt)
        if self._contact:
            K.floor_contact.grad(*self._contact_args(s_in, dt))

    def zero_grad(self):
        for a in (self.x, self.v, self.C, self.F, self.E, self.nu, self.fext):
            a.grad.fill(0.0)

    def grid_totals(self) -> tuple[float, np.ndarray]:
        """(sum of grid mass kg, sum of grid momentum (3,) kg m/s) after the last P2G."""
        return float(self.grid_m.to_numpy().sum()), self.grid_mv.to_numpy().reshape(-1, 3).sum(0)


# ---------------------------------------------------------------------------- energies
def elastic_energy_density(F: np.ndarray, E: float, nu: float, model: str) -> np.ndarray:
    """psi(F) (J/m^3) for (N,3,3) F, the energy whose Kirchhoff stress the kernels use."""
    mu, lam = lame(E, nu)
    J = np.linalg.det(F)
    if model == "fixed_corotated":
        sig = np.linalg.svd(F, compute_uv=False)
        if np.any(J < 0):  # inverted: the smallest singular value carries the sign
            sig = sig.copy()
            sig[J < 0, -1] *= -1
        return mu * ((sig - 1) ** 2).sum(1) + 0.5 * lam * (J - 1) ** 2
    lj = np.log(np.maximum(J, K.J_MIN))
    return 0.5 * mu * (np.einsum("nij,nij->n", F, F) - 3) - mu * lj + 0.5 * lam * lj**2


def total_energy(model: MPMModel, state: dict, E: float, nu: float, gravity) -> dict:
    """Kinetic + gravitational + elastic energy (J) of a particle state (x, v, F)."""
    m = model.mass
    kin = 0.5 * float((m * (state["v"] ** 2).sum(1)).sum())
    pot = -float((m * (state["x"] @ np.asarray(gravity, float))).sum())
    el = float((model.vol * elastic_energy_density(state["F"], E, nu, model.model)).sum())
    return {"kinetic": kin, "potential": pot, "elastic": el, "total": kin + pot + el}


# ---------------------------------------------------------------------------- driver
def run_frames(
    solver: MPMSolver,
    state0: dict,
    frame_times: np.ndarray,
    t0: float,
    control: MPMControl,
    E: float,
    nu: float,
    cfg: MPMConfig,
    record_F: bool = False,
    progress: bool = False,
) -> tuple[np.ndarray, np.ndarray | None, dict]:
    """Forward rollout (2 ping-pong slots) sampled at ``frame_times`` (T,) s, starting at t0.

    state0: {'x','v' (N,3), optional 'C','F' (N,3,3)} at time t0. Returns positions (T,N,3)
    m at each frame time (a frame time equal to t0 returns the initial state), deformation
    gradients (T,N,3,3) if ``record_F``, and stats {'substeps': total, 'max_per_frame',
    'frames_over_cfl': frames where ``max_substeps`` forced a step above the CFL bound}.
    Substeps per frame come from the CFL bound with the current max particle speed.
    Raises :class:`Diverged` on non-finite positions, and when the CFL bound needs more than
    ``cfg.max_substeps`` per frame unless ``cfg.over_cfl == "allow"`` (then counted in
    'frames_over_cfl').
    """
    from tqdm import tqdm

    model = solver.model
    solver.set_material(E, nu)
    solver.set_control(control)
    solver.set_state(0, state0["x"], state0.get("v"), state0.get("C"), state0.get("F"))
    slot, t = 0, float(t0)
    T = len(frame_times)
    X = np.zeros((T, model.n_particles, 3))
    Fs = np.zeros((T, model.n_particles, 3, 3)) if record_F else None
    cur = solver.get_state(0)
    total, peak, capped = 0, 0, 0
    lo, hi = model.interior()
    box = float(np.linalg.norm(hi - lo))
    for k in tqdm(range(T), disable=not progress, desc="mpm", leave=False):
        span = float(frame_times[k]) - t
        if span > 1e-12:
            v_max = float(np.sqrt((cur["v"] ** 2).sum(1).max())) if len(cur["v"]) else 0.0
            if not np.isfinite(v_max):
                raise Diverged("MPM: non-finite particle velocity")
            need = model.cfl_substeps(E, nu, v_max, span, cfg)
            n_sub = min(need, cfg.max_substeps)
            dt = span / n_sub
            if need > n_sub:
                # an explicit step above the CFL bound grows an instability that can stay finite
                # for many frames (stress.py found stretch ~6 at 1e-5 load strain): stop here
                # unless the caller asked to run above the bound
                if cfg.over_cfl == "raise":
                    raise Diverged(f"MPM: frame {k} needs {need} substeps for the CFL bound (E = {E:.3g} Pa, "
                                   f"nu = {nu:.3g}, v_max = {v_max:.3g} m/s, frame dt = {span:.3g} s) but "
                                   f"mpm.max_substeps = {cfg.max_substeps}: raise max_substeps, lower E or dt")
                capped += 1  # over_cfl = "allow": dt above the CFL bound this frame
            for _ in range(n_sub):
                solver.step(slot, 1 - slot, None, dt)
                slot = 1 - slot
            total += n_sub
            peak = max(peak, n_sub)
            t = float(frame_times[k])
            cur = solver.get_state(slot)
            if not np.isfinite(cur["x"]).all() or not np.isfinite(cur["F"]).all():
                raise Diverged(f"MPM: non-finite state at frame {k}")
            if float(np.abs(cur["v"]).max(initial=0.0)) > 1e3 * box / max(span, 1e-9):
                raise Diverged(f"MPM: unbounded velocity at frame {k}")
        solver.last_slot = slot
        X[k] = cur["x"]
        if record_F:
            Fs[k] = cur["F"]
    return X, Fs, {"substeps": total, "max_per_frame": peak, "frames_over_cfl": capped}
