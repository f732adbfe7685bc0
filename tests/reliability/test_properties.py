"""Property tests (hypothesis): random valid and invalid inputs thrown at the readers and the
metric. Valid observation files load (with consistent shapes, finite values, positive mass and
volume); invalid ones raise :class:`SceneError` and nothing else."""
from __future__ import annotations

import os
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from scenes.errors import SceneError

SETTINGS = settings(max_examples=60, deadline=None, database=None, suppress_health_check=list(HealthCheck))

CORRUPTIONS = ["none", "rest_nan", "observed_inf", "dt", "gravity_shape", "gravity_nan", "observed_shape",
               "missing_rest", "missing_dt", "mass_negative", "mask_length", "string_points", "time_length",
               "frames_group_bad", "floor_nan", "faces_out_of_range"]

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False, width=32)


def _valid_points(raw: np.ndarray) -> np.ndarray:
    """Distinct points spanning 3D: the unique raw points plus a tetrahedron far from them."""
    tet = np.array([[10.0, 0, 0], [11.0, 0, 0], [10.0, 1, 0], [10.0, 0, 1]])
    return np.concatenate([np.unique(raw.reshape(-1, 3), axis=0), tet])


def _write(path, pts, T, corruption, dt_bad, rng):
    import h5py

    n = len(pts)
    with h5py.File(path, "w") as f:
        if corruption != "missing_dt":
            f.attrs["dt"] = dt_bad if corruption == "dt" else 1 / 30
        g = np.array([0.0, 0.0, -9.81])
        if corruption == "gravity_shape":
            g = g[:2]
        if corruption == "gravity_nan":
            g = np.array([0.0, np.nan, -9.81])
        f.attrs["gravity"] = g
        rest = pts.copy()
        if corruption == "rest_nan":
            rest[rng.integers(n), rng.integers(3)] = np.nan
        if corruption == "string_points":
            rest = np.full((n, 3), b"a", "S1")
        if corruption != "missing_rest":
            f.create_dataset("rest/points", data=rest)
        f.create_dataset("rest/mass", data=-np.ones(n) if corruption == "mass_negative" else np.ones(n))
        obs = np.repeat(pts[None], T, 0) + rng.normal(0, 1e-3, (T, n, 3))
        if corruption == "observed_inf":
            obs[rng.integers(T), rng.integers(n), 0] = np.inf
        if corruption == "observed_shape":
            obs = obs[:, : max(n - 1, 0)] if n > 2 else obs[0]
        if corruption == "frames_group_bad":
            fr = f.create_group("observed/frames")
            fr.create_dataset("00000", data=obs[0])
            fr.create_dataset("00001", data=obs[0][:, :2])  # (M,2): not a point set
        else:
            f.create_dataset("observed/points", data=obs)
        f.create_dataset("observed/time", data=np.arange(T + (2 if corruption == "time_length" else 0)) / 30)
        nv = f.create_group("novel")
        nv.attrs["gravity"] = [0.0, 0.0, -9.81]
        nv.attrs["force"] = [1.0, 0.0, 0.0]
        nv.create_dataset("points", data=obs if corruption != "observed_shape" else np.repeat(pts[None], T, 0))
        nv.create_dataset("force_mask", data=np.ones(n + (3 if corruption == "mask_length" else 0), bool))
        if corruption == "floor_nan":
            f.attrs["has_floor"] = True
            f.attrs["floor_z"] = np.nan
        if corruption == "faces_out_of_range":
            f.create_dataset("mesh/vertices", data=pts[:3])
            f.create_dataset("mesh/faces", data=np.array([[0, 1, 5]]))


@SETTINGS
@given(raw=st.lists(st.tuples(finite, finite, finite), min_size=0, max_size=12), T=st.integers(1, 4),
       corruption=st.sampled_from(CORRUPTIONS), dt_bad=st.sampled_from([0.0, -0.1, np.nan, np.inf, -np.inf]),
       seed=st.integers(0, 2**16))
