"""What ``gdgen view`` reads (no browser): run directories, simulate outputs, what-ifs."""
import json

import numpy as np
import pytest

from gdcore.metrics import point_errors
from gdgen.viewer.sources import GROUND_TRUTH, error_scale, kind_of, load_run, load_simulation_dir


def test_run_directory_tracks_are_the_written_predictions(run_dir):
    from scenes.observation import read_observation

    v = load_run(run_dir)
    assert v.kind == "run" and list(v.segments) == ["observed"]
    tracks = v.segments["observed"]
    assert list(tracks) == [GROUND_TRUTH, "offset", "stops"]
    gt = read_observation(run_dir / "bar.h5").observed.points
    np.testing.assert_allclose(tracks[GROUND_TRUTH].frames, gt, atol=1e-6)  # float32 in the file
    np.testing.assert_allclose(tracks["offset"].frames, gt + [0, 0, 0.02], atol=1e-6)
    # the panel rows are the run's table rows (header + the method's own row)
    assert tracks["offset"].row.splitlines()[0].startswith("| method |")
    assert tracks["offset"].row.splitlines()[2].startswith("| offset |")
    assert not v.notes


def test_point_errors_and_shared_scale(run_dir):
    v = load_run(run_dir)
    tracks = v.segments["observed"]
    gt, off, stops = tracks[GROUND_TRUTH], tracks["offset"], tracks["stops"]
    for t in (0, 5, 11):  # a rigid 2 cm shift: every tracked point is exactly 2 cm off
        np.testing.assert_allclose(point_errors(off.frame(t), gt.frame(t)), 0.02, atol=1e-6)
    assert np.all(point_errors(stops.frame(0), gt.frame(0)) < 1e-6)
    # untracked comparison: the distance to the nearest reference point
    np.testing.assert_allclose(point_errors(gt.frame(0)[:5] + [0, 0, 1e-3], gt.frame(0)), 1e-3, atol=1e-12)
    # the colour scale covers the worst method: the stopped bar's tip lags the 8 cm swing
    s = error_scale(tracks, gt)
    tip_lag = np.abs(stops.frame(11) - gt.frame(11))[:, 2].max()
    assert 0.02 <= s <= tip_lag + 1e-12


def test_damaged_prediction_is_named_not_shown(run_dir, tmp_path):
    import shutil

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    npz = d / "methods" / "stops" / "predictions.npz"
    npz.write_bytes(npz.read_bytes()[:-10])
    v = load_run(d)
    assert "stops" not in v.segments["observed"]
    assert any("stops" in n and "predictions.npz" in n for n in v.notes)


def test_changed_scene_is_refused(run_dir, tmp_path):
    import shutil
    from dataclasses import replace

    from scenes.observation import read_observation, write_observation

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    sc = read_observation(d / "bar.h5")
    obs = replace(sc.observed, points=sc.observed.points * 1.01)
    write_observation(d / "bar.h5", replace(sc, observed=obs))
    res = json.loads((d / "results.json").read_text())
    res["scene_spec"] = str(d / "bar.h5")
    (d / "results.json").write_text(json.dumps(res))
    with pytest.raises(ValueError, match="scene_spec.*changed since the run"):
        load_run(d)


