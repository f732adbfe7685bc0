"""Reduced-order anisotropic Newton simulator: Taichi per-point kernels (:mod:`gdgen.sim.kernels`),
the backward-Euler solver (:class:`ReducedSolver` in :mod:`gdgen.sim.reduced_solver`, wiring
:mod:`~gdgen.sim.system`, :mod:`~gdgen.sim.elastic`, :mod:`~gdgen.sim.potential`,
:mod:`~gdgen.sim.newton_matrix` with its quasi-Newton models (:mod:`gdgen.sim.lbfgs`) and
rotation-warped lagged Hessian (:mod:`gdgen.sim.warp`), :mod:`~gdgen.sim.integrator` and
:mod:`~gdgen.sim.rollout`), calibration (:mod:`gdgen.sim.calibrate`), outputs and the
``gdgen simulate`` CLI."""
from gdgen.sim.config import SolverConfig, SolverStats, StepStats  # noqa: F401
from gdgen.sim.integrator import Control, State  # noqa: F401
from gdgen.sim.reduced_solver import ReducedSolver  # noqa: F401
from gdgen.sim.rollout import RolloutResult  # noqa: F401
