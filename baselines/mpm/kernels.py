"""Taichi kernels of the 3D MLS-MPM solver (no orchestration here: see :mod:`mls_mpm`).

Moving Least Squares MPM (Hu et al. 2018) with APIC transfer and quadratic B-splines, the
scheme of Taichi's ``mpm3d`` example and of difftaichi's ``diffmpm``, written on
``ti.ndarray`` arguments so one compiled kernel serves every solver instance (no per-instance
recompilation, no global fields: ``ti.init`` is never called here).

Arrays (all float64, SI units):

- particle state buffers with a leading *slot* axis (S = 2 ping-pong slots for forward
  rollouts, S = n_steps + 1 for differentiable rollouts that keep every step):
  ``x, v`` (S,N) vec3 [m, m/s], ``C`` (S,N) mat3 [1/s] (APIC affine velocity),
  ``F`` (S,N) mat3 (deformation gradient);
- per-particle constants: ``mass`` (N,) kg, ``vol`` (N,) m^3, ``fext`` (N,) vec3 N,
  ``fixed`` (N,) i32, ``x_rest`` (N,) vec3 m;
- grid (nx,ny,nz): ``grid_mv`` vec3 momentum [kg m/s], ``grid_m`` mass [kg], ``grid_v``
  vec3 velocity [m/s], ``grid_fixed`` i32 (nodes held at zero velocity by fixed particles);
- P2G scratch: ``R`` (N,) mat3 polar factor, ``mom`` (N,) vec3 kg m/s, ``affine`` (N,) mat3 kg/s
  (see :func:`p2g_stress`); G2P scratch: ``v_g`` (N,) vec3 m/s, ``C_g`` (N,) mat3 1/s
  (see :func:`g2p_gather`);
- material ``E`` (1,) Pa and ``nu`` (1,): ndarrays so Taichi autodiff accumulates dL/dE, dL/dnu.

The substep is P2G -> ``grid_update`` -> G2P (with a floor in mode "contact", ``floor_contact``
first adds the floor's force to the external forces). Forward substeps run ``p2g_particle``
(F update, polar factor, stress: what each particle scatters), then on the CPU ``p2g_binned``
(grid clear and the B-spline scatter without atomics: particles binned, bins coloured) or
elsewhere ``clear_grid`` + ``p2g_scatter`` (atomic), ``grid_update`` and ``g2p``. The backward
substep recomputes the same with split kernels that each only read arrays they do not write
(Taichi's autodiff rule; difftaichi's recompute-in-backward scheme): ``p2g_deform``,
``polar_factor``, ``p2g_stress``, ``p2g_scatter``, ``grid_update``, ``g2p_gather``,
``g2p_advect``. Taichi's reverse mode differentiates the small per-particle and per-node ones;
the polar factor's adjoint is its closed form (:func:`polar_adjoint`) and the transfers'
adjoints are written out (:func:`p2g_scatter_adjoint`, :func:`g2p_gather_adjoint`). Fused and
split kernels call the same ``ti.func`` for each step of the math.

Kernels are small and the stencil loops of differentiated kernels are not unrolled, on
purpose: Taichi's compile time grows much faster than a kernel's size, its reverse mode's
most, and every fresh machine pays it (the fused P2G's reverse mode did not finish compiling
in 9 minutes; see docs/decisions.md).

Out-of-bounds safety: particle positions are clamped into the grid interior in ``g2p_advect``
(velocity component into the wall zeroed), and the scatter and the gather additionally clamp the
stencil base index, so no write can leave the grid even for NaN or huge positions.
"""


import taichi as ti  # kernels are defined here; Taichi is initialised by gdcore.runtime.ensure_init

FIXED_COROTATED = 0
NEO_HOOKEAN = 1
MODELS = {"fixed_corotated": FIXED_COROTATED, "neo_hookean": NEO_HOOKEAN}

vec3 = ti.types.vector(3, ti.f64)
mat3 = ti.types.matrix(3, 3, ti.f64)
PV = ti.types.ndarray(dtype=vec3, ndim=2)  # (slots, N) vec3
PM = ti.types.ndarray(dtype=mat3, ndim=2)  # (slots, N) mat3
CV = ti.types.ndarray(dtype=vec3, ndim=1)  # (N,) vec3
CM = ti.types.ndarray(dtype=mat3, ndim=1)  # (N,) mat3
CS = ti.types.ndarray(dtype=ti.f64, ndim=1)  # (N,) or (1,) scalars
CI = ti.types.ndarray(dtype=ti.i32, ndim=1)  # (N,) ints
GV = ti.types.ndarray(dtype=vec3, ndim=3)  # grid vec3
GS = ti.types.ndarray(dtype=ti.f64, ndim=3)  # grid scalar
GI = ti.types.ndarray(dtype=ti.i32, ndim=3)  # grid int

