"""Tests of the Taichi spring-mass solver (baselines/spring_mass/solver.py): kernels, contact,
gradients, skinning. The closed-form physics cases are in tests/physics/test_spring_physics.py."""
import numpy as np
import pytest

from baselines.spring_mass.network import make_nodes, make_skinning, make_springs
from baselines.spring_mass.solver import Contact, SpringMassSolver, SpringSystem
from gdcore.methods import Diverged

G = np.array([0.0, 0.0, -9.81])


def _complete_system(A, rng, pinned=None, scale=0.1):
    rest = rng.normal(size=(A, 3)) * scale
    springs = np.array([(i, j) for i in range(A) for j in range(i + 1, A)])
    L0 = np.linalg.norm(rest[springs[:, 1]] - rest[springs[:, 0]], axis=1)
    pinned = np.zeros(A, bool) if pinned is None else pinned
    return SpringSystem(rest, rng.uniform(0.5, 1.5, A), pinned, springs, L0)


def _two_mass(m1, m2, L0, stretch):
    rest = np.array([[0.0, 0.0, 0.0], [L0, 0.0, 0.0]])
    sys_ = SpringSystem(rest, np.array([m1, m2]), np.zeros(2, bool), np.array([[0, 1]]), np.array([L0]))
    x0 = rest.copy()
    x0[1, 0] += stretch
    return sys_, x0


def _period_from_crossings(t, e):
    """Mean period from upward zero crossings of e(t), linearly interpolated."""
    i = np.nonzero((e[:-1] < 0) & (e[1:] >= 0))[0]
    tc = t[i] - e[i] * (t[i + 1] - t[i]) / (e[i + 1] - e[i])
    return float(np.mean(np.diff(tc))), len(tc)


@pytest.mark.parametrize("wh", [0.05, 0.4])
def test_two_mass_period(wh):
    # Two masses on a spring: relative coordinate obeys mu e'' = -k e, period 2 pi sqrt(mu/k).
    # Symplectic Euler maps (e, e') by a matrix with trace 2 - (w h)^2, i.e. it rotates by
    # w_h h with cos(w_h h) = 1 - (w h)^2 / 2: the discrete period is 2 pi / w_h, shorter than
    # the exact one by (w h)^2 / 24 + O((w h)^4).
    m1, m2, k = 0.3, 0.7, 50.0
    mu = m1 * m2 / (m1 + m2)
    w = np.sqrt(k / mu)
    h = wh / w
    sys_, x0 = _two_mass(m1, m2, 0.2, 0.01)
    sol = SpringMassSolver(sys_, None)
    n = int(12 * 2 * np.pi / wh)  # ~12 periods, one frame per substep
    X, _ = sol.simulate(np.full(2, np.log(k)), np.full(2, -80.0), x0, np.zeros_like(x0), np.zeros(3), np.zeros((2, 3)),
                        n, h, n_sub=1)
    e = X[:, 1, 0] - X[:, 0, 0] - 0.2
    T_meas, n_cross = _period_from_crossings(np.arange(n) * h, e)
    assert n_cross >= 10
    T_exact = 2 * np.pi * np.sqrt(mu / k)
    T_discrete = 2 * np.pi / (2 * np.arcsin(wh / 2) / h)
    rel = T_meas / T_exact - 1
    # integrator error (w h)^2/24 (+ the O((w h)^4) rest and crossing interpolation error,
    # which is O((w h)^3) per crossing for a sampled sine)
    assert abs(rel) <= wh**2 / 24 * 1.1 + wh**3 / 100
    assert abs(T_meas / T_discrete - 1) <= wh**3 / 100 + 1e-9
    if wh > 0.1:  # the error has the predicted sign and size
        assert rel == pytest.approx(-(wh**2) / 24, rel=0.1)
    # momentum is conserved exactly by equal-and-opposite spring forces
    p = (sys_.mass[None, :, None] * np.diff(X, axis=0)).sum(1)
    np.testing.assert_allclose(p, 0.0, atol=1e-12)


