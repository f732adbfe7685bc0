"""Taichi spring-mass solver: nodes, springs, symplectic Euler, autodiff.

Model (SI units, z up). A nodes with rest positions ``X0`` (A,3) m and masses ``m`` (A,) kg
are joined by E springs (a,b) with rest length ``L0`` (E,) m. Spring e has stiffness
``k_e = exp((theta_k[a] + theta_k[b]) / 2)`` N/m and a dashpot
``c_e = exp((theta_c[a] + theta_c[b]) / 2)`` N s/m (per-node log parameters, geometric mean
per spring). The force on node a from spring e (d = x_b - x_a, n = d/|d|) is

    f_e = (k_e (|d| - L0_e) + c_e (v_b - v_a) . n) n,         f_b = -f_e.

Time integration is semi-implicit (symplectic) Euler with ``n_sub`` substeps per frame:

    v' = (v + h (f(x, v) + f_ext) / m + h g) * exp(-drag h),    x' = x + h v'.

Pinned nodes keep x = X0, v = 0. An optional ground plane z = floor_z (only compiled in
when the scene has a floor) stops penetration: a node whose predicted z falls below it
with v_z < 0 gets v_z <- -e v_z (restitution e) and its tangential velocity reduced by a
Coulomb impulse mu (1 + e) |v_z| (clamped at zero); its position moves with the old
velocity up to the time of impact toi = (floor_z - z) / v_z and with the new one for the
rest of the substep (difftaichi's TOI trick: without it the position is discontinuous in
the parameters at contact events and the gradient misses d(toi)/d(theta)); z is finally
clamped to the plane (bodies starting below it).

Kernels. The kernels take per-spring k, c arrays (computed on the host once per rollout,
so no exp() runs per substep). ``_run`` integrates a whole rollout in ONE launch with a
serial outer loop (kernel launches cost 0.1-0.5 ms each on a loaded CPU, the physics of a
substep with a few thousand springs costs tens of microseconds). ``_substep`` is one
substep with three parallel loops, written to obey Taichi's autodiff rules.

Differentiation: the default backward is ``_adjoint``, a hand-written reverse pass of the
fused forward (one launch per call, serial). It needs the primal state (x, v, f) of every
substep. With ``checkpoint=True`` (the default) ``simulate(store=True)`` keeps only the
frame states (x, v) (T, A), and ``backward`` recomputes each frame's substeps from its
checkpoint (the same ``_run`` kernel, so the recomputed states are the forward's bit for
bit), last frame first, into an (n_sub+1, A) tape, and runs the adjoint over them: one
extra forward pass for memory 48 T A + 72 (n_sub+1) A bytes instead of 72 S A (S = frames
* substeps per frame; 2000 points, 330 nodes, 50 frames at 160 substeps: 0.8 + 3.8 MB
instead of 186 MB, and the substep halvings of the divergence recovery no longer double
a whole-rollout tape). ``checkpoint=False`` keeps every substep in (S+1, A) ndarrays (same
gradient bit for bit; the tests check it). ``fused=False`` instead runs ``_substep`` per
substep and differentiates it with Taichi's reverse-mode autodiff (``_substep.grad`` in
reverse order, what ``ti.ad.Tape`` does; a whole-rollout tape with gradient arrays, 144 S A
bytes). The tests check the paths against each other and against central finite
differences. The loss gradient w.r.t. the recorded frame positions is injected at the
frame substeps, so any loss computable in NumPy (L2, Chamfer) can drive it; the chain rule
to the per-node log parameters, dL/dtheta_a = sum_{e ni a} k_e/2 dL/dk_e, is done on the
host.

Public API (used directly, without a Scene or fitting; SI units, A nodes, E springs):
``SpringSystem(rest (A,3) m, mass (A,) kg, pinned (A,) bool, springs (E,2) int,
rest_len (E,) m)`` (``network.make_springs`` builds k-nearest springs), ``Contact(z m,
friction, restitution)`` or None, ``SpringMassSolver(system, contact, drag 1/s)`` and
``simulate(theta_k (A,), theta_c (A,), x0 (A,3) m, v0 (A,3) m/s, gravity (3,) m/s^2,
fext (A,3) N, n_frames, frame_dt s, n_sub) -> (X, V) (n_frames, A, 3)`` with per-node log
stiffness / log damping (a uniform stiffness k: ``theta_k = log(k)`` everywhere);
``system.energy(...)`` (J); :func:`lattice_young_modulus` converts a lattice's spring
stiffness to a continuum Young's modulus.

Stability: symplectic Euler is stable for h * omega_max < 2. We bound omega_max^2 by the
Gershgorin bound max_j 2 sum_{e ni j} k_e / m_j and add the dashpot rate
gamma = max_j 2 sum c_e / m_j, and pick h = cfl * 2 / (omega_max + gamma).
"""


