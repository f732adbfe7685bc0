"""Backward-Euler Newton integration of the reduced DOFs: per-step State, Control, the step.

Newton (in the free coordinates of :mod:`gdgen.sim.system`): PSD Newton matrix
(:mod:`gdgen.sim.newton_matrix`), Cholesky factorisation (LAPACK), Armijo backtracking on the
incremental potential (:mod:`gdgen.sim.potential`). A step stops when the estimated distance of
the current iterate to the step's minimiser, |d| / (1 - rho) with d the update computed there
and rho = |d| / |s_prev| the observed contraction (capped at 0.95; |d| alone at the first
iterate), has a mass-weighted RMS below ``tol`` (x bbox diagonal, m), or at the cap
``max_iter``; that iterate is returned (every returned iterate has had its energy checked).
The norm (``converge_norm``): "energy", |d|^2 = h^2 d^T A d with A the Newton model (the Newton
decrement; it bounds the step's energy error by tol2 / (2 h^2) also in directions that are
stiff and light), or "mass", |d|_M. NaN, unbounded states, a non-positive squared update norm
and a step that ends above its potential at Z_n (``energy_guard = "step"``) raise
:class:`gdcore.methods.Diverged`.

Lagging (``hessian_reuse``, default): the material Hessian is kept across iterations and steps,
reassembled when an iteration makes the gradient norm grow by ``refresh_ratio`` or a step
reaches ``refresh_iter`` iterations (and again at 2x, ...), re-warped at the start of a step
(``warp_clusters``). The direction is quasi-Newton on the lagged matrix (L-BFGS by default, or
an explicit full-memory BFGS inverse without a floor). Without a floor the secant pairs are
carried from step to step while the matrix is unchanged (the elastic and kinetic parts of each
step's potential differ from the last only by linear terms; the damping term's metric follows
F_n, a slow change the line search absorbs).

Newton starts from a constant-acceleration prediction Z_n + h V_n + h (V_n - V_{n-1}) when the
state carries the previous velocity (``State.V_prev``, ``predictor``); the minimiser does not
depend on the start.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gdcore.methods import Diverged
from gdgen.sim.config import SolverConfig, SolverStats, StepStats
from gdgen.sim.newton_matrix import LaggedNewtonMatrix
from gdgen.sim.potential import IncrementalPotential
from gdgen.sim.system import ReducedSystem


@dataclass
class State:
    """Per-step state of the reduced solver.

    Z (3,K) DOFs (x_i = X_i + Z h_i, m); V (3,K) their velocity dZ/dt (1/s on the linear part,
    m/s on the translation); V_prev (3,K) or None: the velocity at the start of the step that
    produced this state (the predictor's acceleration estimate), None for a fresh start."""

    Z: np.ndarray
    V: np.ndarray
    V_prev: np.ndarray | None = None

    @classmethod
    def at_rest(cls, K: int) -> "State":
        return cls(np.zeros((3, K)), np.zeros((3, K)))

    def copy(self) -> "State":
        return State(self.Z.copy(), self.V.copy(), None if self.V_prev is None else self.V_prev.copy())


@dataclass
class Control:
    """External loading, constant over a step: gravity (3,) m/s^2, forces (N,3) N on the sample
    points or None, and their generalised load (3,K) N (:meth:`ReducedSystem.external_load`)."""

    gravity: np.ndarray
    forces: np.ndarray | None
    load: np.ndarray

    @classmethod
    def make(cls, system: ReducedSystem, gravity, forces=None) -> "Control":
        g = np.asarray(gravity, np.float64)
        f = None if forces is None else np.asarray(forces, np.float64)
        return cls(g, f, system.external_load(gravity, forces))


class BackwardEulerNewton:
    """One backward-Euler step of the incremental potential with the lagged quasi-Newton matrix.

    Holds what persists between steps for speed only (the lagged matrix lives in ``newton``; the
    secant pairs of the last step, carried while the matrix is unchanged): results do not depend
    on it beyond the Newton tolerance."""

    def __init__(self, system: ReducedSystem, potential: IncrementalPotential, newton: LaggedNewtonMatrix,
                 cfg: SolverConfig, stats: SolverStats):
        self.system = system
        self.potential = potential
        self.newton = newton
        self.cfg = cfg
        self.stats = stats
        self._secant_carry = (None, None)  # quasi-Newton model of the last step and its key

    def _check_step_energy(self, Zn, Z, e, ctx, tol2, h) -> None:
        """What backward Euler guarantees, checked. The step minimises its incremental potential
        E_inc (:mod:`gdgen.sim.potential`), and Z_n is a candidate: E_inc(Z_n+1) <= E_inc(Z_n), i.e.

            Pi(Z_n+1) + 1/2 |V_n+1 - V_n|^2_M + D_n <= Pi(Z_n) + 1/2 |V_n|^2_M

        with Pi the elastic energy minus the load's work plus the fixed and floor penalties, D_n
        >= 0 the step's damping dissipation and friction (both 0 at Z_n). The returned iterate is
        within the Newton tolerance of the minimiser, h^2 |Z - Z*|^2_A <= tol2 (A the Newton
        model), so E_inc(Z) - E_inc(Z*) <~ tol2 / (2 h^2): a larger excess (plus round-off,
        1e-10 of the totals, and the
        elastic energy's cancellation floor, :meth:`IncrementalPotential.roundoff_energy`) means the step produced energy it cannot, and raises Diverged."""
        e_n = self.potential.energy(Zn, ctx, order=0)[0]
        allowed = tol2 / (2.0 * h * h) + 1e-10 * (abs(e_n) + abs(e)) + self.potential.roundoff_energy()
        if not math.isfinite(e_n) or e - e_n > allowed:
            raise Diverged(f"the step raised its incremental potential from {e_n:.6g} J at Z_n to {e:.6g} J "
                           f"(by {e - e_n:.3g} J; allowed by the Newton tolerance: {allowed:.3g} J): energy gain")

    def initial_guess(self, state: State, Zpred: np.ndarray, h: float) -> np.ndarray:
        """Newton start: Z_n + h V_n, plus h (V_n - V_{n-1}) (constant-acceleration predictor)
        when the state carries V_{n-1}. Only the start changes, not the minimiser."""
        if self.cfg.predictor and state.V_prev is not None:
            return Zpred + h * (state.V - state.V_prev)
        return Zpred

    def step(self, state_in: State, state_out: State, control: Control, dt: float,
             record_energy: bool = False) -> StepStats:
        """Advance ``state_in`` by dt (s) under ``control`` into ``state_out`` (its arrays are
        replaced); returns the step's Newton record (also appended to ``stats``). Raises Diverged."""
        cfg, sys_, nm, pot = self.cfg, self.system, self.newton, self.potential
        h = float(dt)
        Zn, Vn = state_in.Z, state_in.V
        ctx = pot.make_context(Zn, Vn, control.load, h)
        # Newton works in the free coordinates: gradient g (3,K) -> g B (3r,), update d -> d B^T
        B = None if sys_.identity_basis else sys_.basis
        Bt = sys_.basis_t
        Mf = sys_.M_free

        def reduced(v):  # gradient in the free (non-fixed) directions
            return v.ravel() if B is None else (v @ B).ravel()

        if sys_.basis.shape[1] == 0:  # every direction pinned: the body stays where the pins hold it
            rec = StepStats(0, True, 0.0)
            self.stats.steps.append(rec)
            state_out.V_prev = Vn
            state_out.Z = np.zeros_like(Zn)
            state_out.V = np.zeros_like(Vn)
            return rec
        Z = sys_.project(self.initial_guess(state_in, ctx.Zpred, h))
        reuse = bool(cfg.hessian_reuse)
        # Newton matrix assembled at the current Z (also when the damping changed since the last one)
        fresh = not reuse or nm.H_free is None or nm.H_gh != ctx.gh
        if fresh:
            nm.assemble(Z, ctx.gh)
        e, g, _ = pot.energy(Z, ctx, order=1)
        if not fresh and sys_.n_clusters:
            nm.warp()  # to the rotations at the Newton start (its F is in the elastic term's scratch)
        e0 = e
        gr = reduced(g)
        gnorm = float(np.sqrt(gr @ gr))
        tol2 = (cfg.tol * sys_.scale_len) ** 2 * sys_.mtot  # |update|_M^2 below this: converged
        energy_norm = cfg.converge_norm == "energy"
        trace = [e] if record_energy else None
        converged = False
        halvings = 0
        it = 0
        prev_m2 = None  # |s|_M^2 of the last accepted update
        # Secant pairs (s, y) on the lagged matrix. Without a floor every step minimises the same
        # function up to linear terms (kinetic M/h^2 and pins are fixed quadratics, Psi is the
        # same) plus the damping term, whose metric moves with F_n, so the pairs of earlier steps
        # remain (nearly) curvature samples of this step's energy and are carried over; with a
        # floor (contact set, lagged friction) they are not.
        n_free = gr.size
        # carried only under the same Newton matrix and quadratic terms as when taken
        hist, carry_key = self._secant_carry
        if pot.floor is not None or carry_key != (nm.version, ctx.quad_key):
            hist = nm.secant_history(ctx, n_free)
        hist_version = nm.version
        for it in range(1, cfg.max_iter + 1):
            if hist_version != nm.version:  # a new Newton matrix: old secant pairs describe the old one
                hist, hist_version = nm.secant_history(ctx, n_free), nm.version
            d = nm.direction(gr, ctx, Z, hist)
            slope = float(gr @ d)
            if not math.isfinite(slope):
                raise Diverged("non-finite Newton direction")
            if slope >= 0:  # not a descent direction (cannot happen with PSD H); use -g
                d = -gr
                slope = -float(gr @ gr)
            d3 = d.reshape(3, -1)
            if energy_norm:  # h^2 d^T A d (A the Newton model: M/h^2 + stiffness), the Newton decrement
                step_m2 = -h * h * slope
            else:
                step_m2 = float(np.vdot(d3 @ Mf, d3))  # |dZ|_M^2 (mass-weighted squared update)
            if not (math.isfinite(step_m2) and step_m2 >= 0):
                raise Diverged(f"the Newton update's squared norm is {step_m2:.3g} (a mass matrix or Newton "
                               "matrix that is not positive definite)")
            # distance of Z to the minimiser: |d| alone with an accurate matrix; with a lagged one the
            # iterates converge linearly at the observed rate rho = |d_k| / |s_(k-1)|, and the rest
            # of the path is ~|d_k| / (1 - rho) (a lagged matrix from before a large rotation gives
            # rho ~ 0.9: stopping at |d| < tol there left 10-15 % velocity errors after 30 steps)
            est2 = step_m2
            if prev_m2 is not None:
                rho = min(math.sqrt(step_m2 / prev_m2), 0.95) if prev_m2 > 0 else 0.95
                est2 = step_m2 / (1.0 - rho) ** 2
            if est2 < tol2:  # the estimated RMS distance to the step's minimiser is below tol
                converged = True
                break
            dZ = d3 if B is None else d3 @ Bt
            alpha = 1.0
            while True:
                Zt = Z + alpha * dZ
                trial = pot.energy(Zt, ctx, order=1)  # the gradient costs ~1 GEMM more than the energy
                et = trial[0]
                if math.isfinite(et) and et <= e + 1e-4 * alpha * slope + 1e-14 * abs(e):
                    break
                alpha *= 0.5
                halvings += 1
                if alpha < 1e-10:
                    break
            if alpha < 1e-10:
                if not fresh:  # the lagged direction failed: retry with the Hessian at Z
                    nm.assemble(Z, ctx.gh)
                    fresh = True
                    continue
                # no decrease possible: at the minimum up to round-off (the predicted decrease -slope / 2
                # below what the energy resolves, or a tiny update)
                converged = step_m2 < 1e6 * tol2 or -slope <= 2.0 * (pot.roundoff_energy() + 1e-14 * abs(e))
                break
            prev_m2 = alpha * alpha * step_m2 if math.isfinite(alpha * alpha * step_m2) else None
            gr_t = reduced(trial[1])
            if cfg.lbfgs > 0:
                s_k = alpha * d
                y_k = gr_t - gr
                if float(s_k @ y_k) > 1e-12 * float(np.sqrt((s_k @ s_k) * (y_k @ y_k))):
                    hist.add(s_k, y_k)
            Z = Zt
            e, g, _ = trial
            gr = gr_t
            fresh = False
            gn = float(np.sqrt(gr @ gr))
            # reassemble here when an iteration made the gradient norm grow by refresh_ratio, or once
            # a step has taken refresh_iter iterations (the quasi-Newton model is not catching up)
            if not reuse or gn > cfg.refresh_ratio * gnorm or it % cfg.refresh_iter == 0:
                nm.assemble(Z, ctx.gh)
                fresh = True
            gnorm = gn
            if trace is not None:
                trace.append(e)
            if not math.isfinite(e):
                raise Diverged("non-finite step energy")
        if not np.isfinite(Z).all():
            raise Diverged("non-finite DOFs")
        # |x_i - X_i| = |Z h_i| <= |Z|_F max_i |h_i|: the exact check only when the bound fails
        if np.sqrt(np.vdot(Z, Z)) * sys_.h_max > cfg.max_extent * sys_.scale_len:
            ext = np.abs(sys_.positions(Z) - sys_.X).max()
            if ext > cfg.max_extent * sys_.scale_len:
                raise Diverged(f"state left {cfg.max_extent:g} x the body size (|dx| = {ext:.3g} m)")
        if cfg.energy_guard == "step":
            self._check_step_energy(Zn, Z, e, ctx, tol2, h)
        rec = StepStats(it, converged, e0 - e, halvings)
        self.stats.steps.append(rec)
        self._secant_carry = (hist, (hist_version, ctx.quad_key))
        if trace is not None:
            self.stats.energy_traces.append(trace)
        state_out.V = (Z - Zn) / h
        state_out.Z = Z
        state_out.V_prev = Vn
        return rec
