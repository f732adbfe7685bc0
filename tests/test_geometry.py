"""gdcore.geometry: nearest-neighbour distances and spacing on sets with known answers."""
import numpy as np

from gdcore.geometry import median_spacing, nearest, nn_distances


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