import math
from dataclasses import dataclass

import numpy as np

import taichi as ti

from gdcore.methods import Diverged
from gdcore.runtime import current_arch, ensure_init

vec3 = ti.types.vector(3, ti.f64)

#: the per-substep autodiff kernel runs its loops serially on CPU (a few thousand springs
#: take microseconds, far less than waking a thread pool three times per substep); set
#: from the Taichi arch when the first solver is made, before any kernel compiles
SERIAL = True

_ND_V2 = ti.types.ndarray(dtype=vec3, ndim=2)
_ND_V1 = ti.types.ndarray(dtype=vec3, ndim=1)
_ND_F1 = ti.types.ndarray(dtype=ti.f64, ndim=1)
_ND_I2 = ti.types.ndarray(dtype=ti.i32, ndim=2)


@ti.func
def _spring_force(xa, xb, va, vb, L0, k, c):
    """Force on node a (N) of one spring k (N/m) + dashpot c (N s/m)."""
    d = xb - xa
    length = ti.sqrt(d.dot(d) + 1e-30)
    n = d / length
    return (k * (length - L0) + c * (vb - va).dot(n)) * n


@ti.func
def _advance(xo, vo, fj, im, gx, gy, gz, h, drag_factor, floor_z, friction, restitution, has_floor: ti.template()):
    """One symplectic Euler update of one node -> (x', v'); im = 1/m (0 = pinned)."""
    xn = xo
    vn = ti.Vector([0.0, 0.0, 0.0])
    if im > 0.0:
        g = ti.Vector([gx, gy, gz])
        vt = (vo + h * (fj * im + g)) * drag_factor
        vn = vt
        xn = xo + h * vt
        if ti.static(has_floor):
            # branch-free so reverse mode sees straight-line code. Contact is resolved at the
            # time of impact toi inside the substep (difftaichi's TOI trick): the position is
            # then continuous in the parameters and its gradient includes d(toi)/d(theta).
            vz = -vt[2]
            r = ti.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + 1e-24)
            sc = ti.max(0.0, 1.0 - friction * (1.0 + restitution) * vz / r)
            hit = (xo[2] + h * vt[2] < floor_z) and (vt[2] < 0.0)
            vr = ti.Vector([vt[0] * sc, vt[1] * sc, restitution * vz])
            toi = ti.min(ti.max((floor_z - xo[2]) / ti.min(vt[2], -1e-12), 0.0), h)
            xr = xo + toi * vt + (h - toi) * vr
            vn = ti.select(hit, vr, vt)
            xn = ti.select(hit, xr, xn)
            xn = ti.Vector([xn[0], xn[1], ti.max(xn[2], floor_z)])
    return xn, vn


@ti.kernel
def _substep(
    x: _ND_V2, v: _ND_V2, f: _ND_V2, src: ti.i32, dst: ti.i32, fs: ti.i32,
    ends: _ND_I2, rest_len: _ND_F1, ks: _ND_F1, cs: _ND_F1, inv_mass: _ND_F1, fext: _ND_V1,
    gx: ti.f64, gy: ti.f64, gz: ti.f64, h: ti.f64, drag_factor: ti.f64,
    floor_z: ti.f64, friction: ti.f64, restitution: ti.f64, has_floor: ti.template(),
):
    """One substep x[src] -> x[dst]; the kernel Taichi's autodiff differentiates."""
    # 1) first write of this substep's force slot: the external force (autodiff rule:
    #    later writes to it are atomic adds, reads come after the accumulation)
    ti.loop_config(serialize=SERIAL)
    for j in range(x.shape[1]):
        f[fs, j] = fext[j]
    # 2) spring + dashpot forces, accumulated atomically
    ti.loop_config(serialize=SERIAL)
    for e in range(ends.shape[0]):
        a = ends[e, 0]
        b = ends[e, 1]
        fe = _spring_force(x[src, a], x[src, b], v[src, a], v[src, b], rest_len[e], ks[e], cs[e])
        f[fs, a] += fe
        f[fs, b] -= fe
    # 3) symplectic Euler update (+ floor contact)
    ti.loop_config(serialize=SERIAL)
    for j in range(x.shape[1]):
        xn, vn = _advance(x[src, j], v[src, j], f[fs, j], inv_mass[j], gx, gy, gz, h, drag_factor,
                          floor_z, friction, restitution, has_floor)
        x[dst, j] = xn
        v[dst, j] = vn


