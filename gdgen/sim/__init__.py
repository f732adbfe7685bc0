"""Reduced-order anisotropic Newton simulator: Taichi per-point kernels
(:mod:`gdgen.sim.kernels`), the backward-Euler solver (:mod:`gdgen.sim.reduced_solver`) with its
quasi-Newton models (:mod:`gdgen.sim.lbfgs`) and rotation-warped lagged Hessian (:mod:`gdgen.sim.warp`),
calibration (:mod:`gdgen.sim.calibrate`), rollouts/outputs and the ``gdgen simulate`` CLI.

``ReducedSolver`` / ``SolverConfig`` are imported on first access, so ``import gdgen.sim.cli``
(``gdgen --help``) does not load Taichi, SciPy or the solver."""

__all__ = ["ReducedSolver", "SolverConfig"]


def __getattr__(name):
    if name in __all__:
        from gdgen.sim import reduced_solver

        return getattr(reduced_solver, name)
    raise AttributeError(f"module 'gdgen.sim' has no attribute {name!r}")
