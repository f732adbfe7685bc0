"""Observation HDF5 reader/writer."""
import os

import numpy as np
import pytest

from scenes.errors import SceneError
from scenes.observation import read_observation, write_observation

# written by an independent tool (MuJoCo + h5py), not by this project: gzip-compressed
# datasets, extra and string root attributes, a novel segment with a force, rest/mass, mesh/
EXAMPLE = os.path.join(os.path.dirname(__file__), "..", "data", "double_pendulum.h5")


def test_reads_foreign_file_as_is():
    s = read_observation(EXAMPLE)
    assert s.n_points == 800 and s.fixed.sum() == 260
    assert s.observed.points.shape == (50, 800, 3) and s.future.points.shape == (30, 800, 3)
    # future continues the observed run: its first frame is one dt after the last observed frame
    assert s.future.time[0] == pytest.approx(s.observed.time[-1] + s.dt)
    np.testing.assert_allclose(s.observed.points[0], s.rest_points, atol=1e-6)
    assert s.novel.force[2] > 0 and s.novel.force_mask.sum() == 54
    f = s.novel.external_force(s.n_points)
    np.testing.assert_allclose(f.sum(0), s.novel.force)
    assert s.total_mass == pytest.approx(0.752, rel=1e-4)  # file attr total_mass = sum of rest/mass
    assert s.mesh is not None and s.mesh.observed_vertices.shape == (50, 24, 3)
    assert "generator" in s.attrs  # unknown attributes kept


def test_round_trip_and_untracked(tmp_path):
    from scenes.scene import Segment, make_scene

    rng = np.random.default_rng(0)
    pts = rng.uniform(size=(100, 3))
    obs = Segment(time=np.arange(5) / 30, gravity=np.array([0, 0, -9.81]), points=pts[None] + 0.01 * np.arange(5)[:, None, None])
    unt = Segment(time=np.arange(3) / 30, gravity=np.array([0, 0, -9.81]), frames=[rng.uniform(size=(m, 3)) for m in (10, 20, 30)])
    s = make_scene("t", "points", pts, observed=obs, novel=unt)
    p = tmp_path / "s.h5"
    write_observation(p, s)
    r = read_observation(p)
    np.testing.assert_allclose(r.rest_points, pts, atol=1e-6)
    np.testing.assert_allclose(r.mass, s.mass)
    assert r.observed.tracked and not r.novel.tracked
    assert [len(x) for x in r.novel.frames] == [10, 20, 30]


def test_bad_inputs_name_file_and_field(tmp_path):
    import h5py

    p = tmp_path / "bad.h5"
    with h5py.File(p, "w") as f:
        f.attrs["dt"] = 0.0
        f.attrs["gravity"] = [0, 0, -9.81]
        f["rest/points"] = np.zeros((10, 3))
    with pytest.raises(SceneError, match=r"bad.h5: attrs\['dt'\]"):
        read_observation(p)
    with h5py.File(p, "w") as f:
        f.attrs["dt"] = 0.1
        f.attrs["gravity"] = [0, 0, -9.81]
        f["rest/points"] = np.random.rand(10, 3)
        f["observed/points"] = np.random.rand(4, 9, 3)
    with pytest.raises(SceneError, match=r"observed/points: expected shape \(\*,10,3\)"):
        read_observation(p)
    with pytest.raises(SceneError, match="no such file"):
        read_observation(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_bytes(b"not hdf5")
    with pytest.raises(SceneError, match="readable HDF5"):
        read_observation(tmp_path / "junk.h5")


def test_wrong_types_are_clear_errors(tmp_path):
    import h5py

    p = tmp_path / "types.h5"
    with h5py.File(p, "w") as f:
        f.attrs["dt"] = "fast"
        f.attrs["gravity"] = [0, 0, -9.81]
        f["rest/points"] = np.random.rand(10, 3)
    with pytest.raises(SceneError, match=r"attrs\['dt'\]: expected a number"):
        read_observation(p)
    with h5py.File(p, "w") as f:
        f.attrs["dt"] = 0.1
        f.attrs["gravity"] = [0, 0, -9.81]
        f.create_group("rest/points")
    with pytest.raises(SceneError, match=r"rest/points: expected a dataset"):
        read_observation(p)


def test_written_files_have_normal_permissions(tmp_path):
    from scenes.scene import make_scene

    p = tmp_path / "perm.h5"
    write_observation(p, make_scene("p", "points", np.random.rand(10, 3)))
    umask = os.umask(0)
    os.umask(umask)
    assert (os.stat(p).st_mode & 0o777) == (0o666 & ~umask)