@ti.kernel
def _run(
    x: _ND_V2, v: _ND_V2, f: _ND_V2, XF: _ND_V2, VF: _ND_V2, n_steps: ti.i32, n_sub: ti.i32, store: ti.template(),
    ends: _ND_I2, rest_len: _ND_F1, ks: _ND_F1, cs: _ND_F1, inv_mass: _ND_F1, fext: _ND_V1,
    gx: ti.f64, gy: ti.f64, gz: ti.f64, h: ti.f64, drag_factor: ti.f64,
    floor_z: ti.f64, friction: ti.f64, restitution: ti.f64, has_floor: ti.template(),
):
    """``n_steps`` substeps in ONE launch (serial; launches cost ~0.1-0.5 ms each on a busy
    CPU). store: x, v (S+1, A), f (S, A) keep every substep (for the adjoint); else they are
    (2, A)/(1, A) ping-pong buffers. Frames every ``n_sub`` substeps go to XF, VF (T, A)."""
    A = x.shape[1]
    E = ends.shape[0]
    ti.loop_config(serialize=True)
    for s in range(n_steps):
        src = s
        dst = s + 1
        fs = s
        if ti.static(not store):
            src = s % 2
            dst = 1 - s % 2
            fs = 0
        for j in range(A):
            f[fs, j] = fext[j]
        for e in range(E):
            a = ends[e, 0]
            b = ends[e, 1]
            fe = _spring_force(x[src, a], x[src, b], v[src, a], v[src, b], rest_len[e], ks[e], cs[e])
            # serial loop: plain load/store instead of (CAS-loop) f64 atomics
            f[fs, a] = f[fs, a] + fe
            f[fs, b] = f[fs, b] - fe
        frame = (s + 1) // n_sub
        at_frame = (s + 1) % n_sub == 0
        for j in range(A):
            xn, vn = _advance(x[src, j], v[src, j], f[fs, j], inv_mass[j], gx, gy, gz, h, drag_factor,
                              floor_z, friction, restitution, has_floor)
            x[dst, j] = xn
            v[dst, j] = vn
            if at_frame:
                XF[frame, j] = xn
                VF[frame, j] = vn