def _cube_system(n_side=3, spacing=0.05, z0=0.3, mass=0.01):
    g = np.arange(n_side) * spacing
    rest = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0, 0, z0]
    springs, L0 = make_springs(rest, 18, 1.8 * spacing)
    return SpringSystem(rest, np.full(len(rest), mass), np.zeros(len(rest), bool), springs, L0)


def test_floor_dropped_body_comes_to_rest():
    # A damped cube dropped from 0.3 m: no node ever goes below the plane, it comes to
    # rest on it (kinetic energy a tiny fraction of the released m g h) and friction stops
    # an initial sideways slide.
    sys_ = _cube_system()
    A = sys_.n_nodes
    sol = SpringMassSolver(sys_, Contact(z=0.0, friction=0.5, restitution=0.3))
    tk = np.full(A, np.log(200.0))
    tc = np.full(A, np.log(0.3))
    v0 = np.tile([0.5, 0.0, 0.0], (A, 1))
    X, V = sol.simulate_safe(tk, tc, sys_.rest, v0, G, np.zeros((A, 3)), 91, 1 / 30, 1.0)
    assert X[..., 2].min() >= 0.0
    M = sys_.mass.sum()
    ke = 0.5 * np.einsum("a,tai->t", sys_.mass, V * V)
    assert ke[-1] < 1e-4 * M * 9.81 * 0.3
    assert X[-1, :, 2].min() < 1e-3  # resting on the plane, not hovering
    # no sideways motion left at the end (friction), and it did slide less than frictionless
    assert np.abs(V[-1, :, :2]).max() < 1e-2
    sol0 = SpringMassSolver(sys_, Contact(z=0.0, friction=0.0, restitution=0.3))
    X0, _ = sol0.simulate_safe(tk, tc, sys_.rest, v0, G, np.zeros((A, 3)), 91, 1 / 30, 1.0)
    assert X[-1, :, 0].mean() < X0[-1, :, 0].mean() - 0.05


def test_pinned_nodes_stay_put():
    rng = np.random.default_rng(3)
    pinned = np.array([True, False, True, False, False, False])
    sys_ = _complete_system(6, rng, pinned=pinned)
    sol = SpringMassSolver(sys_, Contact(z=-1.0))
    v0 = rng.normal(size=(6, 3))
    X, V = sol.simulate(np.full(6, 3.0), np.full(6, -1.0), sys_.rest, v0, G, rng.normal(size=(6, 3)), 20, 1 / 30)
    np.testing.assert_array_equal(X[:, pinned], np.broadcast_to(sys_.rest[pinned], X[:, pinned].shape))
    np.testing.assert_array_equal(V[:, pinned], 0.0)
    assert np.abs(X[-1, ~pinned] - sys_.rest[~pinned]).max() > 1e-3  # the others moved


def _random_problem(rng, A, floor, k, c):
    """A complete A-node system with node 0 pinned, an optional floor just under it, log
    stiffness / damping around ``k`` / ``c``, a perturbed start moving down and an external
    force: (system, contact, theta_k, theta_c, x0, v0, fext), drawn in that order from ``rng``."""
    sys_ = _complete_system(A, rng, pinned=np.array([True] + [False] * (A - 1)))
    contact = Contact(z=sys_.rest[:, 2].min() - 0.01, friction=0.4, restitution=0.3) if floor else None
    tk = np.log(k) + 0.3 * rng.normal(size=A)
    tc = np.log(c) + 0.3 * rng.normal(size=A)
    x0 = sys_.rest + rng.normal(size=(A, 3)) * 0.01
    v0 = rng.normal(size=(A, 3)) * 0.1
    v0[:, 2] -= 0.3
    return sys_, contact, tk, tc, x0, v0, rng.normal(size=(A, 3))


