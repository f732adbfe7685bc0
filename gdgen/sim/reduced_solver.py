"""Reduced-order implicit (backward-Euler) Newton simulator over handle DOFs: the orchestrator.

:class:`ReducedSolver` wires the pipeline stages, one module each:

- :mod:`gdgen.sim.system` (static model: DOF layout, bases, cubature, masses, reduced mass
  matrix, fixed-DOF removal),
- :mod:`gdgen.sim.elastic` (elastic energy and strain-rate damping on the cubature points),
- :mod:`gdgen.sim.potential` (the incremental potential: kinetic, fixed penalty, load, floor),
- :mod:`gdgen.sim.newton_matrix` (lagged, rotation-warped, factorised Newton matrix with
  quasi-Newton directions),
- :mod:`gdgen.sim.integrator` (State, Control, the backward-Euler Newton step),
- :mod:`gdgen.sim.rollout` (frames with an energy guard, returned as a RolloutResult).

Building and running it directly (no fitting)::

    solver = ReducedSolver(model, dt=1 / 30, fixed=mask, floor=None, config=SolverConfig())
    res = solver.simulate(60, solver.control(gravity=(0, 0, -9.81)))
    res.points        # (60, N, 3) m, frame 0 = the start state
    res.stats.summary()

or step by step, newton-style::

    state, control = solver.rest_state(), solver.control((0, 0, -9.81))
    for _ in range(10):
        solver.step(state, state, control)

Cost: ``scripts/benchmark_sim.py`` (a clamped bar released from rest, gamma = 0.01 s): ~3.5
Newton iterations per step over the 30-step release transient with warping against ~6.4
without (see ``docs/decisions.md``; ``scripts/benchmark_sim.py`` measures them for steps/s).
"""
from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from gdgen.reduced_model import ReducedModel
from gdgen.sim.config import SolverConfig, SolverStats, StepStats
from gdgen.sim.elastic import ElasticTerm
from gdgen.sim.integrator import BackwardEulerNewton, Control, State
from gdgen.sim.newton_matrix import LaggedNewtonMatrix
from gdgen.sim.potential import IncrementalPotential, StepContext
from gdgen.sim.rollout import RolloutResult, simulate
from gdgen.sim.system import (ReducedSystem, aligned_empty, gradient_basis, handle_index, handle_unindex,
                              point_basis)

__all__ = ["ReducedSolver", "SolverConfig", "SolverStats", "StepStats", "State", "Control", "RolloutResult",
           "StepContext", "handle_index", "handle_unindex", "point_basis", "gradient_basis", "aligned_empty"]


