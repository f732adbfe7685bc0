"""`gdgen fit FILE --preset quick` writes a loadable model and a loss-curve PNG."""
import numpy as np

from gdgen.cli import main
from gdgen.fit import load_model
from scenes.observation import read_observation, write_observation
from scenes.scene import Segment, make_scene


def test_cli_fit_writes_model_and_png(tmp_path, capsys):
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (150, 3))
    T = 5
    fr = np.stack([pts + [0.0, 0.0, 0.01 * k] for k in range(T)])  # a rigid lift
    sc = make_scene("cli_scene", "points", pts, observed=Segment(time=np.arange(T) / 30.0,
                                                                  gravity=np.array([0, 0, -9.81]), points=fr))
    h5 = tmp_path / "scene.h5"
    write_observation(h5, sc)
    out = tmp_path / "model.pt"
    rc = main(["fit", str(h5), "--out", str(out), "--preset", "quick", "--steps", "30", "--handles", "3", "--seed", "1"])
    assert rc == 0
    assert out.exists() and (tmp_path / "model_losses.png").exists()
    assert (tmp_path / "model_losses.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = load_model(out, read_observation(h5))
    assert res.field.n_handles == 3 and res.config.steps_stage1 + res.config.steps_stage2 == 30
    assert "fitted cli_scene" in capsys.readouterr().out


def test_cli_bad_file_is_one_line_error(tmp_path, capsys):
    rc = main(["fit", str(tmp_path / "missing.h5"), "--preset", "quick"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err


def test_cli_fit_reports_and_saves_a_hinge_joint_unless_no_joints(tmp_path, capsys):
    """A fixed block and a plate turning about its edge (y = 0, along x): the fit finds the
    hinge, prints it and saves its anchors in the model; --no-joints fits the paper's method."""
    g = np.linspace(-0.1, 0.1, 9)
    body = np.stack(np.meshgrid(g, np.linspace(-0.08, -0.02, 3), [-0.01, 0.01], indexing="ij"), -1).reshape(-1, 3)
    door = np.stack(np.meshgrid(g, np.linspace(0.0, 0.2, 9), [-0.005, 0.005], indexing="ij"), -1).reshape(-1, 3)
    pts = np.concatenate([body, door])
    fixed = np.r_[np.ones(len(body), bool), np.zeros(len(door), bool)]
    T = 6
    fr = []
    for k in range(T):
        c, s = np.cos(0.15 * k), np.sin(0.15 * k)
        R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        fr.append(np.where(fixed[:, None], pts, pts @ R.T))
    sc = make_scene("hinge_cli", "points", pts, fixed=fixed,
                    observed=Segment(time=np.arange(T) / 30.0, gravity=np.array([0, 0, -9.81]), points=np.stack(fr)))
    h5 = tmp_path / "hinge.h5"
    write_observation(h5, sc)
    for extra, expect in (([], True), (["--no-joints"], False)):
        out = tmp_path / f"m{len(extra)}.pt"
        assert main(["fit", str(h5), "--out", str(out), "--preset", "quick", "--steps", "30", *extra]) == 0
        printed = capsys.readouterr().out
        assert ("joint to the fixed body: line joint" in printed) == expect
        m = load_model(out, read_observation(h5)).reduced_model()
        if expect:
            P = m.joint_anchors["points"]
            assert np.abs(P[:, 1:]).max() < 0.01 and np.ptp(P[:, 0]) > 0.15  # on the edge, along x
        else:
            assert m.joint_anchors is None
