"""Open3D headless snapshots: geometry lands where a pinhole camera puts it."""
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from gdcore.snapshots import Camera, SnapshotError, camera_for, frame_strip, render_mesh, render_points, snapshot_grid

W, H = 320, 240
# camera on -y looking at the origin: image right = +x, image up = +z
CAM = Camera(center=[0.0, 0.0, 0.0], eye=[0.0, -1.0, 0.0], fov=40.0)


def _project(p, cam=CAM, w=W, h=H):
    """Pinhole projection (row, col) of points p (N,3) for CAM: f = (H/2) / tan(fov/2),
    col = W/2 + f x/depth, row = H/2 - f z/depth (depth along +y)."""
    f = (h / 2) / np.tan(np.radians(cam.fov) / 2)
    depth = p[:, 1] - cam.eye[1]
    return np.c_[h / 2 - f * p[:, 2] / depth, w / 2 + f * p[:, 0] / depth]


def _blob(c, n=300, r=0.02, seed=0):
    return np.asarray(c) + np.random.default_rng(seed).uniform(-r, r, size=(n, 3))


def _mask(img, rgb):
    """Pixels close to a pure colour (depth shading only darkens the dominant channel)."""
    img = img.astype(int)
    on = np.array(rgb) > 0
    return (img[..., on] > 120).all(-1) & (img[..., ~on] < 60).all(-1)