class ReducedSolver:
    """Backward-Euler Newton integrator of a :class:`ReducedModel`.

    model: the reduced model (rest points (N,3) m, weights, masses kg, volumes m^3, moduli Pa);
    dt (s): frame time step (each frame is ``config.substeps`` steps of h = dt / substeps);
    fixed: (N,) bool mask of pinned sample points or None; floor: an object with ``z`` (m) and
    ``friction`` (Coulomb coefficient), or None; config: :class:`SolverConfig`.

    Parts: ``system`` (:class:`ReducedSystem`), ``elastic_term`` (:class:`ElasticTerm`),
    ``potential`` (:class:`IncrementalPotential`), ``newton`` (:class:`LaggedNewtonMatrix`),
    ``integrator`` (:class:`BackwardEulerNewton`); ``stats`` (:class:`SolverStats`) counts what
    they have done since construction or ``stats.reset()``."""

    def __init__(self, model: ReducedModel, dt: float, fixed: np.ndarray | None = None,
                 floor=None, config: SolverConfig | None = None):
        self.model = model
        self.cfg = cfg = (config or SolverConfig()).validate()
        self.dt = float(dt)
        self.h = self.dt / max(1, int(cfg.substeps))
        self.floor = floor
        self.stats = SolverStats()
        self.system = ReducedSystem(model, fixed, cfg)
        self.elastic_term = ElasticTerm(self.system, cfg)
        self.potential = IncrementalPotential(self.system, self.elastic_term, floor, cfg)
        self.newton = LaggedNewtonMatrix(self.system, self.elastic_term, self.potential.floor, cfg, self.stats)
        self.integrator = BackwardEulerNewton(self.system, self.potential, self.newton, cfg, self.stats)

    # ------------------------------------------------------------------ static quantities
    @property
    def K(self) -> int:
        """DOFs per axis, 4 (J+1)."""
        return self.system.K

    @property
    def X(self) -> np.ndarray:
        """(N,3) m rest positions of the sample points."""
        return self.system.X

    @property
    def mass(self) -> np.ndarray:
        """(N,) kg sample-point masses."""
        return self.system.mass

    @property
    def M(self) -> np.ndarray:
        """(K,K) kg reduced mass matrix."""
        return self.system.M

    @property
    def scale_len(self) -> float:
        """m, rest bounding-box diagonal (the unit of ``tol`` and ``max_extent``)."""
        return self.system.scale_len

    @property
    def fixed(self) -> np.ndarray:
        """(N,) bool pinned sample points."""
        return self.system.fixed

    @property
    def basis(self) -> np.ndarray:
        """(K,r) free directions after the fixed-DOF removal."""
        return self.system.basis

    @property
    def n_removed(self) -> int:
        """Eliminated (fixed) directions per axis."""
        return self.system.n_removed

    @property
    def n_anchors(self) -> int:
        """Joint anchors of the model pinned like fixed points."""
        return self.system.n_anchors

    # ------------------------------------------------------------------ parameters
    def set_stiffness_scale(self, s: float) -> None:
        """Multiply every modulus by ``s`` (calibration); the lagged Newton matrix is dropped."""
        self.elastic_term.set_stiffness_scale(s)
        self.newton.invalidate()

    @property
    def stiffness_scale(self) -> float:
        return self.elastic_term.stiffness_scale

    def set_damping(self, gamma: float) -> None:
        """Strain-rate damping gamma (s) for the following steps."""
        self.cfg.damping = float(gamma)

    # ------------------------------------------------------------------ maps and energies
    def positions(self, Z: np.ndarray) -> np.ndarray:
        """x (N,3) m of the sample points for DOFs Z (3,K)."""
        return self.system.positions(Z)

    def deformation_gradients(self, Z: np.ndarray) -> np.ndarray:
        """F (C,3,3) at the cubature points for DOFs Z (3,K)."""
        return self.system.deformation_gradients(Z)

    def frames_to_points(self, Zs: np.ndarray, points=None, w=None) -> np.ndarray:
        """(T,3,K) -> (T,N,3) m positions of the sample points (or of ``points`` (M,3) with ``w``)."""
        return self.system.frames_to_points(Zs, points, w)

    def project_points(self, x: np.ndarray) -> np.ndarray:
        """Z (3,K) = argmin sum_i m_i |X_i + Z h_i - x_i|^2 in the free space; x (N,3) m."""
        return self.system.project_points(x)

    def external_load(self, gravity, forces=None) -> np.ndarray:
        """F_ext (3,K) N = sum_i (m_i g + f_i) h_i^T; gravity (3,) m/s^2, forces (N,3) N."""
        return self.system.external_load(gravity, forces)

    def elastic(self, Z: np.ndarray, order: int = 2, project: int | None = None):
        """Elastic energy s sum_c vol_c W(F_c) (J), gradient (3,K) N (order >= 1) and Hessian
        (3K,3K) (order 2) at DOFs Z (3,K)."""
        return self.elastic_term.evaluate(Z, order, project)

    def elastic_hessian(self, Z: np.ndarray, project: int | None = None) -> np.ndarray:
        """PSD (``project`` 2 or 3) or exact (0) elastic Hessian (3K,3K) at Z."""
        return self.elastic_term.hessian(Z, project)

    def mechanical_energy(self, Z: np.ndarray, V: np.ndarray, Fext: np.ndarray) -> float:
        """1/2 |V|^2_M + elastic energy - <F_ext, Z> (J); floor and fixed penalties excluded."""
        return self.potential.mechanical_energy(Z, V, Fext)

    def make_context(self, Zn: np.ndarray, Vn: np.ndarray, Fext: np.ndarray) -> StepContext:
        """The constants of a step of length h from (Z_n, V_n) under F_ext (3,K) N."""
        return self.potential.make_context(Zn, Vn, Fext, self.h)

    def step_energy(self, Z: np.ndarray, ctx: StepContext, order: int = 2):
        """Incremental potential (J), gradient (3,K) and Hessian (3K,3K) at Z for ``ctx``."""
        return self.potential.energy(Z, ctx, order)

    # ------------------------------------------------------------------ stepping
    def rest_state(self) -> State:
        """The rest state (Z = V = 0)."""
        return State.at_rest(self.K)

    def state(self, Z: np.ndarray, V: np.ndarray | None = None) -> State:
        """A fresh state from DOFs Z (3,K) and velocities V (3,K, default 0)."""
        Z = np.asarray(Z, np.float64)
        return State(Z, np.zeros_like(Z) if V is None else np.asarray(V, np.float64))

    def control(self, gravity=(0.0, 0.0, 0.0), forces=None) -> Control:
        """Loading: gravity (3,) m/s^2, forces (N,3) N on the sample points or None."""
        return Control.make(self.system, gravity, forces)

    def step(self, state_in: State, state_out: State, control: Control, dt: float | None = None,
             record_energy: bool = False) -> StepStats:
        """One backward-Euler step of dt (s, default h = dt / substeps) from ``state_in`` into
        ``state_out`` (may be the same object); returns the Newton record. Raises Diverged."""
        with threadpool_limits(1, user_api="blas"):
            return self.integrator.step(state_in, state_out, control, self.h if dt is None else dt, record_energy)

    def simulate(self, n_frames: int, control: Control, state0: State | None = None, include_start: bool = True,
                 progress: bool = False, raise_diverged: bool = True) -> RolloutResult:
        """``n_frames`` frames from ``state0`` (default rest): see :func:`gdgen.sim.rollout.simulate`."""
        return simulate(self, n_frames, control, state0, include_start, progress, raise_diverged)

    def rollout(self, n_frames: int, gravity, forces=None, Z0=None, V0=None, include_start=True,
                progress: bool = False):
        """:meth:`simulate` with the loading and start given as arrays; returns (Zs (T,3,K), Vs (T,3,K))."""
        state0 = None
        if Z0 is not None or V0 is not None:
            K = self.K
            state0 = State(np.zeros((3, K)) if Z0 is None else np.asarray(Z0, np.float64),
                           np.zeros((3, K)) if V0 is None else np.asarray(V0, np.float64))
        res = self.simulate(n_frames, self.control(gravity, forces), state0, include_start, progress)
        return res.Z, res.V

    def newton_summary(self) -> dict:
        """``stats.summary()``: totals since construction or the last ``stats.reset()``."""
        return self.stats.summary()
