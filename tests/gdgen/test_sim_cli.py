"""`gdgen simulate` end to end and the output writers (points, splats with Sigma' = F Sigma F^T)."""
import json

import numpy as np
import pytest

from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig, handle_index
from gdgen.sim.synthetic import lattice_box, smooth_model
from scenes.scene import make_scene

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")


def test_simulate_cli_writes_points_observation_and_summary(tmp_path):
    fit = pytest.importorskip("gdgen.fit")
    from gdgen.cli import main
    from scenes.observation import read_observation, write_observation

    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    scene = make_scene("clibar", "points", X, volume=np.full(len(X), v), fixed=X[:, 0] < X[:, 0].min() + 1e-9)
    h5 = tmp_path / "bar.h5"
    write_observation(h5, scene)
    scene = read_observation(h5)
    res = fit.fit_eigenmodes_geometry_only(scene, {"preset": "quick", "steps_notraj": 5}, seed=0, progress=False)
    model_path = tmp_path / "bar.pt"
    fit.save_model(model_path, res, scene)
    np.save(tmp_path / "mask.npy", X[:, 0] > X[:, 0].max() - 1e-9)
    out = tmp_path / "sim"
    rc = main(["simulate", str(model_path), "--scene", str(h5), "--frames", "4", "--out", str(out),
               "--stiffness-scale", "1.0", "--gravity", "0", "0", "-9.81", "--force", "0", "0", "1",
               "--on", str(tmp_path / "mask.npy"), "--no-snapshot", "--preset", "quick"])
    assert rc == 0
    pts = np.load(out / "points.npy")
    assert pts.shape == (4, len(X), 3) and np.isfinite(pts).all()
    np.testing.assert_allclose(pts[0], X, atol=1e-6)  # frame 0 is the rest state
    pred = read_observation(out / "prediction.h5")
    np.testing.assert_allclose(pred.observed.points, pts, atol=1e-5)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["newton"]["steps"] == 3
    # bad mask file: one-line error, exit code 2
    np.save(tmp_path / "bad.npy", np.ones(3, bool))
    assert main(["simulate", str(model_path), "--scene", str(h5), "--frames", "2", "--out", str(out),
                 "--stiffness-scale", "1", "--force", "1", "0", "0", "--on", str(tmp_path / "bad.npy"),
                 "--no-snapshot"]) == 2


def test_gaussian_outputs_follow_deformation_gradient(tmp_path):
    gs = pytest.importorskip("scenes.gaussians")
    from gdgen.sim.outputs import write_outputs

    X, v = lattice_box([0.1, 0.1, 0.1], 3)
    model = smooth_model(X, v, 2)
    g = gs.gaussians_from_points(X, scale=0.01)
    scene = make_scene("gs", "gaussians", X, volume=model.volume, gaussians=g)
    s = ReducedSolver(model, 1 / 30)
    z = np.zeros((model.n_handles, 3, 4))
    D = np.array([[0.1, 0.02, 0.0], [0.0, -0.05, 0.0], [0.0, 0.0, 0.03]])
    z[0, :, :3] = D  # constant handle: homogeneous deformation F = I + D everywhere
    Zs = np.stack([np.zeros((3, s.K)), handle_index(z)])
    written = write_outputs(tmp_path, scene, s, Zs, snapshot=False)
    assert "PLYs" in written["gaussians"]
    g1 = gs.read_gs_ply(tmp_path / "splats" / "frame_00001.ply")
    F = np.eye(3) + D
    np.testing.assert_allclose(g1.centres, X @ F.T, atol=1e-6)
    want = F @ g.covariances @ F.T
    # PLY stores float32 log-scales and quaternions: compare at float32 precision
    np.testing.assert_allclose(g1.covariances, want, rtol=1e-4, atol=1e-4 * np.abs(want).max())