def test_kind_of_and_bad_paths(tmp_path, run_dir):
    assert kind_of(run_dir) == "run"
    with pytest.raises(ValueError, match="results.json.*points.npy"):
        kind_of(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such file"):
        kind_of(tmp_path / "missing.pt")
    (tmp_path / "points.npy").write_bytes(b"")
    np.save(tmp_path / "points.npy", np.zeros((3, 4)))
    assert kind_of(tmp_path) == "simulation"
    with pytest.raises(ValueError, match=r"points.npy: expected finite \(T,N,3\)"):
        load_simulation_dir(tmp_path)


def test_simulation_dir_with_mesh(tmp_path):
    T, N = 4, 10
    pts = np.random.default_rng(0).normal(size=(T, N, 3))
    np.save(tmp_path / "points.npy", pts)
    verts = np.random.default_rng(1).normal(size=(T, 6, 3))
    np.save(tmp_path / "mesh_vertices.npy", verts)
    np.save(tmp_path / "mesh_faces.npy", np.array([[0, 1, 2], [3, 4, 5]]))
    v = load_simulation_dir(tmp_path)
    tr = v.segments["simulated"]["simulated"]
    np.testing.assert_array_equal(tr.frames, pts)
    np.testing.assert_array_equal(tr.mesh(3), verts[3])
    np.save(tmp_path / "mesh_faces.npy", np.array([[0, 1, 6]]))  # vertex 6 does not exist
    with pytest.raises(ValueError, match="mesh_vertices.npy: expected"):
        load_simulation_dir(tmp_path)


def test_what_if_physics(tiny_model):
    """From rest with no load the bar stays at rest (the rest state is the equilibrium); a
    force +z on the free end lifts it while the clamped points stay; frame 0 is the rest state."""
    from gdgen.sim.prepare import prepare_simulation
    from gdgen.viewer.poke import Poke

    model, h5 = tiny_model
    poke = Poke(prepare_simulation(model, str(h5), preset="quick", stiffness_scale=1.0, log=lambda *_: None))
    X = poke.rest
    tip = int(np.argmax(X[:, 0]))
    mask = poke.region(tip, 0.03)
    assert mask[tip] and mask.sum() < len(X)
    np.testing.assert_array_equal(mask, np.linalg.norm(X - X[tip], axis=1) <= 0.03)
    still = poke.simulate(mask, (0, 0, 0), (0, 0, 0), 5)
    np.testing.assert_allclose(still.points, np.broadcast_to(X, still.points.shape), atol=1e-9)
    up = poke.simulate(mask, (0, 0, 1.0), (0, 0, 0), 30)
    assert up.diverged is None and up.points.shape == (30, len(X), 3)
    np.testing.assert_allclose(up.points[0], X, atol=1e-12)
    lift = (up.points[1:] - X)[:, mask, 2].mean(1)
    assert lift.max() > 1e-3  # moved along the force
    fixed = poke.scene.fixed
    # the clamped end moves far less than the pushed end (penalty-pinned, not exactly still)
    assert np.abs(up.points[:, fixed] - X[fixed]).max() < 0.1 * np.abs(up.points[:, mask] - X[mask]).max()
    with pytest.raises(ValueError, match="point index"):
        poke.region(len(X), 0.1)
    with pytest.raises(ValueError, match="no part ids"):
        poke.part_region(0)
    with pytest.raises(ValueError, match="finite"):
        poke.simulate(mask, (np.nan, 0, 0), (0, 0, 0), 5)


def test_export_without_the_export_module_says_so(run_dir, monkeypatch):
    """The export button imports scenes.export when pressed; where it is missing the page says so."""
    import sys

    pytest.importorskip("viser")
    from gdgen.viewer.app import build

    monkeypatch.setitem(sys.modules, "scenes.export", None)  # import fails like a missing module
    v = build(run_dir, port=_free_port())
    try:
        assert v.export() == {}
        assert "scenes.export" in v.export_status.content
    finally:
        v.stop()


def _free_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mesh_run_directory_vertices_follow_the_points(mesh_run_dir):
    """The vertices of each track are the mesh skinned to its points: at rest they are the rest
    vertices; the offset method's vertices are the ground truth's shifted by its 2 cm (affine
    skinning reproduces a translation exactly)."""
    from scenes.observation import read_observation

    sc = read_observation(mesh_run_dir / "bar.h5")
    v = load_run(mesh_run_dir)
    tr = v.segments["observed"]
    gt, off = tr[GROUND_TRUTH], tr["offset"]
    assert gt.faces is not None and np.array_equal(off.faces, sc.mesh.faces)
    np.testing.assert_allclose(gt.mesh(0), sc.mesh.vertices, atol=1e-6)
    for t in (0, 11):
        np.testing.assert_allclose(off.mesh(t) - gt.mesh(t), np.broadcast_to([0, 0, 0.02], gt.mesh(t).shape),
                                   atol=1e-6)
    assert gt.mesh(11)[:, 2].min() < gt.mesh(0)[:, 2].min() - 0.05  # the swing reaches the surface


def test_viewer_of_a_mesh_run_offers_mesh_and_points(mesh_run_dir):
    pytest.importorskip("viser")
    from gdgen.viewer.app import build

    v = build(mesh_run_dir, port=_free_port())
    try:
        assert tuple(v.draw_as.options) == ("mesh", "points") and v.draw_as.value == "mesh"
        for mode in ("points", "mesh"):
            v.draw_as.value = mode
        v.layout.value = "overlaid"
        v.frame.value = v.frame.max
        assert v.frame.max == 11
    finally:
        v.stop()


def test_scene_file_found_relative_to_the_run_or_named(run_dir, tmp_path, monkeypatch):
    """A relative scene_spec (compare.py records it as typed) is tried from the current
    directory, the run directory and its parent; otherwise the error says where it looked."""
    import shutil

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    res = json.loads((d / "results.json").read_text())
    res["scene_spec"] = "bar.h5"  # relative to the run directory
    (d / "results.json").write_text(json.dumps(res))
    monkeypatch.chdir(tmp_path.parent)
    assert list(load_run(d).segments["observed"]) == [GROUND_TRUTH, "offset", "stops"]
    res["scene_spec"] = "data/elsewhere.h5"
    (d / "results.json").write_text(json.dumps(res))
    with pytest.raises(FileNotFoundError, match="scene_spec.*data/elsewhere.h5.*run gdgen view from the directory"):
        load_run(d)


def test_splat_model_what_if_deforms_the_splats(tiny_splat_model):
    """A splat scene's what-if carries Sigma_t = F_t Sigma F_t^T: the rest covariances at frame
    0 (F = I), symmetric positive definite after, changed where the bar bent; the page offers
    splats first."""
    pytest.importorskip("viser")
    from gdgen.viewer.app import build
    from scenes.resolve import load_scene

    model, h5 = tiny_splat_model
    g = load_scene(str(h5)).gaussians
    v = build(model, port=_free_port(), scene=str(h5), preset="quick", stiffness_scale=1.0, log=lambda *_: None)
    try:
        assert v.draw_as.options[0] == "splats" and v.draw_as.value == "splats"
        v.force.value = (0.0, 0.0, 1.0)
        v.gravity.value = (0.0, 0.0, 0.0)
        res = v.simulate()
        assert res is not None and res.diverged is None
        cov = res.covariances
        assert cov.shape == (len(res.points), len(g.centres), 3, 3)
        np.testing.assert_allclose(cov[0], g.covariances, atol=1e-12)
        np.testing.assert_allclose(cov, np.swapaxes(cov, -1, -2), atol=1e-15)
        assert np.linalg.eigvalsh(cov[-1]).min() > 0
        assert np.abs(cov[-1] - g.covariances).max() > 1e-3 * np.abs(g.covariances).max()
        v.frame.value = v.frame.max  # draws the splats of the last frame
        v.draw_as.value = "points"
    finally:
        v.stop()


def test_export_calls_export_sequence_with_what_is_shown(mesh_run_dir, tmp_path, monkeypatch):
    """``export what you see`` hands each visible track of the segment to
    scenes.export.export_sequence (imported when pressed) with its frames, mesh and dt."""
    import sys
    import types

    pytest.importorskip("viser")
    from gdgen.viewer.app import build

    calls = []

    def export_sequence(out_dir, formats, points, *, faces=None, vertices=None, gaussians=None, rest_points=None,
                        dt=None, prefix="frame"):
        calls.append(dict(out_dir=out_dir, formats=formats, points=points, faces=faces, vertices=vertices, dt=dt))
        return {f: [out_dir / f"{prefix}_00000.{f}"] for f in formats}

    monkeypatch.setitem(sys.modules, "scenes.export", types.SimpleNamespace(export_sequence=export_sequence))
    v = build(mesh_run_dir, port=_free_port(), export_dir=tmp_path / "exp")
    try:
        v.visible["stops"].value = False
        v.formats.value = "ply, obj"
        out = v.export()
        assert list(out) == [GROUND_TRUTH, "offset"] and [c["formats"] for c in calls] == [["ply", "obj"]] * 2
        shown = v.tracks()
        for c, lab in zip(calls, out):
            np.testing.assert_array_equal(c["points"], shown[lab].frames)
            np.testing.assert_array_equal(c["vertices"], shown[lab].vertices)
            assert c["faces"] is shown[lab].faces and c["dt"] == pytest.approx(v.data.dt)
            assert c["out_dir"].parent == tmp_path / "exp" / "observed"
        assert "wrote 4 files" in v.export_status.content
    finally:
        v.stop()


def test_cli_bad_path_is_one_line(tmp_path, capsys):
    from gdgen.cli import main

    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "results.json" in err and "\n" not in err
