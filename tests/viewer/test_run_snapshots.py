"""compare.py's snapshots.png on a run directory: ground truth + each method in rows, frames x
two views in columns, optionally coloured by point error."""
import json

import numpy as np


def _copied_run(run_dir, tmp_path):
    """(directory, scene, method records) of a copy of the run directory ``run_dir``."""
    import shutil

    from scenes.observation import read_observation

    d = tmp_path / "run"
    shutil.copytree(run_dir, d)
    return d, read_observation(d / "bar.h5"), json.loads((d / "results.json").read_text())["methods"]


def test_run_snapshots_layout_and_error_colours(run_dir, tmp_path):
    from PIL import Image

    from gdcore.comparison import render_snapshots
    from gdcore.snapshots import VIEWS, grid_margins

    d, scene, methods = _copied_run(run_dir, tmp_path)
    assert render_snapshots(scene, d, methods, n_cols=3) == {}
    img = np.asarray(Image.open(d / "snapshots.png").convert("RGB")).astype(int)
    lab, top = (int(round(m * 100)) for m in grid_margins(True, None))
    assert img.shape == (top + 3 * 240, lab + 3 * len(VIEWS) * 320, 3)  # rows: ground truth, offset, stops
    for r in range(3):
        for c in range(3 * len(VIEWS)):
            tile = img[top + r * 240:top + (r + 1) * 240, lab + c * 320:lab + (c + 1) * 320]
            assert (np.abs(tile - 255).sum(-1) > 30).mean() > 0.002, f"tile {r},{c} blank"
    render_snapshots(scene, d, methods, n_cols=3, colour_by_error=True)
    err = np.asarray(Image.open(d / "snapshots.png").convert("RGB")).astype(int)
    _, top_t = (int(round(m * 100)) for m in grid_margins(True, "title"))
    assert err.shape[0] == top_t + 3 * 240
    # the method that stops at 2/3 of the run is exact at frame 0: viridis dark purple
    stops0 = err[top_t + 2 * 240:top_t + 3 * 240, lab:lab + 320]
    assert (np.abs(stops0 - [68, 1, 84]).max(-1) < 40).mean() > 0.002


def test_mesh_run_snapshots_draw_lit_meshes(mesh_run_dir, tmp_path):
    from PIL import Image

    from gdcore.comparison import render_snapshots
    from gdcore.snapshots import VIEWS, grid_margins

    d, scene, methods = _copied_run(mesh_run_dir, tmp_path)
    assert render_snapshots(scene, d, methods, n_cols=2) == {}
    img = np.asarray(Image.open(d / "snapshots.png").convert("RGB")).astype(int)
    lab, top = (int(round(m * 100)) for m in grid_margins(True, None))
    assert img.shape == (top + 3 * 240, lab + 2 * len(VIEWS) * 320, 3)
    for r in range(3):
        for c in range(2 * len(VIEWS)):
            tile = img[top + r * 240:top + (r + 1) * 240, lab + c * 320:lab + (c + 1) * 320]
            drawn = np.abs(tile - 255).sum(-1) > 30
            assert drawn.mean() > 0.02, f"tile {r},{c} blank"  # a surface, not a few points
            assert len(np.unique(tile[drawn], axis=0)) > 10  # shaded: many tones
