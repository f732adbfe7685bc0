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