@ti.kernel
def _adjoint(
    x: _ND_V2, v: _ND_V2, f: _ND_V2, GX: _ND_V2, gx2: _ND_V2, gv2: _ND_V2, gf: _ND_V1,
    gks: _ND_F1, gcs: _ND_F1, n_steps: ti.i32, n_sub: ti.i32, s_lo: ti.i32, s_hi: ti.i32, init: ti.i32,
    ends: _ND_I2, rest_len: _ND_F1, ks: _ND_F1, cs: _ND_F1, inv_mass: _ND_F1,
    gx: ti.f64, gy: ti.f64, gz: ti.f64, h: ti.f64, drag_factor: ti.f64, floor_z: ti.f64, friction: ti.f64, restitution: ti.f64, has_floor: ti.template(),
):
    """Hand-written reverse pass of the stored substeps s_hi - 1, ..., s_lo (of ``n_steps``
    in the rollout) in ONE launch.

    x, v, f: the primal states of substeps s_lo.. (tape slot s - s_lo): the whole rollout
    (s_lo = 0, s_hi = n_steps) or one frame's substeps recomputed from its checkpoint.
    GX (T, A): dL/d(frame positions); gx2, gv2 (2, A): adjoint ping-pong of x, v (slot s % 2
    holds the adjoint of state s, carried from one call to the next); gf (A,): adjoint of
    the force slot; gks, gcs (E,): accumulated dL/dk_e, dL/dc_e; init != 0 first seeds the
    adjoint of the final state from GX (the call that starts the reverse pass).
    Mirrors :func:`_spring_force` and :func:`_advance` line by line (branch choices are
    taken from the stored primal state, as Taichi's autodiff does); checked against
    Taichi's autodiff of :func:`_substep` and finite differences in the tests."""
    A = x.shape[1]
    E = ends.shape[0]
    alpha = friction * (1.0 + restitution)
    ti.loop_config(serialize=True)
    for it in range(s_hi - s_lo + 1):
        if it == 0:
            if init != 0:
                for j in range(A):
                    gx2[n_steps % 2, j] = GX[n_steps // n_sub, j]
                    gv2[n_steps % 2, j] = ti.Vector([0.0, 0.0, 0.0])
        else:
            s = s_hi - it
            ls = s - s_lo  # tape slot of substep s
            src = s % 2
            dst = 1 - src
            for j in range(A):
                gx2[src, j] = ti.Vector([0.0, 0.0, 0.0])
                gv2[src, j] = ti.Vector([0.0, 0.0, 0.0])
                if s % n_sub == 0:
                    gx2[src, j] = GX[s // n_sub, j]
            # --- adjoint of the node update
            for j in range(A):
                gxn = gx2[dst, j]
                gvn = gv2[dst, j]
                im = inv_mass[j]
                gf[j] = ti.Vector([0.0, 0.0, 0.0])
                if im > 0.0:
                    xo = x[ls, j]
                    vo = v[ls, j]
                    g = ti.Vector([gx, gy, gz])
                    vt = (vo + h * (f[ls, j] * im + g)) * drag_factor
                    gxo = gxn
                    gvt = gvn + h * gxn
                    if ti.static(has_floor):
                        vz = -vt[2]
                        r = ti.sqrt(vt[0] * vt[0] + vt[1] * vt[1] + 1e-24)
                        sc = ti.max(0.0, 1.0 - alpha * vz / r)
                        hit = (xo[2] + h * vt[2] < floor_z) and (vt[2] < 0.0)
                        vr = ti.Vector([vt[0] * sc, vt[1] * sc, restitution * vz])
                        toi_raw = (floor_z - xo[2]) / ti.min(vt[2], -1e-12)
                        toi = ti.min(ti.max(toi_raw, 0.0), h)
                        xpre = xo + h * vt
                        if hit:
                            xpre = xo + toi * vt + (h - toi) * vr
                        gpre = gxn
                        if xpre[2] < floor_z:  # clamped: z' = floor_z
                            gpre[2] = 0.0
                        if hit:
                            # x' = xo + toi vt + (h - toi) vr(vt),  toi = (floor - xo_z) / vt_z
                            gtoi = 0.0
                            if toi_raw > 0.0 and toi_raw < h:
                                gtoi = gpre.dot(vt - vr)
                            gvr = gvn + (h - toi) * gpre
                            q = gvr[0] * vt[0] + gvr[1] * vt[1]
                            dsx = 0.0
                            dsy = 0.0
                            dsz = 0.0
                            if 1.0 - alpha * vz / r > 0.0:
                                dsx = alpha * vz * vt[0] / (r * r * r)
                                dsy = alpha * vz * vt[1] / (r * r * r)
                                dsz = alpha / r
                            gvt = ti.Vector([gvr[0] * sc + q * dsx, gvr[1] * sc + q * dsy,
                                             -restitution * gvr[2] + q * dsz])
                            gvt += toi * gpre
                            gvt[2] += gtoi * (-toi / vt[2])
                            gxo = gpre
                            gxo[2] += gtoi * (-1.0 / vt[2])
                        else:
                            gxo = gpre
                            gvt = gvn + h * gpre
                    gx2[src, j] = gx2[src, j] + gxo
                    gv2[src, j] = gv2[src, j] + drag_factor * gvt
                    gf[j] = drag_factor * h * im * gvt
                else:
                    gx2[src, j] = gx2[src, j] + gxn
            # --- adjoint of the springs
            for e in range(E):
                a = ends[e, 0]
                b = ends[e, 1]
                d = x[ls, b] - x[ls, a]
                length = ti.sqrt(d.dot(d) + 1e-30)
                n = d / length
                k = ks[e]
                c = cs[e]
                dv = v[ls, b] - v[ls, a]
                dvn = dv.dot(n)
                mag = k * (length - rest_len[e]) + c * dvn
                gfe = gf[a] - gf[b]
                gn = gfe.dot(n)
                gks[e] = gks[e] + (length - rest_len[e]) * gn
                gcs[e] = gcs[e] + dvn * gn
                gdv = c * gn * n
                gv2[src, b] = gv2[src, b] + gdv
                gv2[src, a] = gv2[src, a] - gdv
                gd = gn * (k * n + c * (dv - dvn * n) / length) + mag * (gfe - gn * n) / length
                gx2[src, b] = gx2[src, b] + gd
                gx2[src, a] = gx2[src, a] - gd


def lattice_young_modulus(k: float, a: float, shells: int = 3) -> float:
    """Young's modulus E_[100] (Pa) along a lattice axis of a simple-cubic lattice (spacing a,
    m) whose nodes are joined by springs of stiffness k (N/m) to their first ``shells``
    neighbour shells (1: the 6 edges, 2: + 12 face diagonals, 3: + 8 body diagonals).

    Bond sums (Cauchy-Born): C_ijkl = 1/(2 a^3) sum_b k |r_b|^2 n_i n_j n_k n_l, giving
    C11 = (1, 3, 13/3) k/a and C12 = (0, 1, 7/3) k/a for 1, 2, 3 shells, and
    E_[100] = (C11 - C12)(C11 + 2 C12) / (C11 + C12) = (1, 2.5, 2.7) k/a. The lattice is
    cubic, not isotropic: this is the modulus of a bar or beam along a lattice axis.
    """
    c11, c12 = {1: (1.0, 0.0), 2: (3.0, 1.0), 3: (13.0 / 3.0, 7.0 / 3.0)}[int(shells)]
    return (c11 - c12) * (c11 + 2 * c12) / (c11 + c12) * k / a


@dataclass
class SpringSystem:
    """Static spring network. rest (A,3) m, mass (A,) kg, pinned (A,) bool,
    springs (E,2) int node pairs, rest_len (E,) m."""

    rest: np.ndarray
    mass: np.ndarray
    pinned: np.ndarray
    springs: np.ndarray
    rest_len: np.ndarray

    @property
    def n_nodes(self) -> int:
        return len(self.rest)

    @property
    def n_springs(self) -> int:
        return len(self.springs)

    def spring_params(self, theta_k, theta_c):
        """Per-spring stiffness k (E,) N/m and dashpot c (E,) N s/m."""
        a, b = self.springs[:, 0], self.springs[:, 1]
        return np.exp(0.5 * (theta_k[a] + theta_k[b])), np.exp(0.5 * (theta_c[a] + theta_c[b]))

    def max_rates(self, theta_k, theta_c):
        """(omega_max bound rad/s, gamma_max 1/s) over free nodes (Gershgorin)."""
        k, c = self.spring_params(theta_k, theta_c)
        ks = np.zeros(self.n_nodes)
        cs = np.zeros(self.n_nodes)
        for col in (0, 1):
            np.add.at(ks, self.springs[:, col], k)
            np.add.at(cs, self.springs[:, col], c)
        free = ~self.pinned
        if not free.any():
            return 0.0, 0.0
        m = self.mass[free]
        return float(np.sqrt(np.max(2 * ks[free] / m))), float(np.max(2 * cs[free] / m))

    def energy(self, x, v, theta_k, gravity, fext):
        """Total mechanical energy (J) of states x, v (..., A, 3): kinetic + spring +
        gravity (-m g.x) + constant external force potential (-F.x). Dissipation (dashpots,
        drag, friction, inelastic floor) only lowers it."""
        k, _ = self.spring_params(theta_k, np.zeros(self.n_nodes))
        d = x[..., self.springs[:, 1], :] - x[..., self.springs[:, 0], :]
        ext = np.linalg.norm(d, axis=-1) - self.rest_len
        ke = 0.5 * np.einsum("a,...ai->...", self.mass, v * v)
        pe = 0.5 * np.sum(k * ext * ext, axis=-1)
        pg = -np.einsum("a,...ai,i->...", self.mass, x, np.asarray(gravity, float))
        pf = -np.einsum("ai,...ai->...", fext, x)
        return ke + pe + pg + pf


@dataclass
class Contact:
    """Ground plane z = z (m) with Coulomb friction mu and restitution e in [0,1]."""

    z: float = 0.0
    friction: float = 0.5
    restitution: float = 0.0


class SpringMassSolver:
    """Runs (and differentiates) the spring network of a :class:`SpringSystem`.

    ``contact=None`` means no floor: the contact code is not even compiled in.
    The one-launch kernels (``_run``, ``_adjoint``) are serial: right for a CPU; on a GPU use
    ``simulate(..., store=True, fused=False)`` (parallel per-substep kernel + Taichi autodiff)
    for large networks (not benchmarked here: no GPU was available).
    """

    def __init__(self, system: SpringSystem, contact: Contact | None = None, drag: float = 0.0,
                 cfl: float = 0.5, min_substeps: int = 1, max_substeps: int = 2000, max_halvings: int = 4,
                 checkpoint: bool = True):
        global SERIAL
        ensure_init(current_arch())  # join whatever arch the process chose (cpu by default)
        SERIAL = current_arch() == "cpu"
        self.sys = system
        self.contact = contact
        self.drag = float(drag)
        self.cfl = float(cfl)
        self.min_substeps = int(min_substeps)
        self.max_substeps = int(max_substeps)
        self.max_halvings = int(max_halvings)
        self.checkpoint = bool(checkpoint)  # fused store keeps frame states; backward recomputes substeps
        A = system.n_nodes
        self._ends = ti.ndarray(ti.i32, shape=(max(system.n_springs, 1), 2))
        self._rest_len = ti.ndarray(ti.f64, shape=(max(system.n_springs, 1),))
        if system.n_springs:
            self._ends.from_numpy(system.springs.astype(np.int32))
            self._rest_len.from_numpy(system.rest_len.astype(np.float64))
        self._n_springs = system.n_springs
        inv_m = np.where(system.pinned, 0.0, 1.0 / np.maximum(system.mass, 1e-300))
        self._inv_mass = ti.ndarray(ti.f64, shape=(A,), needs_grad=True)
        self._inv_mass.from_numpy(inv_m)
        self._fext = ti.ndarray(vec3, shape=(A,), needs_grad=True)
        E1 = max(system.n_springs, 1)
        self._ks = ti.ndarray(ti.f64, shape=(E1,), needs_grad=True)  # per-spring k (N/m)
        self._cs = ti.ndarray(ti.f64, shape=(E1,), needs_grad=True)  # per-spring c (N s/m)
        self._tape = None  # (x, v, f, S, n_sub, n_frames, args, mode) of the last stored run
        self._buffers = {}
        self.last_substeps = None

    # ------------------------------------------------------------------ helpers
    def stable_substeps(self, theta_k, theta_c, frame_dt: float) -> int:
        """Substeps per frame with h = cfl * 2 / (omega_max + gamma_max)."""
        w, gam = self.sys.max_rates(theta_k, theta_c)
        rate = w + gam
        if rate <= 0:
            return self.min_substeps
        n = math.ceil(frame_dt * rate / (2.0 * self.cfl))
        return int(min(max(n, self.min_substeps), self.max_substeps))

    def local_rates(self, theta_k, theta_c):
        """Per-node rate bound omega_j + gamma_j (1/s): sqrt(2 sum k / m_j) + 2 sum c / m_j."""
        k, c = self.sys.spring_params(theta_k, theta_c)
        ks = np.zeros(self.sys.n_nodes)
        cs = np.zeros(self.sys.n_nodes)
        for col in (0, 1):
            np.add.at(ks, self.sys.springs[:, col], k)
            np.add.at(cs, self.sys.springs[:, col], c)
        r = np.sqrt(2 * ks / self.sys.mass) + 2 * cs / self.sys.mass
        r[self.sys.pinned] = 0.0
        return r

    def project_stable(self, theta_k, theta_c, frame_dt: float, iters: int = 20):
        """Lower the log parameters of nodes whose local rate needs more than
        ``max_substeps`` (k by the squared excess, c by the excess) until all fit."""
        tk = np.array(theta_k, float)
        tc = np.array(theta_c, float)
        allowed = 2.0 * self.cfl * self.max_substeps / frame_dt
        for _ in range(iters):
            over = self.local_rates(tk, tc) / allowed
            bad = over > 1.0
            if not bad.any():
                break
            lo = np.log(over[bad]) + 1e-3
            tk[bad] -= 2 * lo
            tc[bad] -= lo
        return tk, tc

    def max_log_stiffness(self, frame_dt: float) -> float:
        """Largest uniform log k (N/m) that stays stable at ``max_substeps`` (no damping)."""
        deg = np.zeros(self.sys.n_nodes)
        for col in (0, 1):
            np.add.at(deg, self.sys.springs[:, col], 1.0)
        free = ~self.sys.pinned
        if not free.any() or self._n_springs == 0:
            return 30.0
        omega = 2.0 * self.cfl * self.max_substeps / frame_dt
        kmax = omega**2 * np.min(self.sys.mass[free] / (2 * np.maximum(deg[free], 1)))
        return float(np.log(kmax))

    def _args(self, theta_k, theta_c, gravity, fext, h):
        if self._n_springs:
            k, c = self.sys.spring_params(np.asarray(theta_k, np.float64), np.asarray(theta_c, np.float64))
            self._ks.from_numpy(k)
            self._cs.from_numpy(c)
            self._last_kc = (k, c)
        else:
            self._ks.fill(0.0)
            self._cs.fill(0.0)
        self._fext.from_numpy(np.asarray(fext, np.float64).reshape(-1, 3))
        c = self.contact
        g = np.asarray(gravity, float)
        return dict(
            ends=self._ends, rest_len=self._rest_len, ks=self._ks, cs=self._cs,
            inv_mass=self._inv_mass, fext=self._fext, gx=float(g[0]), gy=float(g[1]), gz=float(g[2]), h=float(h),
            drag_factor=float(np.exp(-self.drag * h)),
            floor_z=float(c.z) if c else 0.0, friction=float(c.friction) if c else 0.0,
            restitution=float(c.restitution) if c else 0.0, has_floor=c is not None,
        )

    # ------------------------------------------------------------------ forward
    def simulate(self, theta_k, theta_c, x0, v0, gravity, fext, n_frames: int, frame_dt: float,
                 n_sub: int | None = None, store: bool = False, fused: bool = True):
        """Integrate ``n_frames - 1`` frame intervals from (x0, v0) (A,3) m, m/s.

        gravity (3,) m/s^2, fext (A,3) N constant external force per node.
        Returns (X, V): (n_frames, A, 3) positions (m) and velocities (m/s), frame 0 = x0.
        ``store=True`` keeps what :meth:`backward` needs: the frame states (``checkpoint``,
        the default) or every substep. The substep count is ``n_sub`` or the stable choice;
        it is recorded in ``self.last_substeps``.
        ``fused=False`` launches the per-substep autodiff kernel instead of the one-launch
        :func:`_run` (same arithmetic; used for Taichi-autodiff gradients and as a check).
        """
        A = self.sys.n_nodes
        n_sub = int(n_sub or self.stable_substeps(theta_k, theta_c, frame_dt))
        h = frame_dt / n_sub
        S = (n_frames - 1) * n_sub
        args = self._args(theta_k, theta_c, gravity, fext, h)
        x0 = np.asarray(x0, np.float64)
        v0 = np.asarray(v0, np.float64).copy()
        v0[self.sys.pinned] = 0.0
        frames_only = store and fused and self.checkpoint  # the frame states are the tape
        full = store and not frames_only
        nx = S + 1 if full else 2
        ng = store and not fused
        x = self._buffer("x", (nx, A), ng)
        v = self._buffer("v", (nx, A), ng)
        f = self._buffer("f", (max(S, 1) if full else 1, A), ng)
        xs = np.zeros((nx, A, 3))
        xs[0] = x0
        vs = np.zeros((nx, A, 3))
        vs[0] = v0
        x.from_numpy(xs)
        v.from_numpy(vs)
        if fused:
            XF = self._buffer("XF", (n_frames, A))
            VF = self._buffer("VF", (n_frames, A))
            if S > 0:
                _run(x, v, f, XF, VF, S, n_sub, full, *self._pack(args))
            X = XF.to_numpy()
            V = VF.to_numpy()
            X[0], V[0] = x0, v0
        else:
            if not store:
                raise ValueError("fused=False needs store=True")
            for s in range(S):
                _substep(x, v, f, s, s + 1, s, *self._pack(args))
            X = x.to_numpy()[::n_sub]
            V = v.to_numpy()[::n_sub]
        mode = "frames" if frames_only else ("fused" if fused else "autodiff")
        if frames_only:
            x, v, f = X.copy(), V.copy(), None  # checkpoints (n_frames, A, 3) on the host
        self._tape = (x, v, f, S, n_sub, n_frames, args, mode) if store else None
        self.last_substeps = n_sub
        return X, V

    def tape_bytes(self) -> int:
        """Bytes the last ``simulate(store=True)`` keeps for :meth:`backward` (x, v, f f64)
        plus, with checkpoints, the one-frame tape the backward recomputes into (0 if none)."""
        if self._tape is None:
            return 0
        _, _, _, S, n_sub, n_frames, _, mode = self._tape
        A = self.sys.n_nodes
        if mode == "frames":
            return 48 * n_frames * A + 72 * (n_sub + 1) * A
        return 72 * (S + 1) * A * (2 if mode == "autodiff" else 1)

    def _buffer(self, name, shape, needs_grad=False, dtype=None, grow=False):
        """A reusable ndarray (Taichi does not hand freed ndarray memory back promptly, so a
        fit that allocated a fresh tape every iteration would grow by S*A*72 bytes each).
        ``grow``: any buffer of that name with at least ``shape[0]`` rows (and the same other
        dimensions) is returned, so a kernel that is told its row count reuses the largest."""
        key = (name, tuple(shape), bool(needs_grad))
        arr = self._buffers.get(key)
        if arr is None and grow:
            for k, a in self._buffers.items():
                if k[0] == name and k[2] == bool(needs_grad) and k[1][1:] == tuple(shape[1:]) and k[1][0] >= shape[0]:
                    return a
        if arr is None:
            # one live buffer per name: drop other shapes of it
            for k in [k for k in self._buffers if k[0] == name]:
                del self._buffers[k]
            arr = ti.ndarray(dtype or vec3, shape=tuple(shape), needs_grad=needs_grad)
            self._buffers[key] = arr
        return arr

    def _pack(self, args):
        return (args["ends"], args["rest_len"], args["ks"], args["cs"], args["inv_mass"], args["fext"],
                args["gx"], args["gy"], args["gz"], args["h"], args["drag_factor"],
                args["floor_z"], args["friction"], args["restitution"], args["has_floor"])

    def backward(self, dL_dX: np.ndarray):
        """Gradient (dL/dtheta_k, dL/dtheta_c) (A,), (A,) of a loss given dL/dX
        (n_frames, A, 3) for the frames of the last ``simulate(store=True)`` call, by
        reverse mode through every substep: the hand-written one-launch :func:`_adjoint`
        after a fused run, Taichi autodiff (``_substep.grad`` in reverse order, what
        ``ti.ad.Tape`` does) after ``fused=False``."""
        if self._tape is None:
            raise RuntimeError("backward() needs a preceding simulate(..., store=True)")
        x, v, f, S, n_sub, n_frames, args, mode = self._tape
        A = self.sys.n_nodes
        dL_dX = np.asarray(dL_dX, np.float64).reshape(n_frames, A, 3)
        if mode != "autodiff":
            GX = self._buffer("GX", (n_frames, A))
            GX.from_numpy(dL_dX)
            gx2 = self._buffer("gx2", (2, A))
            gv2 = self._buffer("gv2", (2, A))
            gf = self._buffer("gf", (A,))
            gks = self._buffer("gks", self._ks.shape, dtype=ti.f64)
            gcs = self._buffer("gcs", self._cs.shape, dtype=ti.f64)
            gks.fill(0.0)
            gcs.fill(0.0)
            rest = (args["ends"], args["rest_len"], args["ks"], args["cs"], args["inv_mass"], args["gx"], args["gy"],
                    args["gz"], args["h"], args["drag_factor"], args["floor_z"], args["friction"],
                    args["restitution"], args["has_floor"])
            if mode == "fused":
                _adjoint(x, v, f, GX, gx2, gv2, gf, gks, gcs, S, n_sub, 0, S, 1, *rest)
            elif S > 0:
                # frame k's substeps recomputed from its checkpoint (x, v)[k], then reversed
                lx = self._buffer("tape_x", (n_sub + 1, A), grow=True)
                lv = self._buffer("tape_v", (n_sub + 1, A), grow=True)
                lf = self._buffer("tape_f", (n_sub, A), grow=True)
                XF = self._buffer("tape_XF", (2, A))
                VF = self._buffer("tape_VF", (2, A))
                hx = np.zeros((lx.shape[0], A, 3))
                hv = np.zeros((lv.shape[0], A, 3))
                for k in reversed(range(n_frames - 1)):
                    hx[0], hv[0] = x[k], v[k]
                    lx.from_numpy(hx)
                    lv.from_numpy(hv)
                    _run(lx, lv, lf, XF, VF, n_sub, n_sub, True, *self._pack(args))
                    _adjoint(lx, lv, lf, GX, gx2, gv2, gf, gks, gcs, S, n_sub, k * n_sub, (k + 1) * n_sub,
                             int(k == n_frames - 2), *rest)
            return self._to_node(gks.to_numpy(), gcs.to_numpy())
        gx = np.zeros((S + 1, A, 3))
        gx[::n_sub] = dL_dX
        x.grad.from_numpy(gx)
        v.grad.fill(0.0)
        f.grad.fill(0.0)
        for arr in (self._ks, self._cs, self._inv_mass, self._fext):
            arr.grad.fill(0.0)
        for s in reversed(range(S)):
            _substep.grad(x, v, f, s, s + 1, s, *self._pack(args))
        return self._to_node(self._ks.grad.to_numpy(), self._cs.grad.to_numpy())

    def _to_node(self, gk_e, gc_e):
        """Chain rule k_e = exp((theta_a + theta_b)/2): dL/dtheta_a = sum_{e ni a} k_e/2 dL/dk_e."""
        ga = np.zeros(self.sys.n_nodes)
        gb = np.zeros(self.sys.n_nodes)
        E = self._n_springs
        if E:
            k, c = self._last_kc
            for col in (0, 1):
                np.add.at(ga, self.sys.springs[:, col], 0.5 * k * gk_e[:E])
                np.add.at(gb, self.sys.springs[:, col], 0.5 * c * gc_e[:E])
        return ga, gb

    def release(self):
        """Drop the stored tape and buffers (frees the S*A memory)."""
        self._tape = None
        self._buffers = {}

    # ------------------------------------------------------------------ safe run
    def check(self, X, V, theta_k, gravity, fext, x0_scale: float, blowup: float = 1.0) -> str | None:
        """None if the run is finite with no energy gain beyond ``blowup`` * E_scale, else why.

        Symplectic Euler's energy error oscillates at O(h) without drift and dissipation only
        removes energy, so a gain of the order of the scene's own energy scale
        E_scale = |E_0 - PE_0| + M |g| L + |F| L + E_kin,0 (L = ``x0_scale``) is a blow-up."""
        if not (np.isfinite(X).all() and np.isfinite(V).all()):
            return "non-finite state"
        E = self.sys.energy(X, V, theta_k, gravity, fext)
        M = float(self.sys.mass[~self.sys.pinned].sum())
        scale = (M * np.linalg.norm(gravity) * x0_scale + np.linalg.norm(np.sum(fext, 0)) * x0_scale
                 + abs(E[0]) * 1e-3 + 0.5 * float(np.sum(self.sys.mass[:, None] * V[0] ** 2)) + 1e-12)
        gain = float(np.max(E - E[0]))
        if gain > blowup * scale:
            return f"energy grew by {gain:.3g} J (scale {scale:.3g} J)"
        return None

    def simulate_safe(self, theta_k, theta_c, x0, v0, gravity, fext, n_frames, frame_dt, x0_scale,
                      store=False, n_sub=None, fused=True):
        """:meth:`simulate` with divergence recovery: on NaN/inf or energy blow-up the substep
        is halved (Spring-Gaus's recovery) up to ``max_halvings`` times, else :class:`Diverged`."""
        n_sub = int(n_sub or self.stable_substeps(theta_k, theta_c, frame_dt))
        why = None
        for _ in range(self.max_halvings + 1):
            X, V = self.simulate(theta_k, theta_c, x0, v0, gravity, fext, n_frames, frame_dt, n_sub, store,
                                 fused=fused or not store)
            why = self.check(X, V, theta_k, gravity, fext, x0_scale)
            if why is None:
                return X, V
            n_sub *= 2
        raise Diverged(f"spring-mass rollout diverged ({why}) even at {n_sub // 2} substeps per frame")
