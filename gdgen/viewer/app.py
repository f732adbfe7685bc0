"""The viser page of ``gdgen view``: one :class:`Viewer` per server.

Scene: z up; each track (the ground truth, each method, a simulation, a what-if) is a point
cloud and, where the input has faces, a mesh, placed side by side along x (or overlaid).
Controls (the panel on the right):

- ``segment`` (run directories: observed / future / novel), ``frame`` slider, ``play``;
- ``layout`` side by side | overlaid, ``draw as`` splats | mesh | points (as the input has
  them), ``point size``;
- ``colour by error``: each point coloured by its distance to the ground truth
  (:func:`gdcore.metrics.point_errors`, viridis on a scale shared by every frame and
  method of the segment, printed in the info panel); points only;
- one checkbox per track; the markdown panel shows each visible method's table row;
- ``export what you see``: the visible tracks of the segment through
  :func:`scenes.export.export_sequence` (formats typed in ``formats``);
- a fitted model adds ``what-if``: the region (points within a radius of a point index, or a
  part id), the total force (N), gravity (m/s^2), frames, and ``simulate``
  (:class:`gdgen.viewer.poke.Poke`), whose result plays at once.
"""
from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np

from gdcore.metrics import point_errors
from gdcore.snapshots import error_colours
from gdgen.viewer.sources import GROUND_TRUTH, Track, ViewData, error_scale

#: track colours (0-255): ground truth dark grey, then one per method
PALETTE = [(70, 70, 70), (31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
           (23, 190, 207), (140, 86, 75), (227, 119, 194), (188, 189, 34)]
REGION_COLOUR = (255, 140, 0)
WHAT_IF = "what-if"


def _u8(c: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(c, float) * 255), 0, 255).astype(np.uint8)