#: log(J) is evaluated at max(J, J_MIN) so an inverted element gives a large finite stress
J_MIN = 1e-6


@ti.func
def lame(E, nu):
    """Lame parameters (mu, lambda) [Pa] from Young's modulus E [Pa] and Poisson ratio nu."""
    return E / (2.0 * (1.0 + nu)), E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))


@ti.func
def stencil_base(Xp, n):
    """Lower stencil node index (vec3 i32) of grid coordinate Xp, clamped so base..base+2 is inside n."""
    base = ti.cast(ti.floor(Xp - 0.5), ti.i32)
    return ti.max(0, ti.min(base, n - 3))


#: scaled Newton iterations of the polar decomposition (quadratic convergence; 8 reach
#: machine precision for stretch ratios up to ~1e3)
POLAR_ITERS = 8


@ti.func
def polar_rotation(F):
    """Orthogonal polar factor R of F = R S by scaled Newton iteration (Higham 1986),

    R_{k+1} = (g R_k + R_k^{-T} / g) / 2, g = (|R_k^{-1}|_F / |R_k|_F)^(1/2).

    Forward only (:func:`polar_factor`); the gradient through R is the closed form
    :func:`polar_adjoint`, exact at convergence. For
    det F < 0 it returns the improper orthogonal factor (det R = -1); the volume term of
    the energy then pushes the element back. Near-singular F (|det F| < 1e-12) gives R = I.
    """
    R = F
    if ti.abs(F.determinant()) > 1e-12:
        for _ in ti.static(range(POLAR_ITERS)):
            # R^-T = cof(R) / det R (cofactor matrix), so |R^-1|_F = |cof|_F / |det R| and
            # R_{k+1} = g/2 R_k + 1/(2 g det R_k) cof(R_k): one division instead of an inverse + 9
            cof = ti.Matrix([[R[(i + 1) % 3, (j + 1) % 3] * R[(i + 2) % 3, (j + 2) % 3]
                              - R[(i + 1) % 3, (j + 2) % 3] * R[(i + 2) % 3, (j + 1) % 3]
                              for j in ti.static(range(3))] for i in ti.static(range(3))])
            det = R[0, 0] * cof[0, 0] + R[0, 1] * cof[0, 1] + R[0, 2] * cof[0, 2]
            g = ti.sqrt(ti.sqrt(cof.norm_sqr() / (det * det * R.norm_sqr())))
            R = (0.5 * g) * R + (0.5 / (g * det)) * cof
    else:
        R = ti.Matrix.identity(ti.f64, 3)
    return R


@ti.func
def kirchhoff_stress(F, R, mu, lam, model: ti.template()):
    """Kirchhoff stress tau = P F^T (Pa) of an isotropic hyperelastic model.

    fixed corotated (Stomakhin et al. 2012): psi = mu |F - R|^2 + lam/2 (J-1)^2,
        tau = 2 mu (F - R) F^T + lam (J - 1) J I, with F = R S the polar decomposition
        (R from :func:`polar_factor`, passed in);
    Neo-Hookean: psi = mu/2 (tr F^T F - 3) - mu log J + lam/2 log^2 J,
        tau = mu (F F^T - I) + lam log(J) I (R unused).
    """
    J = F.determinant()
    eye = ti.Matrix.identity(ti.f64, 3)
    tau = ti.Matrix.zero(ti.f64, 3, 3)
    if ti.static(model == FIXED_COROTATED):
        tau = 2.0 * mu * (F - R) @ F.transpose() + lam * (J - 1.0) * J * eye
    else:
        tau = mu * (F @ F.transpose() - eye) + lam * ti.log(ti.max(J, J_MIN)) * eye
    return tau


@ti.kernel
def polar_factor(s: ti.i32, F: PM, R_out: CM):
    """R_out[p] = the orthogonal polar factor of F[s, p] (:func:`polar_rotation`). Forward only:
    its adjoint is the closed form :func:`polar_adjoint`, not Taichi's reverse mode of the
    Newton iteration (whose compile takes minutes)."""
    for p in range(R_out.shape[0]):
        R_out[p] = polar_rotation(F[s, p])