@pytest.mark.parametrize("floor", [False, True])
def test_gradient_vs_finite_differences(floor):
    # dL/dtheta from the hand-written one-launch adjoint and from Taichi's autodiff of the
    # substep kernel vs central differences (error O(eps^2) ~ 1e-12 relative + round-off).
    rng = np.random.default_rng(4)
    A = 6
    sys_, contact, tk, tc, x0, v0, fext = _random_problem(rng, A, floor, 50.0, 0.5)
    sol = SpringMassSolver(sys_, contact, drag=0.2)
    target = sys_.rest + rng.normal(size=(12, A, 3)) * 0.05

    def loss(tk, tc, fused=True):
        X, _ = sol.simulate(tk, tc, x0, v0, G, fext, 12, 1 / 30, n_sub=6, store=True, fused=fused)
        return 0.5 * np.sum((X - target) ** 2), X

    L, X = loss(tk, tc)
    if floor:  # the contact branch is really exercised: without the plane it goes through
        assert X[..., 2].min() >= contact.z
        Xf, _ = SpringMassSolver(sys_, None, drag=0.2).simulate(tk, tc, x0, v0, G, fext, 12, 1 / 30, n_sub=6)
        assert Xf[..., 2].min() < contact.z - 0.02
    gk, gc = sol.backward(X - target)
    _, X2 = loss(tk, tc, fused=False)
    np.testing.assert_array_equal(X, X2)  # fused and per-substep kernels agree bit for bit
    gk2, gc2 = sol.backward(X2 - target)
    eps = 1e-6
    I = np.eye(A)
    fd_k = np.array([(loss(tk + eps * I[i], tc)[0] - loss(tk - eps * I[i], tc)[0]) / (2 * eps) for i in range(A)])
    fd_c = np.array([(loss(tk, tc + eps * I[i])[0] - loss(tk, tc - eps * I[i])[0]) / (2 * eps) for i in range(A)])
    scale = np.abs(np.concatenate([fd_k, fd_c])).max()
    np.testing.assert_allclose(gk, fd_k, atol=1e-6 * scale)
    np.testing.assert_allclose(gc, fd_c, atol=1e-6 * scale)
    np.testing.assert_allclose(gk, gk2, rtol=1e-10, atol=1e-14 * scale)
    np.testing.assert_allclose(gc, gc2, rtol=1e-10, atol=1e-14 * scale)


@pytest.mark.parametrize("floor", [False, True])
def test_checkpointed_backward_equals_whole_tape(floor):
    # The default backward keeps only the frame states and recomputes each frame's substeps
    # from its checkpoint with the forward's own kernel: the states, hence the adjoint, are the
    # whole-rollout tape's bit for bit. Frames are revisited last first with the adjoint carried
    # between them, and a tape left from a longer run (more substeps) is reused, not reallocated.
    rng = np.random.default_rng(7)
    A = 7
    sys_, contact, tk, tc, x0, v0, fext = _random_problem(rng, A, floor, 60.0, 0.4)
    ckpt = SpringMassSolver(sys_, contact, drag=0.1)
    whole = SpringMassSolver(sys_, contact, drag=0.1, checkpoint=False)
    for n_sub in (9, 5):  # the second reuses the first's larger one-frame tape
        target = sys_.rest + rng.normal(size=(10, A, 3)) * 0.05
        X1, V1 = ckpt.simulate(tk, tc, x0, v0, G, fext, 10, 1 / 30, n_sub=n_sub, store=True)
        X2, V2 = whole.simulate(tk, tc, x0, v0, G, fext, 10, 1 / 30, n_sub=n_sub, store=True)
        np.testing.assert_array_equal(X1, X2)
        np.testing.assert_array_equal(V1, V2)
        g1 = ckpt.backward(X1 - target)
        g2 = whole.backward(X2 - target)
        assert np.abs(g1[0]).max() > 0 and np.abs(g1[1]).max() > 0
        np.testing.assert_array_equal(g1[0], g2[0])
        np.testing.assert_array_equal(g1[1], g2[1])
        # frame states plus one frame's tape instead of every substep
        assert ckpt.tape_bytes() == 48 * 10 * A + 72 * (n_sub + 1) * A
        assert whole.tape_bytes() == 72 * (9 * n_sub + 1) * A