def test_read_observation_loads_valid_rejects_invalid(raw, T, corruption, dt_bad, seed):
    from scenes.observation import read_observation

    pts = _valid_points(np.asarray(raw, float).reshape(-1, 3))
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "obs.h5")
        _write(p, pts, T, corruption, dt_bad, rng)
        if corruption == "none":
            s = read_observation(p)
            n = len(pts)
            assert s.rest_points.shape == (n, 3) and s.observed.points.shape == (T, n, 3)
            assert s.novel.force_mask.shape == (n,) and np.isfinite(s.observed.points).all()
            assert (s.mass > 0).all() and (s.volume > 0).all() and s.dt > 0 and s.bbox_diag > 0
            np.testing.assert_allclose(s.novel.external_force(n).sum(0), [1.0, 0, 0])
        else:
            with pytest.raises(SceneError) as ei:
                read_observation(p)
            assert str(ei.value).startswith(p) and "\n" not in str(ei.value)


@SETTINGS
@given(raw=st.lists(st.tuples(finite, finite, finite), min_size=0, max_size=10),
       dtype=st.sampled_from(["f8", "f4", "i4", "U1", "c16"]), cols=st.sampled_from([2, 3, 4]),
       poison=st.sampled_from([None, np.nan, np.inf]))
def test_point_file_loader_loads_or_raises_scene_error(raw, dtype, cols, poison):
    """Random arrays as .npy point clouds: load (valid) or SceneError, nothing else."""
    from scenes.loaders import load_geometry

    a = np.asarray(raw, float).reshape(-1, 3)
    a = np.concatenate([a, a[:, :1]], 1)[:, :cols] if len(a) else np.zeros((0, cols))
    if poison is not None and len(a) and dtype in ("f8", "f4"):
        a[0, 0] = poison
    arr = a.astype(dtype) if dtype != "U1" else a.astype(str).astype("U1")
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "pts.npy")
        np.save(p, arr)
        try:
            s = load_geometry(p)
        except SceneError as e:
            assert "\n" not in str(e) and str(e).startswith(p)
            return
        # it loaded: then it must be a valid sample set
        assert dtype in ("f8", "f4", "i4") and cols == 3 and poison is None
        assert s.n_points >= 2 and np.isfinite(s.rest_points).all() and (s.mass > 0).all()


point_sets = st.integers(1, 30).flatmap(
    lambda n: st.lists(st.tuples(finite, finite, finite), min_size=n, max_size=n).map(np.array))


@SETTINGS
@given(p=point_sets, q=point_sets, scale=st.floats(1e-3, 1e3))
def test_chamfer_properties(p, q, scale):
    """CD >= 0, CD(p,p) = 0, symmetric, and invariant to a common scaling of points and diag
    (the metric is on coordinates / diag)."""
    from gdcore.metrics import chamfer

    c = chamfer(p, q, 1.0)
    assert np.isfinite(c) and c >= 0
    assert chamfer(p, p, 1.0) == 0.0
    assert chamfer(q, p, 1.0) == pytest.approx(c, rel=1e-12, abs=1e-15)
    assert chamfer(p * scale, q * scale, scale) == pytest.approx(c, rel=1e-9, abs=1e-12)


@SETTINGS
@given(p=point_sets, poison=st.sampled_from([np.nan, np.inf, -np.inf]))
def test_chamfer_rejects_non_finite_points(p, poison):
    from gdcore.metrics import chamfer

    bad = p.copy()
    bad[0, 0] = poison
    with pytest.raises(ValueError):
        chamfer(bad, p, 1.0)


@pytest.mark.parametrize("diag", [0.0, np.nan, -1.0, np.inf])
def test_chamfer_rejects_bad_diag(diag):
    from gdcore.metrics import chamfer

    p = np.eye(3)
    with pytest.raises(ValueError):
        chamfer(p, p + 0.1, diag)
