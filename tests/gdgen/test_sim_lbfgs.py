"""gdgen.sim.lbfgs: the matrix-form L-BFGS product equals the two-loop recursion, and the
L-BFGS inverse satisfies the secant equation of its newest pair."""
import numpy as np
import pytest

from gdgen.sim.lbfgs import SecantHistory, two_loop_reference


def _spd(n, rng):
    A = rng.standard_normal((n, n))
    return A @ A.T + n * np.eye(n)


@pytest.mark.parametrize("m,n_pairs", [(1, 1), (4, 3), (8, 8), (8, 13), (16, 40)])
def test_matrix_form_equals_two_loop_recursion(m, n_pairs):
    rng = np.random.default_rng(m * 100 + n_pairs)
    n = 30
    A = _spd(n, rng)            # the "true" Hessian the pairs sample
    H0 = np.linalg.inv(_spd(n, rng))  # some other SPD initial inverse
    h0 = lambda v: H0 @ v  # noqa: E731
    hist = SecantHistory(m, n)
    pairs = []
    for _ in range(n_pairs):
        s = rng.standard_normal(n)
        y = A @ s
        hist.add(s, y)
        pairs = (pairs + [(s, y)])[-m:]
    assert len(hist) == min(m, n_pairs)
    for _ in range(3):
        q = rng.standard_normal(n)
        ref = two_loop_reference(q, pairs, h0)
        # both are O(m) sequences of well-conditioned products: agreement to ~1e-12 relative
        np.testing.assert_allclose(hist.apply(q, h0), ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
    # BFGS: the updated inverse maps the newest y onto the newest s exactly
    s, y = pairs[-1]
    np.testing.assert_allclose(hist.apply(y, h0), s, rtol=1e-9, atol=1e-11 * np.abs(s).max())


def test_empty_history_is_the_initial_inverse():
    rng = np.random.default_rng(0)
    H0 = np.linalg.inv(_spd(5, rng))
    q = rng.standard_normal(5)
    np.testing.assert_array_equal(SecantHistory(8, 5).apply(q, lambda v: H0 @ v), H0 @ q)


def test_history_stores_copies_and_keeps_the_newest_m_pairs_oldest_first():
    rng = np.random.default_rng(3)
    hist = SecantHistory(3, 4)
    pairs = []
    s = np.empty(4)
    for k in range(5):
        s[:] = rng.standard_normal(4)  # the caller reuses its buffer: the history must copy
        y = s + 0.1 * rng.standard_normal(4)
        hist.add(s, y)
        pairs.append((s.copy(), y.copy()))
    np.testing.assert_array_equal(hist.S, np.array([p[0] for p in pairs[-3:]]))
    np.testing.assert_array_equal(hist.Y, np.array([p[1] for p in pairs[-3:]]))
    np.testing.assert_allclose(hist.rho, [1.0 / (p[0] @ p[1]) for p in pairs[-3:]], rtol=1e-15)


@pytest.mark.parametrize("n_pairs", [1, 5, 20])
def test_inverse_bfgs_equals_full_memory_recursion_and_stays_spd(n_pairs):
    """InverseBFGS after k pairs is the BFGS inverse built on H0: the limited-memory recursion
    with m >= k pairs gives the same products (it is the same formula, unrolled); the newest pair
    satisfies the secant equation H y = s; H stays symmetric positive definite (s . y > 0)."""
    from gdgen.sim.lbfgs import InverseBFGS

    rng = np.random.default_rng(10 + n_pairs)
    n = 30
    A = _spd(n, rng)
    H0 = np.linalg.inv(_spd(n, rng))
    qn = InverseBFGS(np.tril(H0) + np.triu(np.full((n, n), np.nan), 1))  # only the lower triangle is read
    pairs = []
    for _ in range(n_pairs):
        s = rng.standard_normal(n)
        y = A @ s
        qn.add(s, y)
        pairs.append((s, y))
    assert len(qn) == n_pairs
    h0 = lambda v: H0 @ v  # noqa: E731
    for _ in range(3):
        q = rng.standard_normal(n)
        ref = two_loop_reference(q, pairs, h0)
        # both are O(k) sequences of products with condition ~ cond(A) cond(H0): ~1e-12 relative
        np.testing.assert_allclose(qn.apply(q), ref, rtol=1e-9, atol=1e-11 * np.abs(ref).max())
    s, y = pairs[-1]
    np.testing.assert_allclose(qn.apply(y), s, rtol=1e-9, atol=1e-11 * np.abs(s).max())
    H = qn.matrix()
    np.testing.assert_array_equal(H, H.T)
    assert np.linalg.eigvalsh(H).min() > 0