def test_points_render_where_projected():
    red, green, blue = _blob([-0.15, 0, 0]), _blob([0.15, 0, 0], seed=1), _blob([0, 0, 0.1], seed=2)
    pts = np.vstack([red, green, blue])
    col = np.repeat([[1, 0, 0], [0, 1, 0], [0, 0, 1]], 300, axis=0).astype(float)
    img = render_points(pts, col, camera=CAM)
    assert img.shape == (H, W, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 2  # not uniform, not two-tone
    assert (img[0, 0] == 255).all()  # white background (post-processing off)
    for blob, rgb in [(red, (1, 0, 0)), (green, (0, 1, 0)), (blue, (0, 0, 1))]:
        m = _mask(img, rgb)
        assert m.sum() > 50
        got = np.argwhere(m).mean(0)
        want = _project(blob.mean(0, keepdims=True))[0]
        # blob +-0.02 m at ~1 m depth with f ~ 330 px: splats spread ~ +-7 px; centroids agree to a few px
        np.testing.assert_allclose(got, want, atol=4.0)


def test_default_camera_centres_the_cloud_and_strip():
    cloud = _blob([1.0, 2.0, 3.0], n=400, r=0.1)
    img = render_points(cloud, (1, 0, 0))
    m = _mask(img, (1, 0, 0))
    assert m.mean() > 0.02
    np.testing.assert_allclose(np.argwhere(m).mean(0), [H / 2, W / 2], atol=12)
    frames = [cloud + [0.3 * t, 0, 0] for t in range(3)]
    strip = frame_strip(frames, (1, 0, 0), camera=Camera([1.3, 2, 3], [1.3, 0, 3], fov=50))
    assert strip.shape == (H, 3 * W, 3)
    cols = [np.argwhere(_mask(strip[:, t * W:(t + 1) * W], (1, 0, 0)))[:, 1].mean() for t in range(3)]
    assert cols[0] < cols[1] < cols[2]  # moving towards +x moves right in the image


def test_mesh_render_shaded_colour():
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    img = render_mesh(s.vertices, s.faces, (0.2, 0.4, 0.9), camera=CAM)
    # the sphere's centre faces the camera: headlight shade ambient + (1-ambient)|n.l| ~ 1
    np.testing.assert_allclose(img[H // 2, W // 2], np.array([0.2, 0.4, 0.9]) * 255, atol=8)
    # silhouette radius ~ f r / d (r = 0.1 m at d = 1 m)
    f = (H / 2) / np.tan(np.radians(CAM.fov) / 2)
    inside = (np.abs(img.astype(int) - 255).sum(-1) > 30)
    radius_px = np.sqrt(inside.sum() / np.pi)
    assert abs(radius_px - f * 0.1 / np.sqrt(1 - 0.1**2)) < 4


def test_blank_render_raises():
    away = Camera(center=[0, -2, 0], eye=[0, -1, 0])  # looking away from the points
    with pytest.raises(SnapshotError, match="uniform"):
        render_points(_blob([0, 0, 0]), camera=away)


def test_snapshot_grid_png(tmp_path):
    from PIL import Image

    x = _blob([0, 0, 0.5], n=200, r=0.1)
    rows = {"ground truth": [x - [0, 0, 0.1 * t] for t in range(3)],
            "method": [x * 1.2 - [0, 0, 0.1 * t] for t in range(3)]}
    p = tmp_path / "grid.png"
    grid = snapshot_grid(rows, p, frame_ids=[0, 5, 10], colours={"ground truth": (1, 0, 0)})
    back = np.asarray(Image.open(p).convert("RGB"))
    np.testing.assert_array_equal(back, grid)
    assert _mask(back, (1, 0, 0)).sum() > 100  # the ground-truth row is red
    blue = (back[..., 2].astype(int) - back[..., 0] > 80)
    rows_red = np.argwhere(_mask(back, (1, 0, 0)))[:, 0]
    assert rows_red.max() < np.argwhere(blue)[:, 0].min()  # ground truth above the method row
    with pytest.raises(ValueError, match="frames"):
        snapshot_grid({"a": [x]}, p, frame_ids=[0, 1])


def test_camera_frames_union():
    a, b = _blob([0, 0, 0]), _blob([2, 0, 0])
    cam = camera_for([a, b])
    np.testing.assert_allclose(cam.center, [1.0, 0, 0], atol=0.03)
    assert np.linalg.norm(cam.eye - cam.center) > cam.radius


def test_render_after_torch_and_taichi_in_fresh_process():
    """Import order that failing GL stacks are sensitive to: torch + taichi (own LLVM) first."""
    code = textwrap.dedent("""
        import numpy as np, torch, taichi as ti
        from gdcore.runtime import ensure_init
        ensure_init()
        from gdcore.snapshots import render_points
        pts = np.random.default_rng(0).uniform(-0.1, 0.1, (300, 3))
        img = render_points(pts, (1, 0, 0))
        red = (img[..., 0] > 120) & (img[..., 1] < 60) & (img[..., 2] < 60)
        rc = np.argwhere(red).mean(0)
        print("RESULT", red.mean(), rc[0], rc[1])
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")][0]
    frac, row, col = map(float, line.split()[1:])
    assert frac > 0.01
    assert abs(row - H / 2) < 15 and abs(col - W / 2) < 15


def test_render_in_process_after_torch_and_taichi():
    import taichi  # noqa: F401
    import torch  # noqa: F401

    from gdcore.runtime import ensure_init

    ensure_init()
    img = render_points(_blob([0, 0, 0]), (0, 1, 0), camera=CAM)
    m = _mask(img, (0, 1, 0))
    np.testing.assert_allclose(np.argwhere(m).mean(0), [H / 2, W / 2], atol=4)


def test_scene_grid_uses_splat_colours(tmp_path):
    from PIL import Image

    from gdcore.snapshots import scene_colours, scene_grid
    from scenes.gaussians import gaussians_from_points
    from scenes.scene import Segment, make_scene

    x = _blob([0, 0, 0.3], n=200, r=0.1)
    g = gaussians_from_points(x, colours=(0.0, 0.8, 0.0), scale=0.01)
    T = 4
    obs = Segment(time=np.arange(T) / 30, gravity=np.array([0, 0, -9.81]),
                  points=np.stack([x - [0, 0, 0.02 * t] for t in range(T)]))
    sc = make_scene("blob", "gaussians", x, gaussians=g, observed=obs)
    np.testing.assert_array_equal(scene_colours(sc), g.colours)
    grid = scene_grid(sc, tmp_path / "s.png", n_cols=3)
    back = np.asarray(Image.open(tmp_path / "s.png").convert("RGB")).astype(int)
    np.testing.assert_array_equal(back, grid)
    green = (back[..., 1] > 120) & (back[..., 0] < 60) & (back[..., 2] < 60)
    assert green.sum() > 300  # splat colour, not the default blue


def test_floor_grid_drawn_below_points():
    cam = Camera(center=[0.0, 0.0, 0.0], eye=[0.0, -1.0, 0.4], fov=40.0, radius=0.2)
    img = render_points(_blob([0, 0, 0.05]), (1, 0, 0), camera=cam, floor_z=-0.05)
    grey = (np.abs(img.astype(int) - 204).max(-1) <= 3)  # grid colour 0.8 * 255
    red = _mask(img, (1, 0, 0))
    assert grey.sum() > 200 and red.sum() > 50
    # the floor is below the points: grid pixels extend further down the image than the blob
    assert np.argwhere(grey)[:, 0].max() > np.argwhere(red)[:, 0].max()


def test_renderer_crash_becomes_snapshot_error(monkeypatch):
    """A broken GL stack segfaults inside Open3D; the child-process probe turns that into an error."""
    import gdcore.snapshots as snap

    monkeypatch.setattr(snap, "_PROBE", {})
    monkeypatch.setattr(snap, "_PROBE_CODE", "import ctypes; ctypes.string_at(0)")  # SIGSEGV like eglInitialize
    monkeypatch.setenv("GDGEN_SNAPSHOT_PROBE", "1")
    with pytest.raises(SnapshotError, match="cannot start"):
        snap.probe_renderer()
    with pytest.raises(SnapshotError, match="cannot start"):  # remembered: no second child
        snap.probe_renderer()


def test_grid_of_two_views_rows_by_frames_and_views(tmp_path):
    """Rows = ground truth + method, columns = frames x views; every tile shows geometry; a
    mesh row is shaded (more than one tone of its colour), per-frame colours reach their frame."""
    import trimesh

    from gdcore.snapshots import VIEWS, error_colours, grid_margins

    s = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    x = _blob([0, 0, 0], n=300, r=0.1)
    rows = {"ground truth": [s.vertices, s.vertices + [0.05, 0, 0]],
            "method": [x, x + [0.05, 0, 0]]}
    err = [np.zeros(len(x)), np.linalg.norm(x, axis=1)]  # frame 0 exact, frame 1 off by |x|
    w, h = 160, 120
    grid = snapshot_grid(rows, tmp_path / "g.png", frame_ids=[0, 7], faces={"ground truth": s.faces},
                         colours={"ground truth": (0.9, 0.3, 0.1), "method": [error_colours(e, 0.1) for e in err]},
                         width=w, height=h, views=VIEWS)
    lab, top = (int(round(m * 100)) for m in grid_margins(True, None))
    n_rows, n_cols = 2, 2 * len(VIEWS)
    assert grid.shape == (top + n_rows * h, lab + n_cols * w, 3)
    tiles = {(r, c): grid[top + r * h:top + (r + 1) * h, lab + c * w:lab + (c + 1) * w].astype(int)
             for r in range(n_rows) for c in range(n_cols)}
    for (r, c), t in tiles.items():
        assert (np.abs(t - 255).sum(-1) > 30).mean() > 0.02, f"tile row {r} column {c} is blank"
    # the mesh is lit: its orange takes many shades (normals differ over the sphere)
    orange = tiles[(0, 0)][(tiles[(0, 0)][..., 0] > tiles[(0, 0)][..., 2] + 40)]
    assert len(np.unique(orange, axis=0)) > 20
    # error colours: frame 0 (zero error) is viridis' dark purple, frame 1 reaches yellow
    dark = np.asarray(error_colours(np.zeros(1), 1.0)[0]) * 255
    def near(t, rgb):  # noqa: E306
        return (np.abs(t - rgb).max(-1) < 40).mean()
    assert near(tiles[(1, 0)], dark) > 0.01 and near(tiles[(1, 0)], [253, 231, 37]) == 0
    assert near(tiles[(1, len(VIEWS))], [253, 231, 37]) > 0.001


def test_lit_mesh_is_brighter_where_it_faces_the_sun():
    """Lambert: the lit shader's brightness follows n . (-key light direction); for CAM (image
    right = +x, up = +z) the key light comes from the upper left, so the sphere's upper-left
    part is brighter than its lower-right part, and it is not the flat headlight shade."""
    import trimesh

    from gdcore.snapshots import key_light_direction

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.1)
    img = render_mesh(s.vertices, s.faces, (0.2, 0.4, 0.9), camera=CAM, lit=True).astype(int)
    d = key_light_direction(CAM)
    assert d[0] > 0 and d[2] < 0  # travels to +x and down: comes from the left and above
    f = (H / 2) / np.tan(np.radians(CAM.fov) / 2)
    r_px = int(f * 0.1 * 0.7)
    ul = img[H // 2 - r_px, W // 2 - r_px // 2:W // 2].sum(-1).mean()
    lr = img[H // 2 + r_px // 2, W // 2 + r_px // 2:W // 2 + r_px].sum(-1).mean()
    assert ul > lr + 30
    assert (np.abs(img - 255).sum(-1) > 30).sum() > 1000  # the sphere is drawn


def test_small_object_far_from_the_framed_centre_is_drawn():
    """A tile of a sequence that moves far (a body falling 13 m) shows the body at rest, small
    and far above the framed centre: the clip planes come from the camera's framing."""
    import trimesh

    s = trimesh.creation.box(extents=(0.58, 0.08, 0.12))
    cam = camera_for([s.vertices, s.vertices - [0, 0, 13.0]])
    for lit in (False, True):
        img = render_mesh(s.vertices, s.faces, camera=cam, lit=lit).astype(int)
        assert (np.abs(img - 255).sum(-1) > 30).sum() >= 5
    img = render_points(s.vertices, (1, 0, 0), camera=cam)
    assert _mask(img, (1, 0, 0)).sum() >= 4