def test_skinning_partition_of_unity_and_rest():
    rng = np.random.default_rng(5)
    pts = rng.uniform(size=(400, 3)) * [0.3, 0.2, 0.1]
    idx, voxel = make_nodes(pts, 40, 0.1, seed=0)
    assert len(np.unique(idx)) == len(idx)
    b = make_skinning(pts, idx, 6, voxel)
    np.testing.assert_allclose(np.asarray(b.weights.sum(1)).ravel(), 1.0, atol=1e-14)
    assert (b.weights.data > 0).all()
    X0 = pts[idx]
    np.testing.assert_array_equal(b.points(pts, X0, X0), pts)  # exact at rest
    # partition of unity: a rigid translation of the nodes translates every point
    shift = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(b.points(pts, X0 + shift, X0), pts + shift, atol=1e-14)
    # a node's own point is skinned (almost) only to it
    own = np.asarray(b.weights[idx, np.arange(len(idx))]).ravel()
    assert own.min() > 0.9
    # least-squares inverse recovers node displacements that generated the points
    U = rng.normal(size=X0.shape) * 0.01
    P = b.points(pts, X0 + U, X0)
    np.testing.assert_allclose(b.invert(pts, P, X0, damp=1e-8), X0 + U, atol=1e-6)
    # seeded
    idx2, _ = make_nodes(pts, 40, 0.1, seed=0)
    np.testing.assert_array_equal(idx, idx2)


def test_divergence_recovery_and_diverged():
    # far too few substeps for the stiffness: the run blows up, is detected, and recovered by
    # halving the substep; with no halvings allowed it raises Diverged.
    sys_ = _cube_system()
    A = sys_.n_nodes
    tk = np.full(A, np.log(2000.0))
    tc = np.full(A, np.log(1e-3))
    x0 = sys_.rest * 1.05
    sol = SpringMassSolver(sys_, None, max_halvings=8)
    X, V = sol.simulate_safe(tk, tc, x0, np.zeros_like(x0), G, np.zeros((A, 3)), 11, 1 / 30, 1.0, n_sub=2)
    assert sol.last_substeps > 2 and np.isfinite(X).all()
    assert sol.check(X, V, tk, G, np.zeros((A, 3)), 1.0) is None
    sol0 = SpringMassSolver(sys_, None, max_halvings=0)
    with pytest.raises(Diverged):
        sol0.simulate_safe(tk, tc, x0, np.zeros_like(x0), G, np.zeros((A, 3)), 11, 1 / 30, 1.0, n_sub=2)
    # the automatic choice is stable
    X, V = sol0.simulate_safe(tk, tc, x0, np.zeros_like(x0), G, np.zeros((A, 3)), 11, 1 / 30, 1.0)
    assert np.isfinite(X).all()


def test_gradient_through_bounces_time_of_impact():
    # A mass on a spring hanging from a pinned node bounces on the floor several times. With
    # the time-of-impact contact the discrete positions are continuous in the stiffness, so
    # the pathwise gradient of a loss on the whole trajectory matches central differences
    # (without it the collision step jumps between substeps and the gradient misses
    # d(toi)/dk: it can even have the wrong sign, as seen on the duck scene).
    rest = np.array([[0.0, 0.0, 1.0], [0.05, 0.0, 0.6]])
    sys_ = SpringSystem(rest, np.array([1.0, 0.2]), np.array([True, False]), np.array([[0, 1]]),
                        np.array([np.linalg.norm(rest[1] - rest[0])]))
    sol = SpringMassSolver(sys_, Contact(z=0.45, friction=0.3, restitution=0.6))
    v0 = np.array([[0.0, 0.0, 0.0], [0.4, 0.2, -1.0]])
    target = np.zeros((40, 2, 3))
    target[:, 1] = [0.1, 0.0, 0.5]

    def loss(th):
        tk = np.full(2, th)
        X, _ = sol.simulate(tk, np.full(2, np.log(0.02)), rest, v0, G, np.zeros((2, 3)), 40, 1 / 30, n_sub=20,
                            store=True)
        return 0.5 * np.sum((X - target) ** 2), X

    for th in (np.log(5.0), np.log(8.0)):
        L, X = loss(th)
        dz = np.diff(X[:, 1, 2])
        assert np.sum((dz[:-1] < 0) & (dz[1:] > 0)) >= 2 and X[:, 1, 2].min() < 0.45 + 1e-3  # bounces
        gk, _ = sol.backward(X - target)
        eps = 1e-7
        fd = (loss(th + eps)[0] - loss(th - eps)[0]) / (2 * eps)
        assert gk.sum() == pytest.approx(fd, rel=1e-4)
