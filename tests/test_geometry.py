"""gdcore.geometry: nearest-neighbour distances and spacing on sets with known answers."""
import numpy as np
import pytest

from gdcore.geometry import knn, median_spacing, nearest, nn_distances


def test_grid_spacing_and_duplicates():
    h = 0.05
    g = np.stack(np.meshgrid(*[np.arange(4) * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(nn_distances(g), h, rtol=1e-12)  # every lattice point: nearest at h
    assert abs(median_spacing(g) - h) < 1e-12
    dup = np.vstack([g, g[:1]])
    assert nn_distances(dup)[0] == 0.0 and abs(median_spacing(dup) - h) < 1e-12  # zeros ignored
    assert np.isnan(median_spacing(np.zeros((3, 3))))


def test_nearest_matches_brute_force():
    rng = np.random.default_rng(0)
    q, p = rng.normal(size=(40, 3)), rng.normal(size=(25, 3))
    d, i = nearest(q, p)
    D = np.linalg.norm(q[:, None] - p[None], axis=-1)
    np.testing.assert_array_equal(i, D.argmin(1))
    np.testing.assert_allclose(d, D.min(1), rtol=1e-12)


def test_knn_matches_brute_force_sorted_and_self_first():
    rng = np.random.default_rng(1)
    q, p = rng.normal(size=(30, 3)), rng.normal(size=(12, 3))
    D = np.linalg.norm(q[:, None] - p[None], axis=-1)
    for k in (1, 5, 12):
        d, i = knn(q, p, k)
        assert d.shape == i.shape == (30, k) and i.dtype == np.int64
        np.testing.assert_array_equal(i, np.argsort(D, 1)[:, :k])  # random points: no ties
        np.testing.assert_allclose(d, np.take_along_axis(D, i, 1), rtol=1e-12)
        assert (np.diff(d, axis=1) >= 0).all()
    d, i = knn(p, p, 3)
    np.testing.assert_array_equal(i[:, 0], np.arange(len(p)))  # each point is its own nearest
    assert (d[:, 0] == 0).all()
    np.testing.assert_array_equal(d[:, 1], nn_distances(p))
    for k in (0, 13):
        with pytest.raises(ValueError, match="knn: k must be in"):
            knn(q, p, k)
