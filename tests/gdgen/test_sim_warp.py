"""Rotation-warped lagged Hessian (gdgen.sim.warp): rotations, block algebra, exactness, rollouts."""
import numpy as np
import pytest

from gdgen.sim.kernels import cluster_rotations
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
from gdgen.sim.synthetic import lattice_box, smooth_model
from gdgen.sim.warp import (cluster_rotations_numpy, free_cluster_blocks, rotation_angles, spatial_clusters,
                            warp_matrix)

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

G = np.array([0.0, 0.0, -9.81])


def _rot(rng):
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


def _bar(E=(3e4, 1e4, 1e4, 6e4), J=4):
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 3, 3])
    return smooth_model(X, v, J, E=E)


def _rotate(Z, R):
    """x -> R x of the configuration Z (handle 0 is the constant handle): F -> R F."""
    Zr = R @ Z
    Zr[:, :3] += R - np.eye(3)
    return Zr


def test_cluster_rotation_kernel_matches_the_numpy_polar_reference():
    """Per contiguous cluster, the polar rotation of the volume-weighted mean F: the Taichi kernel
    (rotation from the eigen-SVD) against NumPy's SVD, on random clusters of stretched and rotated
    points, one of them inverted (det F < 0: the rotation stays in SO(3)); output poisoned."""
    rng = np.random.default_rng(0)
    C = 60
    F = np.empty((C, 3, 3))
    bounds = np.array([0, 7, 20, 21, 45, 60], np.int32)
    for a, b in zip(bounds[:-1], bounds[1:]):
        R = _rot(rng)
        for n in range(a, b):
            F[n] = R @ (np.eye(3) + 0.2 * rng.standard_normal((3, 3)))
    F[21:45] = F[21:45] @ np.diag([1.0, 1.0, -1.0])  # an inverted cluster
    vol = rng.uniform(0.5, 2.0, C)
    mat = np.zeros((C, 6))
    mat[:, 0] = vol
    Rk = np.full((len(bounds) - 1, 3, 3), np.nan)
    cluster_rotations(np.ascontiguousarray(F.transpose(1, 0, 2)), mat, bounds, Rk)
    ref = cluster_rotations_numpy(F, vol, bounds)
    np.testing.assert_allclose(Rk, ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rk), 1.0, atol=1e-12)
    # a cluster that is exactly R times an SPD stretch gives back R
    R = _rot(rng)
    S = np.diag([1.3, 0.8, 1.1])
    F2 = np.broadcast_to(R @ S, (5, 3, 3)).copy()
    out = np.full((1, 3, 3), np.nan)
    cluster_rotations(np.ascontiguousarray(F2.transpose(1, 0, 2)), mat[:5], np.array([0, 5], np.int32), out)
    np.testing.assert_allclose(out[0], R, atol=1e-13)
    assert rotation_angles(out, R[None])[0] < 1e-7


def test_spatial_clusters_are_deterministic_nonempty_and_spatial():
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (500, 3)) * np.array([4.0, 1.0, 1.0])
    lab = spatial_clusters(X, 8)
    np.testing.assert_array_equal(lab, spatial_clusters(X, 8))
    k = lab.max() + 1
    assert k == 8 and np.bincount(lab).min() > 0
    # Lloyd's fixed point: every point is nearest to its own cluster's centroid
    cen = np.array([X[lab == j].mean(0) for j in range(k)])
    nearest = np.argmin(((X[:, None] - cen[None]) ** 2).sum(-1), 1)
    assert np.mean(nearest == lab) > 0.99
    assert spatial_clusters(X[:3], 8).max() <= 2  # never more clusters than points
    np.testing.assert_array_equal(spatial_clusters(X, 1), 0)


def test_warp_matrix_is_the_sum_of_kronecker_rotated_blocks():
    """warp_matrix's one-GEMM form equals sum_k (dR_k x I_r) H_k (dR_k x I_r)^T written out."""
    rng = np.random.default_rng(2)
    k, r = 4, 5
    Hk = []
    for _ in range(k):
        A = rng.standard_normal((3 * r, 3 * r))
        Hk.append(A @ A.T)
    blocks = np.array([H.reshape(3, r, 3, r).transpose(0, 2, 1, 3) for H in Hk])   # (k, 3, 3, r, r)
    dR = np.array([_rot(rng) for _ in range(k)])
    ref = sum(np.kron(R, np.eye(r)) @ H @ np.kron(R, np.eye(r)).T for R, H in zip(dR, Hk))
    out = warp_matrix(blocks.reshape(9 * k, r * r), dR)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    ident = warp_matrix(blocks.reshape(9 * k, r * r), np.broadcast_to(np.eye(3), (k, 3, 3)))
    np.testing.assert_allclose(ident, sum(Hk), rtol=0, atol=1e-12 * np.abs(ref).max())


