"""GDGenMethod / SimplicitsMethod through the common method interface (quick preset)."""
import numpy as np
import pytest

from gdcore.methods import Fitted, get_method
from gdgen.sim.synthetic import lattice_box, smooth_model, synthetic_scene

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")
pytest.importorskip("gdgen.fit")


@pytest.fixture(scope="module")
def scene():
    # a cantilever sagging under gravity, simulated by the reduced solver itself (ground truth)
    X, v = lattice_box([0.2, 0.04, 0.04], [10, 2, 2])
    model = smooth_model(X, v, 3, E=(2e5, 0, 0, 0))
    return synthetic_scene(model, X[:, 0] < X[:, 0].min() + 1e-9, n_obs=10, n_future=5, n_novel=5,
                           novel_force=(0.0, 0.0, 1.0), force_mask=X[:, 0] > X[:, 0].max() - 1e-9)


@pytest.mark.parametrize("name", ["simplicits", "gdgen"])
def test_method_fit_and_rollouts(scene, name):
    m = get_method(name)
    fitted = m.fit(scene, {"preset": "quick", "fit": {"steps_stage1": 30, "steps_stage2": 10, "steps_notraj": 30}}, seed=0)
    assert isinstance(fitted, Fitted)
    info = fitted.info
    assert info["stiffness_scale"] > 0 and np.isfinite(info["calibration_loss"])
    assert any("floor" in s for s in info["skipped"])
    for seg in ("observed", "future", "novel"):
        pred = m.rollout(fitted, scene, seg)
        assert pred.shape == (scene.segment(seg).n_frames, scene.n_points, 3)
        assert np.isfinite(pred).all()
        assert info["newton"][seg]["steps"] > 0
    obs = m.rollout(fitted, scene, "observed")
    np.testing.assert_allclose(obs[0], scene.rest_points, atol=1e-12)  # frame 0 = rest
    if name == "gdgen":
        assert "kinematic_fit" in info