class Viewer:
    """A viser server showing ``data``; with ``poke`` (:class:`gdgen.viewer.poke.Poke`) the
    what-if controls too. ``export_dir``: where ``export what you see`` writes. The handles of
    the controls are public attributes (``frame``, ``play``, ``segment``, ``layout``,
    ``colour_by_error``, ``visible``, ``simulate_button``, ...) so scripts and tests can drive
    the page from the server side."""

    def __init__(self, data: ViewData, *, host: str = "127.0.0.1", port: int = 8080, poke=None,
                 export_dir: str | Path | None = None):
        import viser

        self.data = data
        self.poke = poke
        self.export_dir = Path(export_dir) if export_dir is not None else Path(f"{Path(data.source).stem}_export")
        self.server = viser.ViserServer(host=host, port=port, label=f"gdgen view: {data.title}", verbose=False)
        self.server.scene.set_up_direction("+z")
        self._lock = threading.RLock()
        self._handles: dict[str, dict] = {}
        self._index: dict[str, int] = {}
        self._scales: dict[str, float] = {}  # segment -> error colour scale (m)
        self._spacing: float | None = None
        self._stop = threading.Event()
        self.last_what_if = None
        labels = list(dict.fromkeys(lab for seg in data.segments.values() for lab in seg))
        self._colour = {lab: PALETTE[i % len(PALETTE)] for i, lab in enumerate(labels)}
        self._build_gui(labels)
        self._build_scene()
        self._frame_camera()
        self._player = threading.Thread(target=self._play_loop, daemon=True, name="gdgen-view-play")
        self._player.start()

    # ------------------------------------------------------------------ public
    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return f"http://{self.server.get_host()}:{self.port}"

    def stop(self) -> None:
        self._stop.set()
        self._player.join(timeout=2.0)
        self.server.stop()

    def tracks(self) -> dict[str, Track]:
        return self.data.segments[self.segment.value]

    # ------------------------------------------------------------------ GUI
    def _build_gui(self, labels: list[str]) -> None:
        gui = self.server.gui
        d = self.data
        self.info = gui.add_markdown(f"**{d.title}**")
        segs = list(d.segments)
        self.segment = gui.add_dropdown("segment", segs, initial_value=segs[0], visible=len(segs) > 1)
        T = max(tr.n_frames for tr in d.segments[segs[0]].values())
        self.frame = gui.add_slider("frame", min=0, max=max(T - 1, 1), step=1, initial_value=0)
        self.play = gui.add_checkbox("play", initial_value=False)
        self.layout = gui.add_dropdown("layout", ["side by side", "overlaid"], initial_value="side by side")
        has_mesh = any(tr.faces is not None for seg in d.segments.values() for tr in seg.values()) or \
            (self.poke is not None and self.poke.faces is not None)
        has_splats = any(tr.covariances is not None for seg in d.segments.values() for tr in seg.values())
        modes = (["splats"] if has_splats else []) + (["mesh"] if has_mesh else []) + ["points"]
        self.draw_as = gui.add_dropdown("draw as", modes, initial_value=modes[0])
        self.point_size = gui.add_slider("point size", min=0.1, max=3.0, step=0.1, initial_value=1.0)
        has_ref = any(GROUND_TRUTH in seg and len(seg) > 1 for seg in d.segments.values())
        self.colour_by_error = gui.add_checkbox("colour by error", initial_value=False, disabled=not has_ref,
                                                hint="per-point distance to the ground truth (points)")
        self.visible = {}
        with gui.add_folder("tracks"):
            for lab in labels:
                self.visible[lab] = gui.add_checkbox(lab, initial_value=True)
        self.table = gui.add_markdown("")
        if self.poke is not None:
            self._build_poke_gui()
        with gui.add_folder("export"):
            self.formats = gui.add_text("formats", initial_value="ply", hint="comma-separated: ply, obj, glb, gs")
            self.export_button = gui.add_button("export what you see")
            self.export_status = gui.add_markdown("")
        for h in (self.segment,):
            h.on_update(lambda _: self._on_segment())
        for h in (self.frame, self.layout, self.draw_as, self.point_size, self.colour_by_error, *self.visible.values()):
            h.on_update(lambda _: self._draw())
        self.export_button.on_click(lambda _: self.export())
        self._update_info()

    def _build_poke_gui(self) -> None:
        gui = self.server.gui
        p = self.poke
        rest = p.rest
        diag = float(np.linalg.norm(rest.max(0) - rest.min(0))) or 1.0
        fixed = np.asarray(p.scene.fixed, bool)
        # default region: the point farthest from the fixed points (or the highest point)
        far = np.linalg.norm(rest - rest[fixed].mean(0), axis=1) if fixed.any() else rest[:, 2]
        with gui.add_folder("what-if"):
            options = ["radius around a point"] + [f"part {i}" for i in p.parts]
            self.region_kind = gui.add_dropdown("region", options, initial_value=options[0])
            self.region_point = gui.add_number("point index", initial_value=int(np.argmax(far)), min=0,
                                               max=len(rest) - 1, step=1)
            self.region_radius = gui.add_slider("radius (m)", min=0.0, max=round(diag / 2, 4),
                                                step=round(diag / 200, 6) or 1e-4, initial_value=round(diag / 6, 4))
            self.force = gui.add_vector3("force (N)", initial_value=(0.0, 0.0, 0.0), step=0.1)
            self.gravity = gui.add_vector3("gravity (m/s^2)",
                                           initial_value=tuple(float(g) for g in p.scene.gravity), step=0.1)
            self.n_frames = gui.add_number("frames", initial_value=60, min=2, max=2000, step=1)
            self.simulate_button = gui.add_button("simulate")
            self.poke_status = gui.add_markdown("set a region, a force and gravity, then press simulate")
        for h in (self.region_kind, self.region_point, self.region_radius, self.force):
            h.on_update(lambda _: self._draw())
        self._arrow = None
        self.simulate_button.on_click(lambda _: self.simulate())

    def _n_frames(self) -> int:
        return max(tr.n_frames for tr in self.tracks().values())

    def _update_info(self) -> None:
        d = self.data
        seg = self.segment.value
        lines = [f"**{d.title}** ({d.kind}, {d.source})", ""]
        scale = self._scale()
        if scale:
            lines.append(f"error colours: viridis, 0 (dark) to {scale * 1000:.3g} mm (yellow) "
                         "= the largest 95th-percentile point error of the segment")
        lines += [f"- {n}" for n in d.notes]
        self.info.content = "\n".join(lines)
        rows = [tr.row for lab, tr in self.tracks().items() if tr.row and self.visible[lab].value]
        if rows:
            head = rows[0].splitlines()[:2]
            body = [r.splitlines()[2] for r in rows]
            self.table.content = f"**{seg}**: the table rows of the run (results.md)\n\n" + "\n".join(head + body)
        elif d.kind != "run":
            self.table.content = d.table
        else:
            self.table.content = ""

    # ------------------------------------------------------------------ scene
    def _scale(self) -> float:
        seg = self.segment.value
        if seg not in self._scales:
            self._scales[seg] = error_scale(self.data.segments[seg], self.data.reference(seg))
        return self._scales[seg]

    def _extent(self) -> tuple[np.ndarray, float]:
        """(centre (3,), width along x) of frame 0 of the segment's first track."""
        tr = next(iter(self.tracks().values()))
        x = tr.frame(0)
        lo, hi = x.min(0), x.max(0)
        return 0.5 * (lo + hi), float(max(hi[0] - lo[0], 0.3 * np.linalg.norm(hi - lo), 1e-6))

    def _offsets(self) -> dict[str, np.ndarray]:
        labs = [lab for lab in self.tracks() if self.visible[lab].value]
        _, w = self._extent()
        if self.layout.value == "overlaid":
            return {lab: np.zeros(3) for lab in self.tracks()}
        out = {lab: np.zeros(3) for lab in self.tracks()}
        for i, lab in enumerate(labs):
            out[lab] = np.array([1.3 * w * (i - (len(labs) - 1) / 2), 0.0, 0.0])
        return out

    def _frame_camera(self) -> None:
        c, w = self._extent()
        n = max(1, len(self.tracks()))
        span = 1.3 * w * n
        cam = self.server.initial_camera
        c = c + np.array([0.15 * span, 0.0, 0.0])  # the control panel covers the right of the page
        cam.look_at = tuple(float(v) for v in c)
        cam.position = tuple(float(v) for v in c + np.array([0.0, -0.9 * span, 0.35 * span]))

    def _build_scene(self) -> None:
        """(Re)create the handles of the current segment's tracks."""
        with self._lock:
            for hs in self._handles.values():
                for h in hs.values():
                    h.remove()
            self._handles, self._index = {}, {}
            for i, (lab, tr) in enumerate(self.tracks().items()):
                x = tr.frame(0).astype(np.float32)
                hs = {"points": self.server.scene.add_point_cloud(f"/tracks/{i}/points", x, self._colour[lab],
                                                                  point_size=self._point_size(), point_shape="circle")}
                if tr.faces is not None and tr.vertices is not None:
                    hs["mesh"] = self.server.scene.add_mesh_simple(f"/tracks/{i}/mesh", tr.mesh(0).astype(np.float32),
                                                                   tr.faces, color=self._colour[lab], side="double")
                hs["label"] = self.server.scene.add_label(f"/tracks/{i}/label", lab)
                self._handles[lab] = hs
                self._index[lab] = i
            self.frame.max = max(self._n_frames() - 1, 1)
        self._draw()

    def _point_size(self) -> float:
        """m: ``point size`` x 0.7 x the median spacing of the first track's rest points."""
        if self._spacing is None:
            from gdcore.geometry import median_spacing

            sp = median_spacing(next(iter(self.tracks().values())).frame(0))
            self._spacing = float(sp) if np.isfinite(sp) and sp > 0 else 0.01 * self._extent()[1]
        return float(self.point_size.value) * 0.7 * self._spacing

    def _region_mask(self) -> np.ndarray | None:
        if self.poke is None:
            return None
        kind = self.region_kind.value
        if kind.startswith("part "):
            return self.poke.part_region(int(kind.split()[1]))
        return self.poke.region(int(self.region_point.value), float(self.region_radius.value))

    def _colours_of(self, lab: str, tr: Track, x: np.ndarray, t: int) -> np.ndarray:
        ref = self.data.reference(self.segment.value)
        if self.colour_by_error.value and ref is not None and lab != GROUND_TRUTH:
            return _u8(error_colours(point_errors(x, ref.frame(t)), self._scale()))
        if tr.colours is not None and len(tr.colours) == len(x):
            col = _u8(tr.colours)
        else:
            col = np.broadcast_to(np.array(self._colour[lab], np.uint8), (len(x), 3)).copy()
        mask = self._region_mask()
        if mask is not None and len(mask) == len(x):
            col[mask] = REGION_COLOUR
        return col

    def _draw(self) -> None:
        """Show frame ``frame.value`` of every visible track."""
        with self._lock:
            t = int(self.frame.value)
            offs = self._offsets()
            mesh_mode = self.draw_as.value == "mesh" and not self.colour_by_error.value
            splat_mode = self.draw_as.value == "splats" and not self.colour_by_error.value
            ps = self._point_size()
            c, w = self._extent()
            with self.server.atomic():
                for lab, tr in self.tracks().items():
                    hs = self._handles.get(lab)
                    if hs is None:
                        continue
                    hs_index = self._index[lab]
                    vis = bool(self.visible[lab].value)
                    x = tr.frame(t)
                    p = hs["points"]
                    p.points = x.astype(np.float32)
                    col = self._colours_of(lab, tr, x, t)
                    p.colors = col
                    p.point_size = ps
                    p.position = tuple(offs[lab])
                    has_mesh = "mesh" in hs
                    cov = tr.splat_covariances(t) if splat_mode else None
                    p.visible = vis and not (mesh_mode and has_mesh) and cov is None
                    if cov is not None and vis:
                        # a splat node is replaced as a whole each frame (its buffer packs every splat)
                        hs["splats"] = self.server.scene.add_gaussian_splats(
                            f"/tracks/{hs_index}/splats", x.astype(np.float32), cov, col,
                            np.asarray(tr.opacities, float)[:, None], position=tuple(offs[lab]))
                    elif "splats" in hs:
                        hs.pop("splats").remove()
                    if has_mesh:
                        hs["mesh"].vertices = tr.mesh(t).astype(np.float32)
                        hs["mesh"].position = tuple(offs[lab])
                        hs["mesh"].visible = vis and mesh_mode
                    hs["label"].position = tuple(offs[lab] + np.array([c[0], c[1], x[:, 2].max() + 0.15 * w]))
                    hs["label"].visible = vis
                self._draw_force(t, offs)
        self._update_info()

    def _draw_force(self, t: int, offs: dict) -> None:
        """The what-if force as an arrow from the region's centroid (length: a quarter of the
        bounding-box diagonal, direction of the force); none while the force is zero."""
        if self.poke is None:
            return
        if self._arrow is not None:
            self._arrow.remove()
            self._arrow = None
        f = np.asarray(self.force.value, float)
        mask = self._region_mask()
        tr = self.tracks().get(WHAT_IF)
        if tr is None or mask is None or not mask.any() or not np.linalg.norm(f) > 0:
            return
        x = tr.frame(t)
        diag = float(np.linalg.norm(self.poke.rest.max(0) - self.poke.rest.min(0)))
        a = x[mask].mean(0) + offs.get(WHAT_IF, np.zeros(3))
        b = a + 0.25 * diag * f / np.linalg.norm(f)
        self._arrow = self.server.scene.add_arrows("/what_if/force", np.array([[a, b]]), REGION_COLOUR,
                                                   shaft_radius=0.01 * diag, head_radius=0.025 * diag,
                                                   head_length=0.05 * diag)

    def _on_segment(self) -> None:
        self.play.value = False
        self.frame.value = 0
        self._build_scene()

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            dt = max(float(self.data.dt), 1.0 / 30.0)
            if self.play.value:
                T = self._n_frames()
                self.frame.value = (int(self.frame.value) + 1) % max(T, 1)
            self._stop.wait(dt)

    # ------------------------------------------------------------------ actions
    def simulate(self):
        """Run the what-if of the current controls (:meth:`gdgen.viewer.poke.Poke.simulate`),
        show it as the ``what-if`` track and play it; returns the :class:`~gdgen.viewer.poke.WhatIf`."""
        if self.poke is None:
            raise RuntimeError("simulate: this view has no fitted model")
        self.play.value = False
        self.poke_status.content = "simulating ..."
        try:
            mask = self._region_mask()
            res = self.poke.simulate(mask, self.force.value, self.gravity.value, int(self.n_frames.value))
        except Exception as e:  # shown on the page: the server keeps serving
            self.poke_status.content = f"**error**: {type(e).__name__}: {' '.join(str(e).split())}"
            return None
        self.last_what_if = res
        seg = self.data.segments[WHAT_IF]
        old = seg[WHAT_IF]
        seg[WHAT_IF] = Track(WHAT_IF, res.points, old.colours, res.vertices, old.faces,
                             covariances=res.covariances if old.opacities is not None else None,
                             opacities=old.opacities)
        nw = res.newton
        msg = (f"{len(res.points)} frames, {int(mask.sum())} points pushed with {np.round(res.force, 4).tolist()} N, "
               f"gravity {np.round(res.gravity, 4).tolist()} m/s^2: **{res.seconds:.2f} s** "
               f"(Newton iterations/step {nw.get('newton_iter_mean', 0):.2f})")
        if res.diverged:
            msg += f"; **diverged** after the frames shown: {res.diverged}"
        self.poke_status.content = msg
        self.frame.value = 0
        self._build_scene()
        self.play.value = True
        return res

    def export(self) -> dict:
        """Write the visible tracks of the current segment with :func:`scenes.export.export_sequence`
        under ``export_dir/<segment>/<track>/``; returns {track: {format: [paths]}}."""
        try:
            from scenes.export import export_sequence
        except ImportError as e:
            self.export_status.content = (f"export is not available in this installation (scenes.export could not "
                                          f"be imported: {e})")
            return {}
        formats = [f.strip() for f in self.formats.value.split(",") if f.strip()]
        seg = self.segment.value
        out = {}
        try:
            for lab, tr in self.tracks().items():
                if not self.visible[lab].value or isinstance(tr.frames, list):
                    continue
                d = self.export_dir / _safe(seg) / _safe(lab)
                pts = np.asarray(tr.frames, float)
                out[lab] = export_sequence(d, formats, pts, faces=tr.faces, vertices=tr.vertices,
                                           gaussians=self.data.gaussians, rest_points=self.data.rest_points,
                                           dt=self.data.dt)
        except Exception as e:
            self.export_status.content = f"**export failed**: {type(e).__name__}: {' '.join(str(e).split())}"
            return out
        n = sum(len(v) for r in out.values() for v in r.values())
        self.export_status.content = f"wrote {n} files under {self.export_dir / _safe(seg)}"
        return out


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+-]+", "_", name).strip("_") or "track"