def test_cluster_blocks_sum_to_the_free_hessian_with_fixed_points():
    """The per-cluster free-coordinate blocks kept by an assembly add up (unwarped) to the free
    Newton Hessian Q^T H Q, H the full elastic Hessian at the same Z, with fixed DOFs removed."""
    model = _bar()
    X = model.rest_points
    s = ReducedSolver(model, 1 / 30, fixed=X[:, 0] < X[:, 0].min() + 1e-9, config=SolverConfig(warp_clusters=5))
    assert s.n_removed > 0 and s.system.n_clusters == 5
    Z = s.system.project(0.05 * np.random.default_rng(3).standard_normal((3, s.K)))
    s.newton.assemble(Z)
    Q = np.kron(np.eye(3), s.basis)
    ref = Q.T @ s.elastic_hessian(Z) @ Q
    k = s.system.n_clusters
    unwarped = warp_matrix(s.newton.warp_blocks, np.broadcast_to(np.eye(3), (k, 3, 3)))
    np.testing.assert_allclose(s.newton.H_free, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    np.testing.assert_allclose(unwarped, ref, rtol=0, atol=1e-11 * np.abs(ref).max())
    # free_cluster_blocks on hand-made buffers: symmetric diagonal blocks, (c, a) = (a, c)^T
    bl = free_cluster_blocks(np.random.default_rng(4).standard_normal((2, s.K, 6 * s.K)), s.basis)
    np.testing.assert_array_equal(bl[:, 0, 0], np.swapaxes(bl[:, 0, 0], 1, 2))
    np.testing.assert_array_equal(bl[:, 2, 1], np.swapaxes(bl[:, 1, 2], 1, 2))


def test_warp_is_exact_for_a_rigid_rotation_of_the_assembled_state():
    """W(R F) = W(F) and F linear in Z: the projected elastic Hessian of a deformed body turned
    rigidly by R is (R x I) H (R x I)^T. The solver assembles at a deformed Z, the body turns by a
    finite R, and the warped lagged matrix equals a fresh assembly at the turned state (round-off;
    the unwarped matrix is off by O(1))."""
    model = _bar(E=(5e4, 2e4, 1e4, 4e4))
    s = ReducedSolver(model, 1 / 30, config=SolverConfig(warp_clusters=6))
    rng = np.random.default_rng(5)
    Z = 0.08 * rng.standard_normal((3, s.K))
    nm = s.newton
    nm.assemble(Z)
    unwarped = nm.H_free.copy()
    R = _rot(rng)
    Zr = _rotate(Z, R)
    s.elastic_term.fill_F(Zr)
    assert nm.warp()
    Q = np.kron(np.eye(3), s.basis)  # the free directions (M-orthonormal, not Euclidean)
    full = s.elastic_hessian(Zr)
    fresh = Q.T @ full @ Q
    scale = np.abs(fresh).max()
    # round-off of Q^T H Q relative to its entries: amplified by |Q|^2 |H| / |Q^T H Q|
    amp = max(1.0, np.linalg.norm(Q, 2) ** 2 * np.abs(full).max() / scale)
    np.testing.assert_allclose(nm.H_free, fresh, rtol=0, atol=1e-10 * scale * amp)
    assert np.abs(unwarped - fresh).max() > 1e-2 * scale  # the rotation matters: the test has teeth
    # the same state again: no cluster has turned, nothing is re-warped (the secant pairs stay)
    v, w = nm.version, s.stats.warps
    assert not nm.warp() and nm.version == v and s.stats.warps == w == 1


@pytest.mark.parametrize("damping", [0.0, 0.02])
def test_warped_rollout_solves_the_same_steps(damping):
    """Warping changes the Newton matrix, not the incremental potential: a sagging cantilever
    simulated with a re-warp at every step matches the unwarped lagged solver and the
    fresh-Hessian one to the Newton tolerance (bound as in test_sim_solver's reuse test: 12 steps x
    ~2 x tol x L in RMS, 10x that per point), and it did warp."""
    X, v = lattice_box([0.2, 0.05, 0.05], [8, 3, 3])
    model = smooth_model(X, v, 4, E=(3e4, 1e4, 1e4, 6e4))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    out = {}
    for name, cfg in (("fresh", SolverConfig(hessian_reuse=False, warp_clusters=0, damping=damping)),
                      ("lagged", SolverConfig(warp_clusters=0, damping=damping)),
                      ("warped", SolverConfig(warp_clusters=8, warp_angle=0.0, damping=damping))):
        s = ReducedSolver(model, 1 / 30, fixed=fixed, config=cfg)
        Zs, _ = s.rollout(13, G)
        assert s.stats.all_converged
        out[name] = (s.frames_to_points(Zs), s)
    L = out["fresh"][1].scale_len
    for name in ("lagged", "warped"):
        assert np.abs(out[name][0] - out["fresh"][0]).max() < 10 * 12 * 2 * 1e-5 * L
    assert out["warped"][1].stats.warps >= 10  # re-warped (nearly) every step
    assert out["lagged"][1].stats.warps == 0
    assert (X[:, 2] - out["fresh"][0][-1, :, 2]).max() > 100 * 12 * 2 * 1e-5 * L  # it did sag