def test_simulate_cli_uses_the_solver_a_calibration_fell_back_to(tmp_path, monkeypatch):
    """A calibration whose search fell back to a more robust solver names the settings its
    (s, gamma) needs in ``solver_overrides``; `gdgen simulate` simulates with them, as the
    comparison method does (gdgen.method.calibrated_solver_config). Here the calibration is
    replaced by one that fell back to 3 backward-Euler substeps per frame: 4 frames then take
    3 x 3 Newton-solved steps instead of 3."""
    fit = pytest.importorskip("gdgen.fit")
    import gdgen.sim.calibrate as calibrate_mod
    from gdgen.cli import main
    from scenes.observation import read_observation, write_observation
    from scenes.scene import Segment

    X, v = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    obs = Segment(time=np.arange(4) / 30.0, gravity=np.array([0.0, 0.0, -9.81]), points=np.stack([X] * 4))
    scene = make_scene("clibar", "points", X, volume=np.full(len(X), v), fixed=X[:, 0] < X[:, 0].min() + 1e-9,
                       observed=obs)
    h5 = tmp_path / "bar.h5"
    write_observation(h5, scene)
    scene = read_observation(h5)
    res = fit.fit_eigenmodes_geometry_only(scene, {"preset": "quick", "steps_notraj": 5}, seed=0, progress=False)
    model_path = tmp_path / "bar.pt"
    fit.save_model(model_path, res, scene)
    calls = []

    def fell_back(model, scene_, solver_cfg, calib_cfg):
        calls.append(solver_cfg.substeps)
        return {"stiffness_scale": 1.0, "damping": 0.0, "loss": 0.01, "evaluations": 1, "time_s": 0.0,
                "fallback": "every candidate diverged; robust solver (3 substeps per frame)",
                "solver_overrides": {"substeps": 3 * solver_cfg.substeps}}

    monkeypatch.setattr(calibrate_mod, "calibrate", fell_back)
    out = tmp_path / "sim"
    assert main(["simulate", str(model_path), "--scene", str(h5), "--frames", "4", "--out", str(out),
                 "--no-snapshot", "--preset", "quick"]) == 0
    assert calls == [1]  # the calibration ran (on the plain solver: one step per frame)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["newton"]["steps"] == 3 * 3
    assert summary["solver_overrides"] == {"substeps": 3}
    assert summary["calibration_fallback"].startswith("every candidate diverged")
    assert np.isfinite(np.load(out / "points.npy")).all()


def test_simulate_cli_exports_splats_that_follow_the_model(tmp_path, capsys):
    """``--export gs,ply,glb`` on a splat scene: the 3DGS frames' centres are the simulated points
    and their covariances the ones the model's own deformation gradient gives (the splats/ output);
    ``obj`` on a scene without a mesh is a one-line error before anything is simulated."""
    fit = pytest.importorskip("gdgen.fit")
    import trimesh

    from gdgen.cli import main
    from scenes.gaussians import gaussians_from_points, read_gs_ply, write_gs_ply
    from scenes.resolve import load_scene

    X, _ = lattice_box([0.2, 0.05, 0.05], [8, 2, 2])
    ply = tmp_path / "bar.ply"
    write_gs_ply(ply, gaussians_from_points(X, scale=0.004))
    scene = load_scene(str(ply))
    res = fit.fit_eigenmodes_geometry_only(scene, {"preset": "quick", "steps_notraj": 5}, seed=0, progress=False)
    model_path = tmp_path / "bar.pt"
    fit.save_model(model_path, res, scene)
    out = tmp_path / "sim"
    args = ["simulate", str(model_path), "--scene", str(ply), "--frames", "4", "--out", str(out),
            "--stiffness-scale", "1.0", "--gravity", "0", "0", "0", "--force", "0", "0", "2", "--on", "all",
            "--no-snapshot", "--preset", "quick"]
    capsys.readouterr()
    assert main(args + ["--export", "ply,obj"]) == 2 and not out.exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--export obj" in err and "surface mesh" in err, err
    assert main(args + ["--export", "ply,usdz"]) == 2 and "'usdz'" in capsys.readouterr().err
    assert main(args + ["--export", "gs,ply,glb"]) == 0
    pts = np.load(out / "points.npy")
    exp = out / "exports"
    assert sorted(p.name for p in (exp / "gs").iterdir()) == [f"frame_{t:05d}.ply" for t in range(4)]
    for t in range(4):
        g = read_gs_ply(exp / "gs" / f"frame_{t:05d}.ply")
        ref = read_gs_ply(out / "splats" / f"frame_{t:05d}.ply")
        np.testing.assert_allclose(g.centres, pts[t], atol=1e-6)
        np.testing.assert_allclose(g.covariances, ref.covariances, rtol=1e-5, atol=1e-6 * np.abs(ref.covariances).max())
        np.testing.assert_allclose(trimesh.load(exp / "ply" / f"frame_{t:05d}.ply").vertices, pts[t], atol=1e-6)
    assert pts[-1, :, 2].mean() > pts[0, :, 2].mean()  # the upward force moved the bar: a non-trivial frame
    (geom,) = trimesh.load(exp / "frame.glb").geometry.values()
    np.testing.assert_allclose(geom.vertices, pts[0], atol=1e-6)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["outputs"]["export_gs"].startswith("4 files")
