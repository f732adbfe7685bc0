"""`gdgen import GEOMETRY TRACKS`: observation files from tracked points (scenes.tracks)."""
import numpy as np
import pytest
import trimesh

from gdgen.cli import main
from scenes.gaussians import gaussians_from_points, write_gs_ply
from scenes.observation import read_observation
from scenes.resolve import load_scene
from scenes.tracks import interpolate_hidden

DT = 0.02


def _cloud(rng, n=120):
    return rng.uniform([-0.1, -0.05, 0.0], [0.1, 0.05, 0.08], (n, 3))


def _swing(X, T=8):
    """A rigid rotation about the y axis through the origin, angle 0.05 t rad at frame t."""
    frames = []
    for t in range(T):
        a = 0.05 * t
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        frames.append(X @ R.T)
    return np.stack(frames)


def _error(capsys, argv):
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def test_point_cloud_tracks_round_trip(tmp_path, capsys):
    rng = np.random.default_rng(0)
    X = _cloud(rng)
    mass = rng.uniform(0.01, 0.02, len(X))
    np.savez(tmp_path / "geo.npz", points=X, mass=mass)
    tracks = _swing(X)
    fixed = X[:, 0] < -0.08
    np.savez(tmp_path / "tracks.npz", tracks=tracks, fixed=fixed)
    out = tmp_path / "obs.h5"
    assert main(["import", str(tmp_path / "geo.npz"), str(tmp_path / "tracks.npz"), "--dt", str(DT),
                 "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "observed T=8 tracked" in printed and f"wrote {out}" in printed
    sc = read_observation(out)
    assert sc.representation == "points" and sc.dt == pytest.approx(DT)
    np.testing.assert_allclose(sc.rest_points, X, atol=1e-7)
    np.testing.assert_allclose(sc.observed.points, tracks, atol=1e-7)  # float32 storage
    np.testing.assert_allclose(sc.observed.time, DT * np.arange(8))
    np.testing.assert_array_equal(sc.fixed, fixed)
    np.testing.assert_allclose(sc.mass, mass)  # the file's masses, every point tracked
    assert main(["validate", str(out)]) == 0


def test_mesh_vertices_tracked_keep_the_mesh(tmp_path):
    box = trimesh.creation.box(extents=[0.2, 0.1, 0.05])
    box.export(tmp_path / "box.obj")
    V = np.asarray(trimesh.load(tmp_path / "box.obj", process=False).vertices)
    tracks = _swing(V, T=5)
    np.save(tmp_path / "t.npy", tracks)
    out = tmp_path / "box.h5"
    assert main(["import", str(tmp_path / "box.obj"), str(tmp_path / "t.npy"), "--dt", str(DT), "-o", str(out),
                 "--density", "500"]) == 0
    sc = read_observation(out)
    assert sc.representation == "mesh" and sc.n_points == len(V)
    np.testing.assert_allclose(sc.mesh.observed_vertices, tracks, atol=1e-7)
    np.testing.assert_array_equal(sc.mesh.faces, np.asarray(box.faces))
    # a watertight mesh: total mass = density x mesh volume (0.2 x 0.1 x 0.05 m^3)
    assert sc.total_mass == pytest.approx(500 * 0.2 * 0.1 * 0.05, rel=1e-6)


def test_splat_subset_with_index_and_interpolated_visibility(tmp_path, capsys):
    rng = np.random.default_rng(1)
    X = _cloud(rng, 80)
    write_gs_ply(tmp_path / "g.ply", gaussians_from_points(X, scale=0.003))
    index = np.sort(rng.choice(80, 30, replace=False))
    T = 6
    # uniform linear motion: hidden positions interpolated linearly are exact
    tracks = X[index][None] + np.arange(T)[:, None, None] * np.array([0.01, 0.0, -0.005])
    vis = np.ones((T, 30), bool)
    vis[2:4, :5] = False
    given = tracks.copy()
    given[~vis] = np.nan
    np.savez(tmp_path / "trk.npz", tracks=given, visibility=vis, index=index, dt=DT)
    out = tmp_path / "g.h5"
    assert main(["import", str(tmp_path / "g.ply"), str(tmp_path / "trk.npz"), "-o", str(out),
                 "--hidden", "interpolate"]) == 0
    assert "10 of 180 point-frames are hidden" in capsys.readouterr().err
    sc = load_scene(str(out))  # the splats come back through the gs_ply attribute
    assert sc.representation == "gaussians" and len(sc.gaussians.centres) == 30
    np.testing.assert_allclose(sc.gaussians.centres, X[index], atol=1e-7)
    np.testing.assert_allclose(sc.observed.points, tracks, atol=1e-6)
    assert sc.dt == pytest.approx(DT)
    # the default writes the visible points of each frame, untracked
    assert main(["import", str(tmp_path / "g.ply"), str(tmp_path / "trk.npz"), "-o", str(tmp_path / "u.h5")]) == 0
    u = read_observation(tmp_path / "u.h5")
    assert not u.observed.tracked and [len(f) for f in u.observed.frames] == vis.sum(1).tolist()
    np.testing.assert_allclose(u.observed.frames[2], tracks[2][vis[2]], atol=1e-6)
    assert main(["validate", str(out), str(tmp_path / "u.h5")]) == 0


def test_interpolate_hidden_holds_the_ends():
    p = np.arange(5, dtype=float)[:, None, None] * np.ones((1, 2, 3))
    vis = np.ones((5, 2), bool)
    vis[[0, 2, 4], 1] = False
    got = interpolate_hidden(np.where(vis[..., None], p, np.nan), vis)
    np.testing.assert_allclose(got[:, 0], p[:, 0])
    np.testing.assert_allclose(got[:, 1, 0], [1, 1, 2, 3, 3])  # held before 1 and after 3, linear at 2


def test_millimetre_hint_and_scale(tmp_path, capsys):
    rng = np.random.default_rng(2)
    X = _cloud(rng)
    np.save(tmp_path / "mm.npy", 1000 * X)
    np.save(tmp_path / "mm_tracks.npy", 1000 * _swing(X, 3))
    argv = ["import", str(tmp_path / "mm.npy"), str(tmp_path / "mm_tracks.npy"), "--dt", str(DT)]
    assert main(argv + ["-o", str(tmp_path / "a.h5")]) == 0
    err = capsys.readouterr().err
    assert "millimetres" in err and "--scale 0.001" in err
    assert main(argv + ["-o", str(tmp_path / "b.h5"), "--scale", "0.001"]) == 0
    assert "millimetres" not in capsys.readouterr().err
    np.testing.assert_allclose(read_observation(tmp_path / "b.h5").rest_points, X, atol=1e-6)


def test_bad_input_is_one_line_naming_the_field(tmp_path, capsys):
    rng = np.random.default_rng(3)
    X = _cloud(rng, 50)
    geo = str(tmp_path / "geo.npy")
    np.save(geo, X)
    tr = _swing(X, 4)

    def tracks_file(name, **arrays):
        p = tmp_path / name
        np.savez(p, **arrays)
        return str(p)

    run = ["import", geo]
    ok = tracks_file("ok.npz", tracks=tr)
    out = ["-o", str(tmp_path / "o.h5")]
    err = _error(capsys, run + [tracks_file("n.npz", tracks=tr[:, :40]), "--dt", "0.1"] + out)
    assert "tracks: expected 50 tracked points" in err and "got 40 points" in err
    nan = tr.copy()
    nan[2, 7] = np.nan
    err = _error(capsys, run + [tracks_file("nan.npz", tracks=nan), "--dt", "0.1"] + out)
    assert "tracks: expected finite positions" in err and "frame 2 point 7" in err
    vis = np.ones((4, 50), bool)
    vis[2, 7] = False  # the same NaN where hidden is fine
    assert main(run + [tracks_file("hid.npz", tracks=nan, visibility=vis), "--dt", "0.1"] + out) == 0
    err = _error(capsys, run + [tracks_file("v.npz", tracks=tr, visibility=np.ones((4, 3), bool)), "--dt", "0.1"] + out)
    assert "visibility: expected a boolean mask (4,50)" in err
    err = _error(capsys, run + [ok] + out)
    assert "dt: expected the time between frames: --dt SECONDS" in err
    err = _error(capsys, run + [ok, "--dt", "-0.1"] + out)
    assert "--dt: expected a finite time step > 0 s" in err
    err = _error(capsys, run + [tracks_file("ix.npz", tracks=tr[:, :3], index=np.array([0, 1, 99])), "--dt", "0.1"]
                 + out)
    assert "index: expected indices of points in [0,50)" in err
    err = _error(capsys, run + [tracks_file("k.npz", positions=tr), "--dt", "0.1"] + out)
    assert "tracks: expected an array 'tracks' (T,N,3)" in err and "positions" in err
    assert main(run + [str(tmp_path / "k.npz"), "--dt", "0.1", "--tracks-key", "positions"] + out) == 0
    err = _error(capsys, run + [tracks_file("off.npz", tracks=tr + [1.0, 0, 0]), "--dt", "0.1"] + out)
    assert "tracks[0]: expected frame 0 on the rest points" in err
    err = _error(capsys, run + [ok, "--dt", "0.1", "-o", str(tmp_path / "o.txt")])
    assert "<extension>: expected an observation file name ending in .h5" in err


def test_mesh_with_repeated_vertices_is_refused_before_writing(tmp_path, capsys):
    """A triangle soup repeats vertices: tracked points must be distinct (the observation's rest points)."""
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 0 0 1", "v 1 0 0", "f 1 2 3", "f 1 3 4", "f 5 3 4"]
    (tmp_path / "soup.obj").write_text("\n".join(lines) + "\n")
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0]], float)
    np.save(tmp_path / "t.npy", np.stack([V, V]))
    out = tmp_path / "soup.h5"
    err = _error(capsys, ["import", str(tmp_path / "soup.obj"), str(tmp_path / "t.npy"), "--dt", "0.1", "-o", str(out)])
    assert "soup.obj: mesh vertices (the tracked points): expected distinct points" in err
    assert not out.exists()
