"""Headless Open3D snapshots: point clouds, meshes and splat centres to images / PNG grids.

Rendering uses ``open3d.visualization.rendering.OffscreenRenderer`` (Filament over EGL;
on a machine without a GPU Mesa's llvmpipe renders via ``EGL_PLATFORM=surfaceless``, set
here before open3d is imported if unset). Debian/Ubuntu packages: ``libegl1 libgl1 libgomp1``
(``libgl1`` pulls the llvmpipe driver ``libgl1-mesa-dri`` through ``libglx-mesa0``).

Conventions: z up, world units metres; one camera frames the union of every frame shown
so motion is comparable across rows/columns. Points are drawn with the unlit shader and
Open3D's post-processing off, so a colour given is the colour rendered. Meshes get vertex
normals and are shaded either by a Lambert headlight computed in NumPy (drawn unlit, exact
colours where a surface faces the camera) or, with ``lit=True`` (the comparison figure), by
Filament's lit shader under a key sun light plus ambient light.

One renderer per image size is created lazily and reused for every frame (creating a
Filament renderer costs ~1 s; a frame ~50 ms at 320x240 on 2 CPU cores). A renderer that
cannot start, or a render that comes out uniform although geometry was given, raises
:class:`SnapshotError`: a blank image is never returned silently. Because a broken EGL stack
segfaults inside Open3D rather than raising, the first renderer of a process is preceded by a
one-off probe in a child process (:func:`probe_renderer`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

DEFAULT_COLOUR = (0.12, 0.35, 0.85)
BACKGROUND = (1.0, 1.0, 1.0)


class SnapshotError(RuntimeError):
    """The offscreen renderer could not start or produced an empty image."""


@dataclass
class Camera:
    """Pinhole camera: look from ``eye`` (3,) m at ``center`` (3,) m, ``up`` (3,), vertical
    field of view ``fov`` degrees."""

    center: np.ndarray
    eye: np.ndarray
    up: np.ndarray = None
    fov: float = 35.0
    radius: float | None = None  # bounding-sphere radius (m) of what is framed: fixes depth shading


    def __post_init__(self):
        self.center = np.asarray(self.center, float)
        self.eye = np.asarray(self.eye, float)
        self.up = np.array([0.0, 0.0, 1.0]) if self.up is None else np.asarray(self.up, float)

    @property
    def forward(self) -> np.ndarray:
        d = self.center - self.eye
        return d / np.linalg.norm(d)


def camera_for(frames, *, azimuth: float = -60.0, elevation: float = 20.0, fov: float = 35.0,
               aspect: float = 4 / 3, margin: float = 1.1) -> Camera:
    """Camera framing the union of ``frames`` (list of (N_t,3) arrays, m), z up.

    The eye sits at ``azimuth`` degrees around z from +x and ``elevation`` degrees above the
    horizontal, far enough that the bounding sphere (times ``margin``) fits the narrower of
    the vertical fov and the horizontal fov (from ``aspect`` = width/height).
    """
    pts = np.concatenate([np.asarray(f, float).reshape(-1, 3) for f in frames])
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        raise SnapshotError("camera_for: no finite points to frame")
    lo, hi = pts.min(0), pts.max(0)
    c = 0.5 * (lo + hi)
    r = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
    half_v = np.radians(fov) / 2
    half_h = np.arctan(np.tan(half_v) * aspect)
    dist = margin * r / np.sin(min(half_v, half_h))
    az, el = np.radians(azimuth), np.radians(elevation)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return Camera(center=c, eye=c + dist * d, fov=fov, radius=r)


# ---------------------------------------------------------------------------- renderer
_RENDERER: dict = {"size": None, "r": None}


def _o3d():
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    try:
        import open3d as o3d
        from open3d.visualization import rendering
    except Exception as e:  # missing wheel or missing system GL libraries
        raise SnapshotError(f"open3d could not be imported ({type(e).__name__}: {e}); "
                            "install open3d and the system packages libegl1 libgl1 libgomp1") from e
    return o3d, rendering


_PROBE: dict = {}

_PROBE_CODE = """
import os
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
import numpy as np
from open3d.visualization import rendering
r = rendering.OffscreenRenderer(16, 16)
img = np.asarray(r.render_to_image())
print("GDGEN_RENDER_OK", img.shape)
"""


def probe_renderer(timeout: float = 180.0) -> None:
    """Check once per process, in a child process, that an OffscreenRenderer starts.

    A broken EGL/GL stack does not raise in Open3D: it segfaults or aborts the interpreter
    (e.g. ``eglInitialize failed`` then SIGSEGV), which would take a whole comparison run with
    it. The child absorbs that and this raises :class:`SnapshotError` with its last message.
    Costs ~1-3 s once; ``GDGEN_SNAPSHOT_PROBE=0`` skips it.
    """
    import subprocess
    import sys

    if os.environ.get("GDGEN_SNAPSHOT_PROBE", "1") == "0" or "ok" in _PROBE:
        return
    if "error" in _PROBE:
        raise SnapshotError(_PROBE["error"])
    env = dict(os.environ)
    env.setdefault("EGL_PLATFORM", "surfaceless")
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE_CODE], capture_output=True, text=True, timeout=timeout,
                           env=env)
        ok = r.returncode == 0 and "GDGEN_RENDER_OK" in r.stdout
        why = f"exit code {r.returncode}: " + " | ".join((r.stderr or r.stdout).strip().splitlines()[-2:])
    except subprocess.TimeoutExpired:
        ok, why = False, f"no answer within {timeout:.0f} s"
    if ok:
        _PROBE["ok"] = True
        return
    _PROBE["error"] = (f"the Open3D offscreen renderer cannot start on this machine ({why}); headless "
                       "rendering needs EGL: EGL_PLATFORM=surfaceless and the packages libegl1 libgl1 libgomp1")
    raise SnapshotError(_PROBE["error"])


def get_renderer(width: int, height: int):
    """The process's one OffscreenRenderer, at this size (created once, reused).

    Only one renderer is ever alive: two live Filament renderers abort the interpreter at exit
    (open3d 0.19, "Trying to destroy nonexistent resource"), so a new size replaces the old one.
    """
    key = (int(width), int(height))
    if _RENDERER["size"] != key:
        if _RENDERER["r"] is None:
            probe_renderer()
        o3d, rendering = _o3d()
        release_renderer()
        try:
            r = rendering.OffscreenRenderer(*key)
        except Exception as e:
            raise SnapshotError(f"Open3D OffscreenRenderer({key[0]}x{key[1]}) could not start "
                                f"({type(e).__name__}: {e}); headless rendering needs EGL "
                                "(EGL_PLATFORM=surfaceless, packages libegl1 libgl1 libgomp1)") from e
        r.scene.view.set_post_processing(False)  # exact colours: no tone mapping / colour grading
        r.scene.set_background([*BACKGROUND, 1.0])
        _RENDERER.update(size=key, r=r)
    return _RENDERER["r"]


def release_renderer() -> None:
    """Destroy the shared renderer (a later render creates a new one)."""
    import gc

    r = _RENDERER["r"]
    if r is not None:
        r.scene.clear_geometry()
        _RENDERER.update(size=None, r=None)
        del r
        gc.collect()


def error_colours(err: np.ndarray, scale: float) -> np.ndarray:
    """(N,3) in [0,1]: viridis of err / scale, err (N,) m per-point errors
    (:func:`gdcore.metrics.point_errors`): 0 dark blue, >= scale yellow."""
    from matplotlib import colormaps

    s = np.clip(np.asarray(err, float) / max(float(scale), 1e-12), 0.0, 1.0)
    return np.asarray(colormaps["viridis"](s))[:, :3]


def _colours(colours, n) -> np.ndarray:
    if colours is None:
        colours = DEFAULT_COLOUR
    c = np.asarray(colours, float)
    if c.ndim == 1:
        c = np.broadcast_to(c, (n, 3))
    if c.shape != (n, 3):
        raise ValueError(f"colours must be (3,) or ({n},3) in [0,1], got {c.shape}")
    return np.clip(np.nan_to_num(c, nan=0.5), 0.0, 1.0)


def _finish(r, camera: Camera, width: int, height: int) -> np.ndarray:
    _, rendering = _o3d()
    r.setup_camera(float(camera.fov), camera.center.tolist(), camera.eye.tolist(), camera.up.tolist())
    # clip planes from the camera's framing, not from the geometry drawn in this tile (Open3D's
    # default): a small object far from the framed centre must not fall behind the far plane
    dist = float(np.linalg.norm(camera.center - camera.eye))
    rad = float(camera.radius) if camera.radius else dist
    r.scene.camera.set_projection(float(camera.fov), width / height, max(1e-4 * dist, (dist - 2.0 * rad) * 0.5),
                                  dist + 2.0 * rad, rendering.Camera.FovType.Vertical)
    img = np.array(r.render_to_image(), copy=True)
    if img.ndim != 3 or img.shape[:2] != (height, width):
        raise SnapshotError(f"Open3D returned an image of shape {img.shape}, expected ({height},{width},3)")
    img = img[..., :3].astype(np.uint8)
    if (img == img.reshape(-1, img.shape[-1])[0]).all():
        raise SnapshotError("the render came out uniform although geometry was given "
                            "(broken GL context or geometry outside the camera)")
    return img


def _add_floor(r, camera: Camera, z: float | None) -> None:
    """Light grey grid lines on the plane z (m) around the framed region (a ground cue)."""
    if z is None:
        return
    o3d, rendering = _o3d()
    rad = camera.radius or float(np.linalg.norm(camera.center - camera.eye)) / 3
    c = camera.center
    ticks = np.linspace(-1.5 * rad, 1.5 * rad, 13)
    pts, lines = [], []
    for t in ticks:
        for a, b in (([c[0] + t, c[1] + ticks[0]], [c[0] + t, c[1] + ticks[-1]]),
                     ([c[0] + ticks[0], c[1] + t], [c[0] + ticks[-1], c[1] + t])):
            pts += [[*a, z], [*b, z]]
            lines.append([len(pts) - 2, len(pts) - 1])
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(np.array(pts, float)),
                              o3d.utility.Vector2iVector(np.array(lines, np.int32)))
    ls.paint_uniform_color([0.8, 0.8, 0.8])
    m = rendering.MaterialRecord()
    m.shader = "unlitLine"
    m.line_width = 1.0
    r.scene.add_geometry("floor", ls, m)


def _point_size(width: int) -> float:
    return max(2.0, width / 110.0)


def render_points(points: np.ndarray, colours=None, *, width: int = 320, height: int = 240,
                  camera: Camera | None = None, point_size: float | None = None,
                  depth_shade: float = 0.35, floor_z: float | None = None) -> np.ndarray:
    """Render points (N,3) m with colours (N,3)/(3,) in [0,1] -> (H,W,3) uint8 image.

    ``camera`` defaults to :func:`camera_for` of these points. Non-finite points are skipped.
    Depth cue: colours are scaled by 1 - depth_shade * s, s in [0,1] from the nearest to the
    farthest point of the camera's bounding sphere (0 disables it). ``floor_z`` (m): draw a
    light grey grid on the ground plane z = floor_z.
    """
    o3d, rendering = _o3d()
    pts = np.asarray(points, float).reshape(-1, 3)
    col = _colours(colours, len(pts))
    ok = np.isfinite(pts).all(1)
    pts, col = pts[ok], col[ok]
    if len(pts) == 0:
        raise SnapshotError("render_points: no finite points")
    camera = camera or camera_for([pts], aspect=width / height)
    if depth_shade:
        z = (pts - camera.eye) @ camera.forward
        dist = float(np.linalg.norm(camera.center - camera.eye))
        rad = camera.radius if camera.radius else max(float(np.ptp(z)) / 2, 1e-12)
        s = np.clip((z - (dist - rad)) / (2 * rad), 0.0, 1.0)
        col = col * (1.0 - depth_shade * s)[:, None]
    r = get_renderer(width, height)
    r.scene.clear_geometry()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(col)
    m = rendering.MaterialRecord()
    m.shader = "defaultUnlit"
    m.point_size = float(point_size or _point_size(width))
    r.scene.add_geometry("points", pc, m)
    _add_floor(r, camera, floor_z)
    return _finish(r, camera, width, height)


#: lit meshes: sun illuminance (lux) and image-based ambient intensity of Filament's defaultLit
SUN_LUX, AMBIENT_INTENSITY = 100000.0, 20000.0


def key_light_direction(camera: Camera) -> np.ndarray:
    """(3,) unit direction the key light travels for ``camera``: along the view, downwards and
    towards the image right, so surfaces facing up and to the image left are lit."""
    f = camera.forward
    right = np.cross(f, camera.up)
    right = right / (np.linalg.norm(right) or 1.0)
    d = f - 0.6 * camera.up / (np.linalg.norm(camera.up) or 1.0) + 0.4 * right
    return d / np.linalg.norm(d)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, colours=None, *, width: int = 320, height: int = 240,
                camera: Camera | None = None, ambient: float = 0.35, floor_z: float | None = None,
                lit: bool = False) -> np.ndarray:
    """Render a triangle mesh (vertices (V,3) m, faces (F,3) int) -> (H,W,3) uint8.

    Vertex normals are computed from the faces. Default: colours (V,3)/(3,) in [0,1] shaded per
    vertex in NumPy as c (ambient + (1-ambient) |n . l|) with l the viewing direction (a
    headlight; |.| so either winding lights up), drawn unlit, so a surface facing the camera
    shows its colour exactly. ``lit``: Filament's lit shader instead, a sun of ``SUN_LUX`` along
    :func:`key_light_direction` plus ambient light (surfaces away from the sun darken, the
    colours are no longer exact).
    """
    o3d, rendering = _o3d()
    v = np.asarray(vertices, float).reshape(-1, 3)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(f) == 0 or not np.isfinite(v).all():
        raise SnapshotError("render_mesh: need finite vertices and at least one face")
    camera = camera or camera_for([v], aspect=width / height)
    tm = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f.astype(np.int32)))
    tm.compute_vertex_normals()
    col = _colours(colours, len(v))
    r = get_renderer(width, height)
    r.scene.clear_geometry()
    m = rendering.MaterialRecord()
    if lit:
        tm.vertex_colors = o3d.utility.Vector3dVector(col)
        m.shader = "defaultLit"
        m.base_roughness = 0.8
        m.base_reflectance = 0.2
        sc = r.scene.scene
        sc.set_sun_light(key_light_direction(camera).tolist(), [1.0, 1.0, 1.0], SUN_LUX)
        sc.enable_sun_light(True)
        sc.enable_indirect_light(True)
        sc.set_indirect_light_intensity(AMBIENT_INTENSITY)
    else:
        n = np.asarray(tm.vertex_normals)
        shade = ambient + (1 - ambient) * np.abs(n @ camera.forward)
        tm.vertex_colors = o3d.utility.Vector3dVector(col * shade[:, None])
        m.shader = "defaultUnlit"
    r.scene.add_geometry("mesh", tm, m)
    _add_floor(r, camera, floor_z)
    return _finish(r, camera, width, height)


def render_frame(frame, colours=None, *, faces=None, width=320, height=240, camera=None, floor_z=None,
                 lit: bool = False) -> np.ndarray:
    """Points (or mesh vertices when ``faces`` is given, ``lit`` as in :func:`render_mesh`) of
    one frame -> image."""
    if faces is not None:
        return render_mesh(frame, faces, colours, width=width, height=height, camera=camera, floor_z=floor_z,
                           lit=lit)
    return render_points(frame, colours, width=width, height=height, camera=camera, floor_z=floor_z)


def frame_strip(frames: list, colours=None, *, faces=None, width: int = 320, height: int = 240,
                camera: Camera | None = None, floor_z: float | None = None) -> np.ndarray:
    """Frames (list of (N_t,3) m) side by side under one camera -> (H, W*T, 3) uint8."""
    frames = [np.asarray(f, float) for f in frames]
    if not frames:
        raise ValueError("frame_strip: no frames")
    camera = camera or camera_for(frames, aspect=width / height)
    return np.concatenate([render_frame(f, colours, faces=faces, width=width, height=height, camera=camera,
                                        floor_z=floor_z) for f in frames], axis=1)


#: the two views of a comparison figure: (name, azimuth deg, elevation deg), 90 degrees apart
VIEWS = (("front", -60.0, 20.0), ("side", 30.0, 30.0))


def snapshot_grid(rows: dict, path, *, frame_ids=None, labels: bool = True, colours=None, faces=None,
                  width: int = 320, height: int = 240, camera: Camera | None = None, title: str | None = None,
                  column_labels: list[str] | None = None, floor_z: float | None = None, views=None,
                  lit: bool = False):
    """Write a PNG grid (atomically): one row per entry of ``rows`` (e.g. 'ground truth' then
    each method), one column per frame (per frame and view with ``views``).

    rows: {name: list of frames (N_t,3) m}, every row with len(frame_ids) frames (the frames
    already selected); frame_ids: the frame index of each column, used as column labels
    (default 0..T-1). colours: None, one (3,)/(N,3) array for all rows, or {name: array or a
    list of one (N_t,3) array per frame} (e.g. per-frame error colours, :func:`error_colours`).
    faces: None, (F,3) for every row, or {name: (F,3)} (rows whose frames are mesh vertices).
    One camera frames the union of all frames; ``views``: a sequence of (name, azimuth,
    elevation) (e.g. :data:`VIEWS`): each frame is shown from each, one shared camera per view
    (``camera`` is then ignored). ``column_labels`` replaces the default "frame <id>" titles;
    ``floor_z`` (m) draws the ground plane grid; ``lit``: meshes with the lit shader
    (:func:`render_mesh`). Returns the rendered grid (H_img, W_img, 3) uint8
    (the tiles at x = label margin + c * width, y = top margin + r * height; :func:`grid_margins`).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from gdcore.io import atomic_path

    if not rows:
        raise ValueError("snapshot_grid: no rows")
    rows = {k: [np.asarray(f, float) for f in v] for k, v in rows.items()}
    n_cols = max(len(v) for v in rows.values())
    frame_ids = list(range(n_cols)) if frame_ids is None else list(frame_ids)
    for k, v in rows.items():
        if len(v) != len(frame_ids):
            raise ValueError(f"snapshot_grid: row {k!r} has {len(v)} frames, expected {len(frame_ids)} (frame_ids)")
    every = [f for v in rows.values() for f in v]
    if views:
        cams = [(name, camera_for(every, azimuth=az, elevation=el, aspect=width / height)) for name, az, el in views]
    else:
        cams = [(None, camera or camera_for(every, aspect=width / height))]
    pick = lambda x, k: x.get(k) if isinstance(x, dict) else x  # noqa: E731

    def frame_colours(k, j):
        c = pick(colours, k)
        return c[j] if isinstance(c, (list, tuple)) and len(c) == len(frame_ids) and np.ndim(c[0]) == 2 else c

    cells = {k: [render_frame(f, frame_colours(k, j), faces=pick(faces, k), width=width, height=height, camera=cam,
                              floor_z=floor_z, lit=lit) for j, f in enumerate(v) for _, cam in cams]
             for k, v in rows.items()}
    if views:
        column_labels = [f"{lab}, {name}" for lab in (column_labels or [f"frame {i}" for i in frame_ids])
                         for name, _ in cams]
    nr, nc = len(rows), len(frame_ids) * len(cams)
    dpi = 100
    lab_w, top = grid_margins(labels, title)
    fig = Figure(figsize=(lab_w + nc * width / dpi, top + nr * height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    W, H = fig.get_size_inches()
    for i, (name, imgs) in enumerate(cells.items()):
        for j, img in enumerate(imgs):
            ax = fig.add_axes([(lab_w + j * width / dpi) / W, 1 - (top + (i + 1) * height / dpi) / H,
                               width / dpi / W, height / dpi / H])
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            for s in ax.spines.values():
                s.set_color("0.8")
            if labels and i == 0:
                ax.set_title(column_labels[j] if column_labels else f"frame {frame_ids[j]}", fontsize=9, pad=3)
        if labels:
            y = 1 - (top + (i + 0.5) * height / dpi) / H
            fig.text(0.1 / W, y, name, ha="left", va="center", fontsize=9, wrap=True)
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.05 / H, va="top")
    fig.set_facecolor("white")
    fig.canvas.draw()
    grid = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    tmp, commit = atomic_path(path)
    try:
        from PIL import Image

        Image.fromarray(grid).save(tmp, format="PNG")
        commit()
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise
    return grid


def grid_margins(labels: bool = True, title: str | None = None) -> tuple[float, float]:
    """(left label margin, top margin) in inches (100 px) of :func:`snapshot_grid`'s figure."""
    return (1.3 if labels else 0.0), (0.35 if labels else 0.0) + (0.35 if title else 0.0)


# ---------------------------------------------------------------------------- scenes
def scene_colours(scene):
    """Colours to draw a scene's sample points with: the splat colours (G,3) of a Gaussian
    scene, else None (the default colour)."""
    g = getattr(scene, "gaussians", None)
    if g is not None and len(g.colours) == scene.n_points:
        return np.asarray(g.colours, float)
    return None


def scene_grid(scene, path, *, n_cols: int = 5, width: int = 320, height: int = 240) -> np.ndarray:
    """PNG grid of a scene's segments: one row per segment (observed, future, novel; the
    rest state alone when there is none), ``n_cols`` evenly spaced frames each."""
    segs = scene.segments()
    rows = {}
    for name, seg in segs.items():
        T = seg.n_frames
        cols = np.linspace(0, T - 1, n_cols).round().astype(int).tolist()
        rows[f"{name}\n(T={T}; frames\n{','.join(map(str, cols))})"] = [seg.frame(t) for t in cols]
    labels = [f"{k / max(n_cols - 1, 1):.0%} of segment" for k in range(n_cols)]
    if not rows:
        rows, labels = {"rest": [scene.rest_points]}, ["rest"]
    col = scene_colours(scene)
    tracked = all(s.tracked for s in segs.values())
    return snapshot_grid(rows, path, colours=col if tracked else None, width=width, height=height,
                         title=f"{scene.name} [{scene.representation}]", column_labels=labels,
                         floor_z=None if scene.floor is None else scene.floor.z)


def _bench(n_frames: int = 20) -> dict:
    import time

    import trimesh

    x = np.random.default_rng(0).uniform(-0.1, 0.1, (1500, 3))
    t = time.perf_counter()
    render_points(x)
    out = {"first_render_s": time.perf_counter() - t}
    cam = camera_for([x])
    s = trimesh.creation.icosphere(3, 0.1)
    for name, fn in [("points_N1500_ms", lambda i: render_points(x + 1e-3 * i, (1, 0, 0), camera=cam)),
                     ("mesh_F1280_ms", lambda i: render_mesh(s.vertices * (1 + 0.01 * i), s.faces, camera=cam))]:
        fn(0)
        t = time.perf_counter()
        for i in range(n_frames):
            fn(i)
        out[name] = (time.perf_counter() - t) / n_frames * 1000
    return out


def main(argv=None) -> int:
    """``python -m gdcore.snapshots SCENE_OR_FILE [--out PNG]`` renders a scene's segments;
    ``--bench`` prints milliseconds per frame (320x240, warm renderer)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m gdcore.snapshots", description=main.__doc__)
    p.add_argument("scene", nargs="?", help="observation .h5, geometry file or built-in scene name")
    p.add_argument("--out", default=None, help="PNG path (default: SCENE.png in the current directory)")
    p.add_argument("--bench", action="store_true", help="time rendering instead")
    a = p.parse_args(argv)
    if a.bench:
        for k, v in _bench().items():
            print(f"{k}: {v:.3g}")
        return 0
    if not a.scene:
        p.error("give a scene or --bench")
    from scenes.resolve import load_scene

    sc = load_scene(a.scene)
    out = a.out or f"{sc.name}.png"
    scene_grid(sc, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