@ti.kernel
def polar_adjoint(s: ti.i32, F: PM, R: CM, gR: CM, gF: PM):
    """gF[s] += dL/dF through R = polar(F), given gR = dL/dR (closed form, no iteration).

    With F = R S, a variation dR = R hat(w) has (tr(S) I - S) w = axial(R^T dF - dF^T R), so
    dL = <gR, dR> = 2 <R hat(c), dF> with c = (tr(S) I - S)^-1 axial((R^T gR - gR^T R) / 2)
    (hat(c) v = c x v; axial(M) = (M_21, M_02, M_10)). tr(S) I - S has the eigenvalues
    s_i + s_j of pairs of singular values, so it is invertible for det F > 0; where it is
    (nearly) singular, or where the forward kept R = I (|det F| <= 1e-12), no gradient flows
    through R. Checked against central differences of the polar factor in the tests.
    """
    for p in range(R.shape[0]):
        Fp = F[s, p]
        Rp = R[p]
        if ti.abs(Fp.determinant()) > 1e-12:
            S = Rp.transpose() @ Fp
            S = 0.5 * (S + S.transpose())
            Kmat = S.trace() * ti.Matrix.identity(ti.f64, 3) - S
            M = Rp.transpose() @ gR[p]
            a = 0.5 * ti.Vector([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
            detK = Kmat.determinant()
            if ti.abs(detK) > 1e-12 * (S.norm_sqr() ** 1.5 + 1e-300):
                c = Kmat.inverse() @ a
                hat_c = ti.Matrix([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])
                gF[s, p] += 2.0 * Rp @ hat_c


@ti.func
def deformed(Cp, Fp, dt):
    """The MLS-MPM deformation-gradient update (I + dt C_p) F_p."""
    return (ti.Matrix.identity(ti.f64, 3) + dt * Cp) @ Fp


@ti.func
def scatter_terms(Fp, Rp, Cp, vp, fp, m, V, mu, lam, inv_dx, dt, model: ti.template()):
    """What one particle scatters: mom = m v + dt f (APIC momentum plus the external impulse,
    kg m/s) and affine = m C - dt V 4/dx^2 tau (kg/s), tau the Kirchhoff stress of F_p (R_p its
    polar factor, unused by Neo-Hookean)."""
    tau = kirchhoff_stress(Fp, Rp, mu, lam, model)
    return m * vp + dt * fp, (-dt * V * 4.0 * inv_dx * inv_dx) * tau + m * Cp


@ti.kernel
def p2g_deform(s_in: ti.i32, s_out: ti.i32, C: PM, F: PM, dt: ti.f64):
    """F[s_out] = (I + dt C[s_in]) F[s_in] (:func:`deformed`)."""
    for p in range(F.shape[1]):
        F[s_out, p] = deformed(C[s_in, p], F[s_in, p], dt)


@ti.kernel
def p2g_stress(
    s_in: ti.i32, s_out: ti.i32,
    v: PV, C: PM, F: PM, R: CM,
    mass: CS, vol: CS, fext: CV, E: CS, nu: CS,
    inv_dx: ti.f64, dt: ti.f64, model: ti.template(),
    mom_out: CV, affine_out: CM,
):
    """Per-particle half of P2G (:func:`scatter_terms`) after :func:`p2g_deform` (and
    :func:`polar_factor` for the fixed-corotated model, R its output): the differentiable form.

    P2G is split into deform / polar / stress / scatter kernels for the reverse mode because
    Taichi's compile time grows much faster than a kernel's size, its reverse mode's most (see
    docs/decisions.md). The forward substep fuses them (:func:`p2g_particle`).
    """
    for p in range(v.shape[1]):
        mu, lam = lame(E[0], nu[0])
        mom, aff = scatter_terms(F[s_out, p], R[p], C[s_in, p], v[s_in, p], fext[p], mass[p], vol[p], mu, lam,
                                 inv_dx, dt, model)
        affine_out[p] = aff
        mom_out[p] = mom


@ti.kernel
def p2g_particle(
    s_in: ti.i32, s_out: ti.i32,
    v: PV, C: PM, F: PM,
    mass: CS, vol: CS, fext: CV, E: CS, nu: CS,
    inv_dx: ti.f64, dt: ti.f64, model: ti.template(),
    mom_out: CV, affine_out: CM,
):
    """:func:`p2g_deform`, :func:`polar_factor` and :func:`p2g_stress` in one launch (the
    forward substep; launches cost ~0.1-0.5 ms each on a busy CPU). Forward only."""
    for p in range(v.shape[1]):
        mu, lam = lame(E[0], nu[0])
        Fn = deformed(C[s_in, p], F[s_in, p], dt)
        F[s_out, p] = Fn
        Rp = ti.Matrix.identity(ti.f64, 3)
        if ti.static(model == FIXED_COROTATED):
            Rp = polar_rotation(Fn)
        mom, aff = scatter_terms(Fn, Rp, C[s_in, p], v[s_in, p], fext[p], mass[p], vol[p], mu, lam, inv_dx, dt,
                                 model)
        affine_out[p] = aff
        mom_out[p] = mom


@ti.func
def axis_weights(fx):
    """(N_0(fx), N_1(fx), N_2(fx)) componentwise, three vec3: the quadratic B-spline weights of the
    3 stencil nodes along each axis, fx = X/dx - base in [0.5, 1.5)^3:
    N_0 = (1.5 - f)^2 / 2, N_1 = 0.75 - (f - 1)^2, N_2 = (f - 0.5)^2 / 2. A node's weight is
    N_i(fx_0) N_j(fx_1) N_k(fx_2)."""
    return 0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1.0) ** 2, 0.5 * (fx - 0.5) ** 2


@ti.func
def axis_weight_derivatives(fx):
    """(N_0'(fx), N_1'(fx), N_2'(fx)) componentwise: N_0' = f - 1.5, N_1' = -2 (f - 1), N_2' = f - 0.5."""
    return fx - 1.5, -2.0 * (fx - 1.0), fx - 0.5


@ti.func
def stencil_node(i, j: ti.template(), k: ti.template(), fx, dx, w0, w1, w2):
    """(node offset vec3 i32, x_i - x_p, weight) of stencil node (i, j, k): i a loop index,
    j, k unrolled; w0, w1, w2 from :func:`axis_weights`."""
    wi = ti.select(i == 0, w0, ti.select(i == 1, w1, w2))
    off = ti.Vector([i, j, k])
    return off, (ti.cast(off, ti.f64) - fx) * dx, wi[0] * (w0, w1, w2)[j][1] * (w0, w1, w2)[k][2]


@ti.func
def node_weight_grad(off, fx, inv_dx):
    """(w, dw/dx_p) of stencil node ``off`` (vec3 i32, each 0..2) for the particle position x_p
    (fx = x_p/dx - base): w = prod_d N_{off_d}(fx_d), dw/dx_p,d = N'_{off_d}(fx_d)
    prod_{e != d} N_{off_e}(fx_e) / dx (:func:`axis_weights`, :func:`axis_weight_derivatives`;
    the stencil base is piecewise constant in x_p)."""
    w0, w1, w2 = axis_weights(fx)
    d0, d1, d2 = axis_weight_derivatives(fx)
    n = ti.Vector.zero(ti.f64, 3)
    dn = ti.Vector.zero(ti.f64, 3)
    for d in ti.static(range(3)):
        n[d] = ti.select(off[d] == 0, w0[d], ti.select(off[d] == 1, w1[d], w2[d]))
        dn[d] = ti.select(off[d] == 0, d0[d], ti.select(off[d] == 1, d1[d], d2[d]))
    w = n[0] * n[1] * n[2]
    return w, inv_dx * ti.Vector([dn[0] * n[1] * n[2], n[0] * dn[1] * n[2], n[0] * n[1] * dn[2]])


@ti.kernel
def p2g_scatter(
    s_in: ti.i32, x: PV, mass: CS, mom: CV, affine: CM,
    origin: vec3, inv_dx: ti.f64,
    grid_mv: GV, grid_m: GS,
):
    """Scatter half of P2G (atomic adds; the grid must be cleared first):

    grid momentum_i += w_ip (mom_p + affine_p (x_i - x_p)), grid mass_i += w_ip m_p
    (MLS-MPM, quadratic B-spline: D_p^-1 = 4/dx^2), with mom, affine from :func:`p2g_stress`.

    The differentiable form (``p2g_scatter.grad``) and the GPU forward path; the CPU forward
    path is :func:`p2g_binned` (same sums, no atomics). Its
    adjoint is :func:`p2g_scatter_adjoint`.
    """
    for p in range(x.shape[1]):
        n = ti.Vector([grid_m.shape[0], grid_m.shape[1], grid_m.shape[2]])
        scatter_particle(p, s_in, x, mass, mom, affine, origin, inv_dx, n, grid_mv, grid_m, True)


@ti.kernel
def p2g_scatter_adjoint(
    s_in: ti.i32, x: PV, mass: CS, mom: CV, affine: CM,
    origin: vec3, inv_dx: ti.f64,
    g_grid_mv: GV, g_grid_m: GS,
    g_x: PV, g_mom: CV, g_affine: CM,
):
    """Adjoint of :func:`p2g_scatter` (written out; Taichi's reverse mode of the stencil loop is
    wrong when the loop is not unrolled and takes minutes to compile when it is). With
    t_i = g_mv_i . (mom_p + A_p dpos_i) + g_m_i m_p and dpos_i = x_i - x_p:

    g_mom_p += sum_i w_ip g_mv_i,  g_A_p += sum_i w_ip g_mv_i dpos_i^T,
    g_x_p += sum_i (t_i dw_ip/dx_p - w_ip A_p^T g_mv_i).

    The particle masses are constants (no adjoint). Checked against central differences.
    """
    for p in range(x.shape[1]):
        n = ti.Vector([g_grid_m.shape[0], g_grid_m.shape[1], g_grid_m.shape[2]])
        dx = 1.0 / inv_dx
        Xp = (x[s_in, p] - origin) * inv_dx
        base = stencil_base(Xp, n)
        fx = Xp - ti.cast(base, ti.f64)
        gm = ti.Vector.zero(ti.f64, 3)
        gA = ti.Matrix.zero(ti.f64, 3, 3)
        gx = ti.Vector.zero(ti.f64, 3)
        for off in ti.grouped(ti.ndrange(3, 3, 3)):
            dpos = (ti.cast(off, ti.f64) - fx) * dx
            w, dw = node_weight_grad(off, fx, inv_dx)
            gmv = g_grid_mv[base + off]
            t = gmv.dot(mom[p] + affine[p] @ dpos) + g_grid_m[base + off] * mass[p]
            gm += w * gmv
            gA += w * gmv.outer_product(dpos)
            gx += t * dw - w * (affine[p].transpose() @ gmv)
        g_mom[p] += gm
        g_affine[p] += gA
        g_x[s_in, p] += gx


@ti.func
def scatter_particle(p, s_in, x: ti.template(), mass: ti.template(), mom: ti.template(), affine: ti.template(),
                     origin, inv_dx, n, grid_mv: ti.template(), grid_m: ti.template(), atomic: ti.template()):
    """grid momentum_i += w_ip (mom_p + affine_p (x_i - x_p)), grid mass_i += w_ip m_p over the
    27 stencil nodes of particle p (a loop over the first axis); ``atomic``: atomic adds, else plain
    read-add-write (the caller guarantees no other thread writes these nodes)."""
    dx = 1.0 / inv_dx
    Xp = (x[s_in, p] - origin) * inv_dx
    base = stencil_base(Xp, n)
    fx = Xp - ti.cast(base, ti.f64)
    w0, w1, w2 = axis_weights(fx)
    for i in range(3):  # a loop over the first axis, the other two unrolled: small code, few selects
        for j, k in ti.static(ti.ndrange(3, 3)):
            off, dpos, weight = stencil_node(i, j, k, fx, dx, w0, w1, w2)
            I = base + off
            if ti.static(atomic):
                grid_mv[I] += weight * (mom[p] + affine[p] @ dpos)
                grid_m[I] += weight * mass[p]
            else:
                grid_mv[I] = grid_mv[I] + weight * (mom[p] + affine[p] @ dpos)
                grid_m[I] = grid_m[I] + weight * mass[p]


#: edge (cells) of the particle bins of :func:`p2g_binned`; >= 3 so the stencils (bin + 2 nodes)
#: of two same-colour bins (2 bins apart per axis) never share a node
BIN = 4


@ti.kernel
def p2g_binned(
    s_in: ti.i32, x: PV, mass: CS, mom: CV, affine: CM,
    origin: vec3, inv_dx: ti.f64,
    grid_mv: GV, grid_m: GS,
    pbin: CI, prank: CI, order: CI, bin_count: CI, bin_start: CI,
):
    """Grid clear + :func:`p2g_scatter` without atomics (the CPU forward path; not differentiable).

    Particles are counting-sorted into bins of BIN^3 cells (by stencil base); the bins are
    split into 8 colours by the parity of their bin index, and the bins of one colour are
    scattered in parallel with plain read-add-write (their stencils are disjoint), one colour
    after the other. Every particle adds exactly the terms of :func:`p2g_scatter`; only the
    order of the floating-point sums differs (it is unspecified with atomics too). One launch:
    the colour loop is unrolled, but its body is only the (looped) stencil scatter.
    pbin, prank, order: (N,) i32 scratch; bin_count (nbins,), bin_start (nbins + 1,) i32.
    """
    n = ti.Vector([grid_m.shape[0], grid_m.shape[1], grid_m.shape[2]])
    nb = (n + BIN - 1) // BIN  # bins per axis
    for I in ti.grouped(grid_m):
        grid_mv[I] = ti.Vector.zero(ti.f64, 3)
        grid_m[I] = 0.0
    for b in range(nb[0] * nb[1] * nb[2]):
        bin_count[b] = 0
    for p in range(x.shape[1]):
        bb = stencil_base((x[s_in, p] - origin) * inv_dx, n) // BIN
        b = (bb[0] * nb[1] + bb[1]) * nb[2] + bb[2]
        pbin[p] = b
        prank[p] = ti.atomic_add(bin_count[b], 1)
    ti.loop_config(serialize=True)
    for b in range(nb[0] * nb[1] * nb[2]):
        if b == 0:
            bin_start[0] = 0
        bin_start[b + 1] = bin_start[b] + bin_count[b]
    for p in range(x.shape[1]):
        order[bin_start[pbin[p]] + prank[p]] = p
    for colour in ti.static(range(8)):
        ti.loop_config(block_dim=1)
        for b in range(nb[0] * nb[1] * nb[2]):
            bz = b % nb[2]
            by = (b // nb[2]) % nb[1]
            bx = b // (nb[1] * nb[2])
            if (bx % 2) * 4 + (by % 2) * 2 + (bz % 2) == colour:
                for k in range(bin_start[b], bin_start[b + 1]):
                    scatter_particle(order[k], s_in, x, mass, mom, affine, origin, inv_dx, n, grid_mv, grid_m, False)


@ti.kernel
def grid_update(
    grid_mv: GV, grid_m: GS, grid_fixed: GI, grid_v: GV,
    origin: vec3, dx: ti.f64, dt: ti.f64, gravity: vec3, bound: ti.i32,
    has_floor: ti.template(), floor_node_z: ti.f64, friction: ti.f64,
):
    """Grid velocity v_i = p_i / m_i + dt g, then boundary conditions.

    - box walls: the ``bound`` outermost node layers of each face get a slip condition
      (outward normal velocity set to 0, as in Taichi's mpm3d);
    - grid floor (only compiled in when ``has_floor``: floor_mode "grid" or "particle"): nodes at or
      below z = floor_node_z with v_z < 0 get v_z = 0 and Coulomb friction on the tangential
      part, v_t <- v_t max(0, 1 + mu_f v_z / |v_t|) (the particle floor is in :func:`g2p`);
    - nodes touched by fixed particles (``grid_fixed``) are held at zero velocity (sticky).
    """
    for I in ti.grouped(grid_m):
        n = ti.Vector([grid_m.shape[0], grid_m.shape[1], grid_m.shape[2]])
        v = ti.Vector.zero(ti.f64, 3)
        if grid_m[I] > 0.0:
            v = grid_mv[I] / grid_m[I] + dt * gravity
            for d in ti.static(range(3)):
                if I[d] < bound and v[d] < 0.0:
                    v[d] = 0.0
                if I[d] >= n[d] - bound and v[d] > 0.0:
                    v[d] = 0.0
            if ti.static(has_floor):
                zn = origin[2] + ti.cast(I[2], ti.f64) * dx
                if zn <= floor_node_z and v[2] < 0.0:
                    vn = v[2]
                    vt = ti.Vector([v[0], v[1], 0.0])
                    # sqrt(|vt|^2 + tiny): |vt| has an infinite derivative at 0 that would
                    # turn a zero adjoint into NaN in the backward pass
                    vtn = ti.sqrt(vt.norm_sqr() + 1e-30)
                    if vtn > 1e-12:
                        vt = vt * ti.max(0.0, 1.0 + friction * vn / vtn)
                    else:
                        vt = ti.Vector.zero(ti.f64, 3)
                    v = vt
            if grid_fixed[I] != 0:
                v = ti.Vector.zero(ti.f64, 3)
        grid_v[I] = v


@ti.kernel
def floor_contact(
    s_in: ti.i32, x: PV, v: PV, mass: CS, vol: CS, fext: CV, f_out: CV,
    floor_z: ti.f64, stiffness: ti.f64, damping: ti.f64, friction: ti.f64, dt: ti.f64,
):
    """Penalty floor on the particles (floor_mode "contact"): f_out = fext + the contact force.

    A particle stands for a cube of side vol^(1/3), so its material reaches r_p = vol^(1/3) / 2
    below its centre; its depth into the floor is d = floor_z + r_p - z_p. In contact (d > 0):
    normal force f_n = max(0, k d - c v_z) with k = ``stiffness`` m_p / dt^2 and
    c = 2 ``damping`` sqrt(``stiffness``) m_p / dt (``damping`` = 1: the particle's own spring
    critically damped), Coulomb friction f_t = -v_t / |v_t| min(mu_f f_n, m_p |v_t| / dt)
    (capped so that one step cannot reverse v_t). The force enters P2G like any external
    force, so the floor's reaction reaches the grid as a force and the deformation gradient
    sees the support (a position clamp alone does not).
    """
    for p in range(x.shape[1]):
        f = fext[p]
        r = 0.5 * ti.pow(vol[p], 1.0 / 3.0)
        d = floor_z + r - x[s_in, p][2]
        if d > 0.0:
            m = mass[p]
            vp = v[s_in, p]
            fn = ti.max(0.0, stiffness * m / (dt * dt) * d - 2.0 * damping * ti.sqrt(stiffness) * m / dt * vp[2])
            vt = ti.Vector([vp[0], vp[1], 0.0])
            vtn = ti.sqrt(vt.norm_sqr() + 1e-30)  # smooth at 0 for the adjoint (see grid_update)
            ft = (-ti.min(friction * fn, m * vtn / dt) / vtn) * vt
            f = f + ft + ti.Vector([0.0, 0.0, fn])
        f_out[p] = f


@ti.func
def gather_particle(xp, grid_v: ti.template(), origin, inv_dx):
    """(v_p, C_p) = (sum_i w_ip v_i, 4/dx^2 sum_i w_ip v_i (x_i - x_p)^T) at position xp (APIC)."""
    n = ti.Vector([grid_v.shape[0], grid_v.shape[1], grid_v.shape[2]])
    dx = 1.0 / inv_dx
    Xp = (xp - origin) * inv_dx
    base = stencil_base(Xp, n)
    fx = Xp - ti.cast(base, ti.f64)
    new_v = ti.Vector.zero(ti.f64, 3)
    new_C = ti.Matrix.zero(ti.f64, 3, 3)
    w0, w1, w2 = axis_weights(fx)
    for i in range(3):  # as in scatter_particle
        for j, k in ti.static(ti.ndrange(3, 3)):
            off, dpos, weight = stencil_node(i, j, k, fx, dx, w0, w1, w2)
            g_v = grid_v[base + off]
            new_v += weight * g_v
            new_C += (4.0 * inv_dx * inv_dx * weight) * g_v.outer_product(dpos)
    return new_v, new_C


@ti.kernel
def g2p_gather(
    s_in: ti.i32, x: PV, grid_v: GV, origin: vec3, inv_dx: ti.f64,
    v_out: CV, C_out: CM,
):
    """Grid-to-particle interpolation (:func:`gather_particle`) into the scratch arrays v_out
    (N,) vec3 m/s, C_out (N,) mat3 1/s; :func:`g2p_advect` applies them. Its adjoint is
    :func:`g2p_gather_adjoint`. The forward substep fuses both (:func:`g2p`)."""
    for p in range(x.shape[1]):
        vp, Cp = gather_particle(x[s_in, p], grid_v, origin, inv_dx)
        v_out[p] = vp
        C_out[p] = Cp


@ti.kernel
def g2p_gather_adjoint(
    s_in: ti.i32, x: PV, grid_v: GV, origin: vec3, inv_dx: ti.f64,
    g_v: CV, g_C: CM,
    g_x: PV, g_grid_v: GV,
):
    """Adjoint of :func:`g2p_gather` (written out, see :func:`p2g_scatter_adjoint`). With
    D = 4/dx^2, dpos_i = x_i - x_p and t_i = g_v_p . v_i + D v_i . (g_C_p dpos_i):

    g_grid_v_i += w_ip (g_v_p + D g_C_p dpos_i),  g_x_p += sum_i (t_i dw_ip/dx_p - D w_ip g_C_p^T v_i).

    Checked against central differences.
    """
    for p in range(x.shape[1]):
        n = ti.Vector([grid_v.shape[0], grid_v.shape[1], grid_v.shape[2]])
        dx = 1.0 / inv_dx
        D = 4.0 * inv_dx * inv_dx
        Xp = (x[s_in, p] - origin) * inv_dx
        base = stencil_base(Xp, n)
        fx = Xp - ti.cast(base, ti.f64)
        gx = ti.Vector.zero(ti.f64, 3)
        for off in ti.grouped(ti.ndrange(3, 3, 3)):
            dpos = (ti.cast(off, ti.f64) - fx) * dx
            w, dw = node_weight_grad(off, fx, inv_dx)
            vi = grid_v[base + off]
            gCd = g_C[p] @ dpos
            g_grid_v[base + off] += w * (g_v[p] + D * gCd)
            t = g_v[p].dot(vi) + D * vi.dot(gCd)
            gx += t * dw - (D * w) * (g_C[p].transpose() @ vi)
        g_x[s_in, p] += gx


@ti.func
def advect_particle(xp, vg, Cg, fixed_p, xrest_p, origin, dx, n, dt, particle_floor: ti.template(), floor_z,
                    friction):
    """(x', v', C') of one particle after the gather: x' = x + dt v, then the particle boundary
    conditions of :func:`g2p_advect`."""
    new_v = vg
    new_C = Cg
    new_x = xp + dt * new_v
    if ti.static(particle_floor):
        if new_x[2] < floor_z:
            vn = new_v[2]
            if vn < 0.0:
                vt = ti.Vector([new_v[0], new_v[1], 0.0])
                vtn = ti.sqrt(vt.norm_sqr() + 1e-30)  # smooth at 0 for the adjoint (see grid_update)
                scale = 0.0
                if vtn > 1e-12:
                    scale = ti.max(0.0, 1.0 + friction * vn / vtn)
                new_v = vt * scale
            new_x[2] = floor_z
    if fixed_p != 0:
        new_x = xrest_p
        new_v = ti.Vector.zero(ti.f64, 3)
        new_C = ti.Matrix.zero(ti.f64, 3, 3)
    for d in ti.static(range(3)):
        lo = origin[d] + dx
        hi = origin[d] + ti.cast(n[d] - 2, ti.f64) * dx
        if not (new_x[d] >= lo):  # also catches NaN
            new_x[d] = lo
            if not (new_v[d] >= 0.0):
                new_v[d] = 0.0
        if new_x[d] > hi:
            new_x[d] = hi
            if new_v[d] > 0.0:
                new_v[d] = 0.0
    return new_x, new_v, new_C


@ti.kernel
def g2p_advect(
    s_in: ti.i32, s_out: ti.i32,
    x: PV, v: PV, C: PM, v_g: CV, C_g: CM,
    fixed: CI, x_rest: CV, origin: vec3, dx: ti.f64, n_x: ti.i32, n_y: ti.i32, n_z: ti.i32, dt: ti.f64,
    particle_floor: ti.template(), floor_z: ti.f64, friction: ti.f64,
):
    """Particle update after :func:`g2p_gather`: x_p += dt v_p, then the particle boundary conditions.

    Particle floor (only compiled in when ``particle_floor``: floor_mode "particle", and "contact"
    as a guard): a new position below z = floor_z is put on the plane; if the particle moves into it (v_z < 0)
    v_z is removed and the tangential velocity gets the Coulomb friction law of the grid
    floor, v_t <- v_t max(0, 1 + mu_f v_z / |v_t|). C is left as interpolated.
    Fixed particles are held kinematically at x_rest (v = 0, C = 0). Positions are clamped
    to [origin + dx, origin + (n-2) dx] per axis (velocity into the wall zeroed) so the next
    stencil stays inside the grid (n_x, n_y, n_z: grid nodes per axis).
    """
    for p in range(x.shape[1]):
        xn, vn, Cn = advect_particle(x[s_in, p], v_g[p], C_g[p], fixed[p], x_rest[p], origin, dx,
                                     ti.Vector([n_x, n_y, n_z]), dt, particle_floor, floor_z, friction)
        x[s_out, p] = xn
        v[s_out, p] = vn
        C[s_out, p] = Cn


@ti.kernel
def g2p(
    s_in: ti.i32, s_out: ti.i32,
    x: PV, v: PV, C: PM, grid_v: GV,
    fixed: CI, x_rest: CV, origin: vec3, inv_dx: ti.f64, dt: ti.f64,
    particle_floor: ti.template(), floor_z: ti.f64, friction: ti.f64,
):
    """:func:`g2p_gather` and :func:`g2p_advect` in one launch (the forward substep). Forward only."""
    for p in range(x.shape[1]):
        n = ti.Vector([grid_v.shape[0], grid_v.shape[1], grid_v.shape[2]])
        vg, Cg = gather_particle(x[s_in, p], grid_v, origin, inv_dx)
        xn, vn, Cn = advect_particle(x[s_in, p], vg, Cg, fixed[p], x_rest[p], origin, 1.0 / inv_dx, n, dt,
                                     particle_floor, floor_z, friction)
        x[s_out, p] = xn
        v[s_out, p] = vn
        C[s_out, p] = Cn


@ti.kernel
def copy_slot(s_src: ti.i32, s_dst: ti.i32, x: PV, v: PV, C: PM, F: PM):
    """Copy particle state slot s_src -> s_dst (forward rollouts restarting a buffer)."""
    for p in range(x.shape[1]):
        x[s_dst, p] = x[s_src, p]
        v[s_dst, p] = v[s_src, p]
        C[s_dst, p] = C[s_src, p]
        F[s_dst, p] = F[s_src, p]



@ti.kernel
def write_slot(s: ti.i32, x: PV, v: PV, C: PM, F: PM, xs: CV, vs: CV, Cs: CM, Fs: CM):
    """x[s] = xs, v[s] = vs, C[s] = Cs, F[s] = Fs (one slot of a state buffer)."""
    for p in range(x.shape[1]):
        x[s, p] = xs[p]
        v[s, p] = vs[p]
        C[s, p] = Cs[p]
        F[s, p] = Fs[p]


@ti.kernel
def read_slot(s: ti.i32, x: PV, v: PV, C: PM, F: PM, xs: CV, vs: CV, Cs: CM, Fs: CM):
    """xs = x[s], ... (copy one slot out of a state buffer)."""
    for p in range(x.shape[1]):
        xs[p] = x[s, p]
        vs[p] = v[s, p]
        Cs[p] = C[s, p]
        Fs[p] = F[s, p]


@ti.kernel
def clear_grid(grid_mv: GV, grid_m: GS):
    """Zero the grid accumulators (grid_v is fully overwritten by grid_update)."""
    for I in ti.grouped(grid_m):
        grid_mv[I] = ti.Vector.zero(ti.f64, 3)
        grid_m[I] = 0.0


@ti.kernel
def clear_grad_scratch(gmv: GV, gm: GS, gv: GV, gR: CM, gmom: CV, gaffine: CM, gv_g: CV, gC_g: CM):
    """Zero the adjoints of the grid and of the P2G/G2P scratch arrays before a backward substep."""
    for I in ti.grouped(gm):
        gmv[I] = ti.Vector.zero(ti.f64, 3)
        gm[I] = 0.0
        gv[I] = ti.Vector.zero(ti.f64, 3)
    for p in range(gmom.shape[0]):
        gR[p] = ti.Matrix.zero(ti.f64, 3, 3)
        gmom[p] = ti.Vector.zero(ti.f64, 3)
        gaffine[p] = ti.Matrix.zero(ti.f64, 3, 3)
        gv_g[p] = ti.Vector.zero(ti.f64, 3)
        gC_g[p] = ti.Matrix.zero(ti.f64, 3, 3)
