"""Typed settings and statistics of the reduced solver.

:class:`SolverConfig` holds every numerical setting (SI units); :class:`SolverStats` is what a
solver has done: per-step Newton records (:class:`StepStats`), Hessian assemblies, re-warps of
the lagged Hessian and, on request, the per-iteration energies of each step.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class SolverConfig:
    """Numerical settings of the reduced solver (SI units; lengths relative to the rest bounding-box
    diagonal L where noted). :meth:`validate` rejects inconsistent values by field name."""

    n_cubature: int = 1000          # elastic quadrature points (subset of the sample points)
    substeps: int = 1               # backward-Euler steps per frame
    max_iter: int = 30              # Newton iterations cap per step
    tol: float = 1e-5               # stop: estimated RMS mass-weighted distance to the step's minimiser, x bbox diag
    # the distance's norm: "energy", h^2 d^T A d with A the Newton model (M/h^2 + stiffness: the
    # Newton decrement, which also sees stiff light directions); "mass", |d|_M^2 alone
    converge_norm: str = "energy"
    stiffness_scale: float = 1.0    # s: global multiplier of every modulus
    damping: float = 0.0            # gamma (s): strain-rate (Kelvin-Voigt) damping, gamma x the elastic moduli
    stable: bool = True             # rest-stable Neo-Hookean correction (see kernels)
    project: int = 2                # 2 analytic iso eigensystem clamp (Taichi), 3 full 9x9 eigh clamp (numpy), 0 none
    # the reduced space (gdgen.sim.system): "mass", M-orthonormal free directions chosen by
    # parametrisation-independent generalised eigenvalues (massless directions, those whose H1
    # norm moves less than mass_rtol of mass, dropped; directions with more than fix_fraction of
    # their mass norm on the pinned points eliminated); "svd", the Euclidean-orthonormal basis of
    # a singular-value cut at fix_rtol on the pinned points' rows (depends on the parametrisation;
    # the mass matrix is used as it is, and can be numerically singular)
    basis: str = "mass"
    # "mass": the numerical rank of the span, singular values of its H1-normalised factor below
    # span_rtol x the largest are dropped (the one parametrisation-dependent cut: the solver
    # computes in the model's DOFs, which cannot resolve directions much below this)
    span_rtol: float = 1e-8
    mass_rtol: float = 1e-8
    fix_fraction: float = 1e-3
    fix_rtol: float = 1e-3          # "svd": singular-value ratio above which fixed directions are removed
    # "mass" with pinned points: > 0 adds, for every direction the pins eliminate, that direction's
    # field gated to vanish on the pinned points over this many sample spacings (gdgen.sim.system.
    # PinEnrichment), so the clamp does not take the bending next to it along; 0: off
    pin_enrich: float = 0.0
    # a joint's observed stop (gdgen.fit.anchors.observed_stop: the part halts abruptly and rests
    # there) kept in simulation: the part's centroid travel along the stop direction penalised
    # beyond the observed range like the pins (gdgen.sim.potential.JointStop; an addition to the
    # paper). Measured (quick, zoo/door-hinge-z-limit-s0 physics / observed end displacement,
    # rigid_part_mode on): off 0.90 with a peak of 2.1 (it swings through its stop), on 1.001;
    # drawer-slide-limit-s0 2.33 -> 1.000 (docs/decisions.md).
    joint_limits: bool = True
    c_fix: float = 1e3              # residual fixed penalty relative to mass / h^2
    c_floor: float = 1e2            # floor penalty relative to mass / h^2
    friction_eps: float = 1e-3      # m/s, Huber velocity of the smoothed Coulomb friction
    max_extent: float = 1e3         # x bbox diag: a state further away is a divergence
    # modified Newton: reuse the last assembled elastic Hessian (the costly part: ~50 MFlop, ~2.2 ms
    # at J = 8, 1000 cubature points) across iterations and steps, reassembled as below. False: a
    # fresh Hessian every iteration.
    hessian_reuse: bool = True
    # with the quasi-Newton corrections a refresh (~12 iterations' worth) rarely pays: reassemble
    # only when an iteration doubles the gradient norm (the model is off) or a step has taken
    # ``refresh_iter`` iterations (and again at 2x, ...). Use ~0.5 for plain modified Newton
    # (lbfgs = 0). J = 8 / 1000 points, 30 damped steps, warp_clusters = 0: 0.9 -> 5.4 iterations +
    # 0.33 Hessians per step, 2.0 with refresh_iter 10 -> 6.4 + 0.07, about 1.5x faster
    # (docs/decisions.md)
    refresh_ratio: float = 2.0
    refresh_iter: int = 10
    # Newton start from a constant-acceleration extrapolation when the State carries the previous
    # step's velocity (else Z_n + h V_n)
    predictor: bool = True
    # secant (quasi-Newton) updates of the lagged Newton matrix from accepted iterates, carried
    # across steps without a floor while the matrix is unchanged. "lbfgs": the last ``lbfgs`` pairs
    # in the limited-memory recursion on the matrix's Cholesky factor; "bfgs": every pair since the
    # last new matrix updates an explicit (3r x 3r) inverse (no floor; with a floor the
    # limited-memory form is used, as the floor's Hessian changes every iteration). "bfgs" is the
    # faster one without warping (long-lived matrices, many pairs); with warping a matrix lives ~1
    # step, the pairs are few (the two are then the same matrix) and the explicit inverse (potri,
    # ~5 solves) does not pay (docs/decisions.md)
    quasi_newton: str = "lbfgs"
    # pairs of the limited-memory form; 0: no secant updates at all (plain modified Newton)
    lbfgs: int = 16
    # rotation-warped lagged Hessian (gdgen.sim.warp): the cubature points form this many spatial
    # clusters; at the start of each step every cluster's part of the lagged Hessian is rotated by
    # the rotation its points turned through since the assembly (0: no warping). A re-warp resets the
    # secant pairs, so it is done only when some cluster has turned by more than warp_angle (rad)
    # since the last one.
    warp_clusters: int = 8
    warp_angle: float = 0.03
    # energy guard: "step", every step's incremental potential must not exceed its value at Z_n
    # by more than the Newton tolerance allows, and a rollout's mechanical energy not rise by
    # more than its steps' Newton tolerances (gdgen.sim.integrator, gdgen.sim.rollout); "scale",
    # only a rollout's rise above 10 x an energy scale (a blow-up guard, blind to slow gains)
    energy_guard: str = "step"
    seed: int = 0

    def validate(self) -> "SolverConfig":
        """Raise ValueError naming the field when a setting is out of range; returns self."""
        if self.energy_guard not in ("step", "scale"):
            raise ValueError(f"SolverConfig.energy_guard must be 'step' or 'scale', got {self.energy_guard!r}")
        if self.converge_norm not in ("energy", "mass"):
            raise ValueError(f"SolverConfig.converge_norm must be 'energy' or 'mass', got {self.converge_norm!r}")
        if self.basis not in ("mass", "svd"):
            raise ValueError(f"SolverConfig.basis must be 'mass' or 'svd', got {self.basis!r}")
        if not (0 <= self.mass_rtol < 1) or not (0 <= self.fix_fraction <= 1):
            raise ValueError(f"SolverConfig.mass_rtol must be in [0, 1) and fix_fraction in [0, 1], got "
                             f"{self.mass_rtol!r}, {self.fix_fraction!r}")
        if not self.pin_enrich >= 0:
            raise ValueError(f"SolverConfig.pin_enrich must be >= 0 (sample spacings), got {self.pin_enrich!r}")
        if self.quasi_newton not in ("bfgs", "lbfgs"):
            raise ValueError(f"SolverConfig.quasi_newton must be 'bfgs' or 'lbfgs', got {self.quasi_newton!r}")
        if int(self.warp_clusters) < 0 or not self.warp_angle >= 0:
            raise ValueError(f"SolverConfig.warp_clusters and warp_angle must be >= 0, got "
                             f"{self.warp_clusters!r}, {self.warp_angle!r}")
        if int(self.refresh_iter) < 1 or not self.refresh_ratio > 0:
            raise ValueError(f"SolverConfig.refresh_iter must be >= 1 and refresh_ratio > 0, got "
                             f"{self.refresh_iter!r}, {self.refresh_ratio!r}")
        return self



@dataclass
class StepStats:
    """One backward-Euler step's Newton record."""

    iterations: int                 # Newton iterations taken (the last one may be the converged check)
    converged: bool                 # stopped by the tolerance (not by max_iter or a failed line search)
    energy_decrease: float          # incremental potential at the Newton start minus at the result (J)
    line_search_halvings: int = 0   # Armijo step halvings over the step