def build(path: str | Path, *, host: str = "127.0.0.1", port: int = 8080, scene: str | None = None,
          preset: str = "default", stiffness_scale: float | None = None, export_dir=None, log=print) -> Viewer:
    """A :class:`Viewer` for ``path`` (a run directory, a simulate output directory or a model file)."""
    from gdgen.viewer.sources import kind_of, load_run, load_simulation_dir

    kind = kind_of(path)
    poke = None
    if kind == "run":
        data = load_run(path)
    elif kind == "simulation":
        data = load_simulation_dir(path)
    else:
        data, poke = model_view(path, scene=scene, preset=preset, stiffness_scale=stiffness_scale, log=log)
    return Viewer(data, host=host, port=port, poke=poke, export_dir=export_dir)


def model_view(model_path, *, scene=None, preset="default", stiffness_scale=None, log=print):
    """(ViewData with the rest state as the ``what-if`` track, :class:`~gdgen.viewer.poke.Poke`)."""
    from gdcore.snapshots import scene_colours
    from gdgen.sim.prepare import prepare_simulation
    from gdgen.viewer.poke import Poke

    t0 = time.perf_counter()
    sim = prepare_simulation(model_path, scene, preset=preset, stiffness_scale=stiffness_scale, log=log)
    poke = Poke(sim)
    sc = sim.scene
    # the first rollout of a process compiles the solver's kernels: do it before the first what-if
    t1 = time.perf_counter()
    poke.simulate(np.zeros(sc.n_points, bool), np.zeros(3), sc.gravity, 2)
    warm = time.perf_counter() - t1
    verts = None if sc.mesh is None else np.asarray(sc.mesh.vertices, float)[None]
    g = sc.gaussians
    splats = {} if g is None or len(g.centres) != sc.n_points else \
        {"covariances": np.asarray(g.covariances, float)[None], "opacities": np.asarray(g.opacities, float)}
    tr = Track(WHAT_IF, poke.rest[None], scene_colours(sc), verts, poke.faces, **splats)
    data = ViewData(title=f"{sc.name}: fitted model {Path(model_path).name}", kind="model",
                    segments={WHAT_IF: {WHAT_IF: tr}}, dt=float(sc.dt),
                    table=(f"stiffness scale {sim.cal['stiffness_scale']:.4g}, damping {sim.cal['damping']:.4g} s "
                           f"(prepared in {time.perf_counter() - t0:.1f} s, of which {warm:.1f} s the first "
                           "rollout's kernel compilation)"),
                    floor_z=None if sc.floor is None else float(sc.floor.z), source=str(model_path),
                    gaussians=sc.gaussians, rest_points=np.asarray(sc.rest_points, float))
    return data, poke
