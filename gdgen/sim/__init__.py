"""Reduced-order anisotropic Newton simulator: Taichi per-point kernels (:mod:`gdgen.sim.kernels`),
the backward-Euler solver (:class:`ReducedSolver` in :mod:`gdgen.sim.reduced_solver`, wiring
:mod:`~gdgen.sim.system`, :mod:`~gdgen.sim.elastic`, :mod:`~gdgen.sim.potential`,
:mod:`~gdgen.sim.newton_matrix` with its quasi-Newton models (:mod:`gdgen.sim.lbfgs`) and
rotation-warped lagged Hessian (:mod:`gdgen.sim.warp`), :mod:`~gdgen.sim.integrator` and
:mod:`~gdgen.sim.rollout`), calibration (:mod:`gdgen.sim.calibrate`), outputs and the
``gdgen simulate`` CLI.

The public names are imported on first access, so ``import gdgen.sim.cli`` (``gdgen --help``)
does not load Taichi, SciPy or the solver."""

_EXPORTS = {
    "SolverConfig": "gdgen.sim.config", "SolverStats": "gdgen.sim.config", "StepStats": "gdgen.sim.config",
    "Control": "gdgen.sim.integrator", "State": "gdgen.sim.integrator",
    "ReducedSolver": "gdgen.sim.reduced_solver", "RolloutResult": "gdgen.sim.rollout",
}
__all__ = list(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'gdgen.sim' has no attribute {name!r}")