@dataclass
class SolverStats:
    """Counters of a solver since construction or the last :meth:`reset`.

    ``steps``: one :class:`StepStats` per backward-Euler step; ``hessian_assemblies``: elastic (+
    damping Gauss-Newton) Hessians assembled for the Newton matrix; ``warps``: rotation re-warps of
    the lagged Hessian; ``energy_traces``: per step asked with ``record_energy``, the incremental
    potential (J) at the Newton start and after every accepted iterate."""

    steps: list[StepStats] = field(default_factory=list)
    hessian_assemblies: int = 0
    warps: int = 0
    energy_traces: list[list[float]] = field(default_factory=list)

    def reset(self) -> None:
        self.steps.clear()
        self.hessian_assemblies = 0
        self.warps = 0
        self.energy_traces.clear()

    @property
    def n_steps(self) -> int:
        return len(self.steps)

    @property
    def iterations(self) -> np.ndarray:
        """(n_steps,) int: Newton iterations per step."""
        return np.array([s.iterations for s in self.steps], dtype=np.int64)

    @property
    def converged_fraction(self) -> float:
        """Fraction of steps that met the tolerance (1.0 with no steps)."""
        return float(np.mean([s.converged for s in self.steps])) if self.steps else 1.0

    @property
    def all_converged(self) -> bool:
        return all(s.converged for s in self.steps)

    def snapshot(self) -> "SolverStats":
        """An independent copy (the counters keep moving with the solver)."""
        return SolverStats(list(self.steps), self.hessian_assemblies, self.warps,
                           [list(t) for t in self.energy_traces])

    def since(self, earlier: "SolverStats") -> "SolverStats":
        """What was done after ``earlier`` (a :meth:`snapshot` of the same solver's stats)."""
        return SolverStats(self.steps[len(earlier.steps):], self.hessian_assemblies - earlier.hessian_assemblies,
                           self.warps - earlier.warps, [list(t) for t in self.energy_traces[len(earlier.energy_traces):]])

    def summary(self) -> dict:
        """JSON-ready totals: steps, mean / max Newton iterations, converged fraction, Hessian
        assemblies, warps ({"steps": 0} before any step)."""
        if not self.steps:
            return {"steps": 0}
        its = self.iterations
        return {"steps": int(len(its)), "newton_iter_mean": float(its.mean()), "newton_iter_max": int(its.max()),
                "converged_fraction": float(np.mean([s.converged for s in self.steps])),
                "hessian_assemblies": int(self.hessian_assemblies), "warps": int(self.warps)}
