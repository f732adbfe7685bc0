"""Reduced-order anisotropic Newton simulator (issue 4): Taichi per-point kernels
(:mod:`gdgen.sim.kernels`), the backward-Euler solver (:mod:`gdgen.sim.reduced_solver`) with its
quasi-Newton models (:mod:`gdgen.sim.lbfgs`) and rotation-warped lagged Hessian (:mod:`gdgen.sim.warp`),
calibration (:mod:`gdgen.sim.calibrate`), rollouts/outputs and the ``gdgen simulate`` CLI."""
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig  # noqa: F401
