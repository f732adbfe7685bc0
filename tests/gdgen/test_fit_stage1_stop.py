"""Stage 1 of the GDGen fit stops early (FitConfig.stage1_stop_*): the rule on a loss history,
the rest-shape recon loss its target is relative to, and a fit that stops on an easy scene."""
import numpy as np
import pytest
import torch

from gdgen.fit import FitConfig, fit_gdgen
from gdgen.fit.losses import ObservedFrames
from gdgen.fit.train import rest_recon, stage1_stop
from scenes.scene import Segment, make_scene


def _check_points(hist, window, target, plateau):
    """The step counts at which stage1_stop says stop, checking after every step."""
    return [n for n in range(1, len(hist) + 1) if stage1_stop(hist[:n], window, target, plateau)]


def test_stage1_stop_on_a_plateau_and_not_before():
    window = 10
    # halving every window (50 % per window, far above the 2 % plateau), then flat from step 60
    falling = [0.5 ** (k // window) for k in range(60)]
    hist = falling + [falling[-1]] * 40
    stops = _check_points(hist, window, target=0.0, plateau=0.02)
    # the first window that is entirely flat is steps 60-69; it is compared with 50-59, which is
    # as low (the halving stopped at 50): improvement 0 < 2 % -> stop after 70 steps
    assert stops[0] == 70
    assert all(n % window == 0 for n in stops)        # only on whole windows
    assert _check_points(falling, window, 0.0, 0.02) == []
    # window 0: never
    assert _check_points(hist, 0, 0.0, 0.02) == []


def test_stage1_stop_at_the_target_and_not_in_the_first_window():
    window = 5
    hist = [1.0] * 5 + [0.2] * 5 + [0.01] * 5 + [0.001] * 5
    # below the target 0.05 from the third window on (mean 0.01); the first window is never
    # tested alone (its predecessor does not exist) even when below the target
    why = stage1_stop(hist[:15], window, 0.05, 0.0)
    assert why is not None and "target" in why
    assert stage1_stop(hist[:10], window, 0.05, 0.0) is None      # 0.2 > target, fell 80 %
    assert stage1_stop([0.001] * 5, window, 0.05, 0.0) is None      # one window only
    assert stage1_stop(hist[:14], window, 0.05, 0.0) is None       # not a whole window


def test_rest_recon_is_the_recon_loss_of_the_rest_shape():
    """Tracked: mean_i |x_ti - x_i|^2, so a rigid shift d of every point on every frame gives
    |d|^2; untracked: the Chamfer (both directions) of rest vs the shifted set, for a set of
    spacing >> |d| each point's nearest is its own shifted copy: 2 |d|^2."""
    rest = np.array([[0.0, 0, 0], [1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    d = np.array([0.01, -0.02, 0.005])
    frames = np.stack([rest, rest + d, rest + d])
    seg = Segment(time=np.arange(3) / 30, gravity=np.zeros(3), points=frames)
    obs = ObservedFrames([seg], np.zeros(3), 1.0, len(rest), torch.float64)
    xn = torch.as_tensor(rest)
    assert rest_recon(obs, xn) == pytest.approx(float(d @ d), rel=1e-12)
    useg = Segment(time=np.arange(3) / 30, gravity=np.zeros(3), frames=list(frames))
    uobs = ObservedFrames([useg], np.zeros(3), 1.0, len(rest), torch.float64)
    assert rest_recon(uobs, xn) == pytest.approx(2 * float(d @ d), rel=1e-12)


def _slab_swing(T=10):
    """A 0.2 m slab rotating about its edge (a rigid swing, 0.6 rad over T frames)."""
    g = np.linspace(0, 1, 6)
    pts = np.stack(np.meshgrid(g, g, g[:3], indexing="ij"), -1).reshape(-1, 3) * [0.2, 0.2, 0.04]
    frames = []
    for k in range(T):
        th = 0.6 * k / (T - 1)
        c, s = np.cos(th), np.sin(th)
        frames.append(pts @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]]).T)
    seg = Segment(time=np.arange(T) / 30, gravity=np.array([0.0, 0.0, -9.81]), points=np.stack(frames))
    return make_scene("slab", "points", pts, observed=seg)


def test_fit_stops_stage1_early_on_an_easy_scene_and_runs_it_all_with_window_0():
    scene = _slab_swing()
    base = {"preset": "quick", "steps_stage1": 300, "steps_stage2": 5, "wprev_every": 5}
    res = fit_gdgen(scene, dict(base, stage1_stop_window=25, stage1_stop_frac=0.05), seed=0, progress=False)
    n1 = res.info["steps"][0]
    assert res.info["stage1_stop"] is not None and n1 < 300 and n1 % 25 == 0
    assert len(res.losses["recon"]) == n1 + 5
    # stopped on its target: the last window's recon is <= 0.05^2 of the rest shape's
    obs = ObservedFrames([scene.observed], *_norm(scene), scene.n_points, torch.float64)
    target = 0.05**2 * rest_recon(obs, torch.as_tensor((scene.rest_points - _norm(scene)[0]) / _norm(scene)[1]))
    if "target" in res.info["stage1_stop"]:
        assert np.mean(res.losses["recon"][n1 - 25:n1]) <= target * (1 + 1e-6)
    full = fit_gdgen(scene, dict(base, stage1_stop_window=0), seed=0, progress=False)
    assert full.info["steps"][0] == 300 and full.info["stage1_stop"] is None
    # the same seeded stream: the stopped fit is the prefix of the full one
    np.testing.assert_allclose(full.losses["recon"][:n1], res.losses["recon"][:n1], rtol=1e-6)


def _norm(scene):
    r = np.asarray(scene.rest_points, float)
    lo, hi = r.min(0), r.max(0)
    return 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo))


def test_stage1_stop_settings_are_validated():
    with pytest.raises(ValueError, match="stage1_stop_frac"):
        FitConfig(stage1_stop_frac=1.5)
    with pytest.raises(ValueError, match="stage1_stop_window"):
        FitConfig(stage1_stop_window=-1)
