"""Metrics against brute-force references."""
import numpy as np
import pytest

from gdcore.metrics import chamfer, chamfer_and_grad, chamfer_sequence, tracked_l2


def _chamfer_brute(p, q):
    d = ((p[:, None, :] - q[None, :, :]) ** 2).sum(-1)
    return d.min(1).mean() + d.min(0).mean()


@pytest.mark.parametrize("seed", range(5))
def test_chamfer_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(int(rng.integers(1, 60)), 3))
    q = rng.normal(size=(int(rng.integers(1, 60)), 3))
    diag = float(rng.uniform(0.1, 3.0))
    assert chamfer(p, q, diag) == pytest.approx(_chamfer_brute(p / diag, q / diag), rel=1e-12)


def test_chamfer_properties():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    assert chamfer(p, p) == 0.0
    # a uniform shift s of a set: each direction's NN distance is at most |s|
    s = np.array([0.01, 0.0, 0.0])
    assert 0 < chamfer(p, p + s) <= 2 * 0.01**2 + 1e-15
    # normalisation: CD scales as 1/diag^2
    q = rng.normal(size=(40, 3))
    assert chamfer(p, q, 2.0) == pytest.approx(chamfer(p, q) / 4.0)


def test_sequence_and_l2():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(4, 30, 3))
    b = a + np.array([0.0, 0.3, 0.4])  # every point moved by 0.5
    assert tracked_l2(a, b, diag=2.0) == pytest.approx(0.25)
    assert chamfer_sequence(list(a), list(a)) == 0.0
    with pytest.raises(ValueError):
        tracked_l2(a, b[:, :10])


def test_chamfer_gradient_matches_metric():
    # the loss Spring-Gaus and DiffMPM fit with equals the project's metric, and its gradient matches central differences
    rng = np.random.default_rng(0)
    P = rng.normal(size=(30, 3))
    Q = rng.normal(size=(25, 3))
    val, g = chamfer_and_grad(P, Q, 2.0)
    assert val == pytest.approx(chamfer(P, Q, 2.0), rel=1e-12)
    eps = 1e-7
    for i, c in [(0, 0), (5, 2), (17, 1)]:
        d = np.zeros_like(P)
        d[i, c] = eps
        fd = (chamfer(P + d, Q, 2.0) - chamfer(P - d, Q, 2.0)) / (2 * eps)
        assert g[i, c] == pytest.approx(fd, rel=1e-5, abs=1e-9)
