"""The backward-Euler incremental potential of the reduced solver, term by term.

A step of length h from (Z_n, V_n) minimises

    E(Z) = 1/(2h^2) |Z - Z_n - h V_n|^2_M + s sum_c vol_c W(F_c(Z)) - <F_ext, Z>
           + gamma/(2h) sum_c D'_c(F_c(Z), F_c(Z_n))           (strain-rate damping)
           + c_fix/(2h^2) sum_{i fixed} m_i |Z h_i|^2          (residual fixed-point penalty)
           + c_fix/(2h^2) sum_{i slide} m |(I - d d^T) Z h_i|^2  (a prismatic joint, if any)
           + floor penalty c_floor/(2h^2) m_i max(0, z_f - x_iz)^2 + lagged friction

with |X|^2_M = sum_a X_a M X_a^T, M the reduced mass matrix and F_ext = sum_i (m_i g + f_i) h_i^T
(:mod:`gdgen.sim.system`). Terms: :class:`QuadraticTerms` (kinetic + fixed penalty + load, exact
quadratic in Z), :class:`gdgen.sim.elastic.ElasticTerm` (elastic + damping), :class:`FloorContact`
(penalty per sample point, stiffness relative to mass so the static penetration is
g h^2 / c_floor, with Huber-smoothed Coulomb friction mu lambda_n f(|u_T|) using the normal force
lambda_n from the start of the step, lagged as in IPC). :class:`IncrementalPotential` sums them
for a :class:`StepContext`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gdgen.sim.config import SolverConfig
from gdgen.sim.elastic import ElasticTerm
from gdgen.sim.system import ReducedSystem, point_basis


@dataclass
class StepContext:
    """The constants of one step (valid until the next :meth:`IncrementalPotential.make_context`:
    the damping reference F_n lives in the elastic term's buffers).

    h (s) step; Zpred (3,K) = Z_n + h V_n; gh (1/s) = gamma / h (0 undamped); the quadratic part
    1/2 w^T A w + r^T w + c in w = Z - Zpred: A (3K,3K), r (3K,), c (J); A_free (3r,3r) = A in the
    free coordinates and quad_key its cache key; with a floor, x_start (N,3) m and lam_n (N,) N
    at Z_n (else None)."""

    h: float
    Zpred: np.ndarray
    gh: float
    A: np.ndarray
    A_free: np.ndarray
    quad_key: tuple
    r: np.ndarray
    c: float
    x_start: np.ndarray | None = None
    lam_n: np.ndarray | None = None


class QuadraticTerms:
    """Kinetic and fixed-penalty terms: I3 x M/h^2 (+ I3 x c_fix M_fix/h^2 with pins), cached
    per (h, c_fix) and, with the free-coordinate copy the Newton matrix adds to, per gamma / h."""

    def __init__(self, system: ReducedSystem, cfg: SolverConfig):
        self.system = system
        self.cfg = cfg
        self._kron_key = None  # (h, c_fix) of the cached blocks
        self._quad_key = None  # (h, c_fix, gamma / h) of the cached quadratic-term matrix

    def blocks(self, h: float):
        """(I3 x M/h^2, I3 x c_fix/h^2 M_fix): constant per (h, c_fix), built once (np.kron of
        108 x 108 blocks was ~10 % of a lagged-Hessian step)."""
        key = (h, self.cfg.c_fix)
        if self._kron_key != key:
            I3 = np.eye(3)
            sys_ = self.system
            fix = np.kron(I3, self.cfg.c_fix / h**2 * sys_.dofs.M_fix)
            if sys_.P_slide is not None:  # a prismatic joint's off-slide motion, same stiffness
                fix = fix + self.cfg.c_fix / h**2 * sys_.P_slide
            self._kron = (np.kron(I3, sys_.M / h**2), fix)
            self._kron_key = key
        return self._kron

    def matrix(self, h: float, gh: float):
        """(A (3K,3K), A in free coordinates (3r,3r), key): gamma / h is in the key because the
        Newton matrix (and so its cached factor and the carried secant pairs, keyed on this)
        contains the damping's lagged part."""
        key = (h, self.cfg.c_fix, gh)
        if self._quad_key != key:
            kin, fix = self.blocks(h)
            sys_ = self.system
            self._quad, self._quad_key = (kin + fix if sys_.has_pins else kin.copy()), key
            if sys_.identity_basis or self.cfg.basis != "mass":
                self._A_free = sys_.to_free(self._quad)
            else:
                # the kinetic block from the factor-based M_free (B^T M B through the explicit M
                # loses ~ eps |M| |B|^2 when the model's mass matrix is ill-conditioned)
                self._A_free = np.kron(np.eye(3), sys_.M_free / h**2)
                if sys_.has_pins:
                    self._A_free = self._A_free + sys_.to_free(fix)
        return self._quad, self._A_free, self._quad_key


class FloorContact:
    """Floor z = ``floor.z`` (m) with Coulomb friction ``floor.friction``: penalty c_floor/h^2 x
    mass per sample point and Huber-smoothed friction (velocity ``friction_eps`` m/s) with the
    normal force lagged to the step start."""

    def __init__(self, system: ReducedSystem, floor, cfg: SolverConfig):
        self.system = system
        self.floor = floor
        self.cfg = cfg

    def terms(self, Z, x_start, lam_n, order, h):
        """Floor penalty + lagged friction at Z (3,K): energy (J), grad (3,K), Hessian (3K,3K) or
        None for orders not asked."""
        sys_ = self.system
        zf, mu_f = float(self.floor.z), float(self.floor.friction)
        kc = self.cfg.c_floor / h**2
        x = sys_.positions(Z)
        d = zf - x[:, 2]
        e = 0.0
        gx = np.zeros_like(x)
        Hd = np.zeros((len(x), 3, 3))
        pen = d > 0
        if pen.any():
            k = kc * sys_.mass[pen]
            e += float(0.5 * np.sum(k * d[pen] ** 2))
            gx[pen, 2] -= k * d[pen]
            Hd[pen, 2, 2] += k
        act = lam_n > 0
        if act.any() and mu_f > 0:
            eps = self.cfg.friction_eps * h
            u = (x[act] - x_start[act])[:, :2]
            s = np.linalg.norm(u, axis=1)
            c = mu_f * lam_n[act]
            quad = s < eps
            e += float(np.sum(np.where(quad, c * s**2 / (2 * eps), c * (s - eps / 2))))
            sd = np.maximum(s, 1e-300)
            gu = np.where(quad[:, None], c[:, None] * u / eps, c[:, None] * u / sd[:, None])
            gx[act, :2] += gu
            uh = u / sd[:, None]
            Hq = np.where(quad[:, None, None], (c / eps)[:, None, None] * np.eye(2)[None],
                          (c / sd)[:, None, None] * (np.eye(2)[None] - uh[:, :, None] * uh[:, None, :]))
            Hd[np.flatnonzero(act)[:, None, None], np.arange(2)[None, :, None], np.arange(2)[None, None, :]] += Hq
        if order == 0:
            return e, None, None
        g = gx.T @ sys_.hbasis
        if order < 2:
            return e, g, None
        hb = sys_.hbasis
        sel = np.flatnonzero(np.abs(Hd).sum((1, 2)) > 0)
        K = sys_.K
        if len(sel) == 0:
            return e, g, np.zeros((3 * K, 3 * K))
        hs = hb[sel]
        Hs = np.zeros((3, K, 3, K))
        for a in range(3):
            for c in range(3):
                wac = Hd[sel, a, c]
                if np.any(wac):
                    Hs[a, :, c, :] = (hs * wac[:, None]).T @ hs   # sum_n h_n H_n[a,c] h_n^T
        return e, g, Hs.reshape(3 * K, 3 * K)

    def normal_force(self, Z: np.ndarray, h: float) -> np.ndarray:
        """lambda_n (N,) N: floor penalty force magnitude per sample point at Z (3,K)."""
        sys_ = self.system
        d = float(self.floor.z) - sys_.positions(Z)[:, 2]
        return np.where(d > 0, self.cfg.c_floor / h**2 * sys_.mass * d, 0.0)


class JointStop:
    """A joint's observed stop (``stop_*`` of the model's joint anchors, :func:`gdgen.fit.anchors.
    observed_stop`; ``SolverConfig.joint_limits``): s(Z) = d . Z hbar, the travel along d of the
    part's centroid (hbar (K,) the mean point basis of its points), penalised outside [s_lo,
    s_hi] m like a floor contact, c_floor/h^2 x the part's mass m: 1/2 c_floor/h^2 m ((s -
    s_hi)_+^2 + (s_lo - s)_+^2) (the pins' stiffness c_fix made impacts at the stop end steps
    with an energy gain: Newton does not reach the minimiser within max_iter)."""

    def __init__(self, system: ReducedSystem, cfg: SolverConfig):
        a = system.model.joint_anchors
        d = np.asarray(a["stop_direction"], float)
        self.d = d / np.linalg.norm(d)
        hs = point_basis(np.asarray(a["stop_points"], float), np.asarray(a["stop_w"], float))
        self.hbar = np.concatenate([hs.mean(0), np.zeros(system.K - hs.shape[1])])
        self.lo, self.hi = (float(x) for x in np.asarray(a["stop_range"], float))
        self.m = float(system.mass.mean()) * len(hs)
        self.cfg = cfg

    def terms(self, Z, x_start, lam_n, order, h):
        """Energy (J), grad (3,K), Hessian (3K,3K) (None for orders not asked) at Z (3,K)."""
        s = float(self.d @ Z @ self.hbar)
        over = s - self.hi if s > self.hi else (s - self.lo if s < self.lo else 0.0)
        k = self.cfg.c_floor / h**2 * self.m
        e = 0.5 * k * over * over
        if order == 0:
            return e, None, None
        g = k * over * np.outer(self.d, self.hbar)
        if order < 2:
            return e, g, None
        H = np.kron(np.outer(self.d, self.d), np.outer(self.hbar, self.hbar)) * (k if over != 0.0 else 0.0)
        return e, g, H


class Contacts:
    """The non-quadratic penalties, summed: the floor (:class:`FloorContact`) and a joint's
    observed stop (:class:`JointStop`), either may be None; the Newton matrix adds their
    Hessian at Z like the floor's."""

    def __init__(self, floor: FloorContact | None, limit: JointStop | None):
        self.contact = floor
        self.limit = limit

    def terms(self, Z, x_start, lam_n, order, h):
        e, g, H = 0.0, None, None
        for t in (self.contact, self.limit):
            if t is None:
                continue
            e_t, g_t, H_t = t.terms(Z, x_start, lam_n, order, h)
            e += e_t
            g = g_t if g is None else (g if g_t is None else g + g_t)
            H = H_t if H is None else (H if H_t is None else H + H_t)
        return e, g, H

    def normal_force(self, Z, h):
        """The floor's lambda_n (N,) N (zeros without a floor)."""
        if self.contact is None:
            return np.zeros(0)
        return self.contact.normal_force(Z, h)


class IncrementalPotential:
    """Sum of the step's terms: :meth:`make_context` fixes a step, :meth:`energy` evaluates it."""

    def __init__(self, system: ReducedSystem, elastic: ElasticTerm, floor, cfg: SolverConfig):
        self.system = system
        self.elastic = elastic
        self.cfg = cfg
        self.quadratic = QuadraticTerms(system, cfg)
        contact = None if floor is None else FloorContact(system, floor, cfg)
        anchors = getattr(system.model, "joint_anchors", None)
        limit = (JointStop(system, cfg) if cfg.joint_limits and anchors is not None
                 and anchors.get("stop_range") is not None else None)
        # floor and joint range: terms whose Hessian changes with Z (the Newton matrix adds it)
        self.floor = None if contact is None and limit is None else Contacts(contact, limit)

    def make_context(self, Zn: np.ndarray, Vn: np.ndarray, Fext: np.ndarray, h: float) -> StepContext:
        """The constants of a step of length h (s) from Z_n, V_n (3,K) under the load F_ext (3,K)
        N: predictor Zpred = Z_n + h V_n, the quadratic part 1/2 w^T A w + r^T w + c in
        w = Z - Zpred with A = I3 x M/h^2 + I3 x c_fix M_fix/h^2, r = A_fix Zpred - F_ext and c
        its value at w = 0; with damping (``cfg.damping`` gamma > 0), F at Z_n into the elastic
        term's damping reference and gh = gamma / h."""
        Zpred = Zn + h * Vn
        gamma = float(self.cfg.damping)
        gh = gamma / h if gamma > 0 else 0.0
        if gamma > 0:
            self.elastic.set_step_start(Zn, gh)
        A, A_free, key = self.quadratic.matrix(h, gh)
        zp = Zpred.ravel()
        r = -np.asarray(Fext, np.float64).ravel()
        c = float(r @ zp)
        if self.system.has_pins:
            fz = self.quadratic.blocks(h)[1] @ zp
            r = r + fz
            c += 0.5 * float(zp @ fz)
        ctx = StepContext(h=h, Zpred=Zpred, gh=gh, A=A, A_free=A_free, quad_key=key, r=r, c=c)
        if self.floor is not None:
            ctx.x_start = self.system.positions(Zn)
            ctx.lam_n = self.floor.normal_force(Zn, h)
        return ctx

    def energy(self, Z: np.ndarray, ctx: StepContext, order: int = 2):
        """Total incremental potential at Z (3,K) for the step ``ctx``: energy (J), gradient (3,K)
        N for order >= 1, exact-at-Z PSD Hessian (3K,3K) for order 2.

        The kinetic and fixed-point terms are quadratic in Z with a Hessian A that is constant per
        (h, c_fix), evaluated as 1/2 w^T A w + r^T w + c in w = Z - Zpred (centred at the
        predictor, where w is the step's small correction): one (3K,3K) mat-vec. The damping
        dissipation is summed over the cubature points with the elastic energy, in the same launch."""
        w = (Z - ctx.Zpred).ravel()
        Aw = ctx.A @ w
        damped = ctx.gh > 0
        e_el, g_el, H_el = self.elastic.evaluate(Z, order, damped=damped)
        e = 0.5 * float(w @ Aw) + float(ctx.r @ w) + ctx.c + e_el
        g = None
        if order >= 1:
            g = (Aw + ctx.r).reshape(3, -1) + g_el
        H = None
        if order >= 2:
            H = ctx.A + H_el
            if damped:
                H = H + self.elastic.damping_hessian(Z, ctx.gh)
        if self.floor is not None:
            e_f, g_f, H_f = self.floor.terms(Z, ctx.x_start, ctx.lam_n, order, ctx.h)
            e += e_f
            if order >= 1:
                g = g + g_f
            if order >= 2:
                H = H + H_f
        return e, g, H

    def roundoff_energy(self) -> float:
        """Round-off floor (J) of an elastic-energy difference: the energy density's terms are
        O(modulus x strain) and cancel to O(modulus x strain^2), so a sum over the cubature points
        carries an absolute error ~ eps sum_c vol_c (mu + |lam| + |alpha|); 64 eps x that sum (J)."""
        el = self.elastic
        mod = el.mu + np.abs(el.lam) + np.abs(el.alpha).sum(1)
        return 64.0 * np.finfo(float).eps * float(self.system.cvol @ mod)

    def penalty_energy(self, Z: np.ndarray, h: float) -> float:
        """Energy (J) the fixed-point and floor penalties store at Z (3,K) for steps of h (s):
        c_fix/(2h^2) |Z|^2_(M_fix) + c_floor/(2h^2) sum_i m_i max(0, z_f - x_iz)^2 (no friction)."""
        e = 0.0
        if self.system.has_pins:
            e += 0.5 * self.cfg.c_fix / h**2 * float(np.sum((Z @ self.system.dofs.M_fix) * Z))
            if self.system.P_slide is not None:
                z = Z.ravel()
                e += 0.5 * self.cfg.c_fix / h**2 * float(z @ (self.system.P_slide @ z))
        if self.floor is not None and self.floor.contact is not None:
            d = float(self.floor.contact.floor.z) - self.system.positions(Z)[:, 2]
            pen = d > 0
            e += float(0.5 * self.cfg.c_floor / h**2 * np.sum(self.system.mass[pen] * d[pen] ** 2))
        if self.floor is not None and self.floor.limit is not None:
            e += self.floor.limit.terms(Z, None, None, 0, h)[0]
        return e

    def mechanical_energy(self, Z: np.ndarray, V: np.ndarray, Fext: np.ndarray) -> float:
        """1/2 |V|^2_M + elastic energy - <F_ext, Z> (J) for Z, V (3,K) and F_ext (3,K) N; floor
        and fixed penalties excluded."""
        return (0.5 * float(np.sum((V @ self.system.M) * V)) + self.elastic.evaluate(Z, order=0)[0]
                - float(np.sum(Fext * Z)))
