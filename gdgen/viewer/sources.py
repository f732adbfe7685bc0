"""What the viewer shows, read from a PATH: :class:`ViewData` (NumPy arrays, no viser).

- :func:`load_run`: a ``compare.py`` run directory. The ground truth is the run's scene
  (``results.json``'s ``scene_spec``, loaded with :func:`scenes.resolve.load_scene` and checked
  against the scene digest the run recorded), each method's predictions come from its cache
  entry (``methods/<tag>/predictions.npz``, read through :meth:`gdcore.cache.Entry.load_predictions`,
  which verifies the sha256 recorded when it was written); each method's table row is the one
  :func:`gdcore.comparison.results_markdown` prints.
- :func:`load_simulation_dir`: a ``gdgen simulate`` output directory (``points.npy``,
  ``prediction.h5``, ``mesh_vertices.npy`` / ``mesh_faces.npy``, ``summary.json``).

Every track of a segment has the same number of frames; ``frames`` is (T,N,3) m for tracked
data, or a list of T arrays (M_t,3) m for an untracked ground truth (no correspondence).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gdcore.metrics import point_errors

GROUND_TRUTH = "ground truth"


@dataclass
class Track:
    """One thing to draw over time.

    frames: (T,N,3) m, or a list of T arrays (M_t,3) m (untracked); colours: (N,3) in [0,1]
    (splat colours) or None; vertices: (T,V,3) m mesh vertices with ``faces`` (F,3) int, or
    None; row: the markdown table row of this track (header included), "" if none; splats:
    covariances (T,N,3,3) m^2 per frame or (N,3,3) for every frame, with opacities (N,) in
    (0,1), or None."""

    label: str
    frames: object
    colours: np.ndarray | None = None
    vertices: np.ndarray | None = None
    faces: np.ndarray | None = None
    row: str = ""
    covariances: np.ndarray | None = None
    opacities: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def frame(self, t: int) -> np.ndarray:
        """Points (N,3) m of frame ``t`` (clamped to the last frame)."""
        return np.asarray(self.frames[min(int(t), self.n_frames - 1)], float)

    def splat_covariances(self, t: int) -> np.ndarray | None:
        """Splat covariances (N,3,3) m^2 of frame ``t`` (clamped) or None."""
        c = self.covariances
        if c is None or self.opacities is None:
            return None
        c = np.asarray(c, float)
        return c if c.ndim == 3 else c[min(int(t), len(c) - 1)]

    def mesh(self, t: int) -> np.ndarray | None:
        """Mesh vertices (V,3) m of frame ``t`` (clamped) or None."""
        if self.vertices is None:
            return None
        return np.asarray(self.vertices[min(int(t), len(self.vertices) - 1)], float)


@dataclass
class ViewData:
    """Everything one viewer page shows.

    kind: "run" | "simulation" | "model"; segments: {segment name: {label: Track}} (the ground
    truth first where there is one); dt: s per frame; table: markdown shown in the info panel;
    floor_z: m or None; source: the PATH it came from; gaussians: the scene's splats
    (:class:`scenes.scene.Gaussians`) or None; rest_points: (N,3) m or None (for exports)."""

    title: str
    kind: str
    segments: dict
    dt: float
    table: str = ""
    floor_z: float | None = None
    source: str = ""
    notes: list = field(default_factory=list)
    gaussians: object = None
    rest_points: np.ndarray | None = None

    def reference(self, segment: str) -> Track | None:
        return self.segments[segment].get(GROUND_TRUTH)


def error_scale(tracks: dict, reference: Track | None) -> float:
    """m: the colour scale of :func:`gdcore.snapshots.error_colours` for a segment, the largest 95th-percentile
    per-point error of any track over five evenly spaced frames (shared by every frame so colours
    compare across time and methods); 0 where there is no reference."""
    if reference is None:
        return 0.0
    worst = 0.0
    T = reference.n_frames
    for label, tr in tracks.items():
        if label == GROUND_TRUTH:
            continue
        for t in np.unique(np.linspace(0, T - 1, min(T, 5)).round().astype(int)):
            worst = max(worst, float(np.percentile(point_errors(tr.frame(t), reference.frame(t)), 95)))
    return worst


# --------------------------------------------------------------------------- run directories
def _table_rows(results: dict) -> tuple[str, dict]:
    """(the whole markdown of :func:`gdcore.comparison.results_markdown`, {tag: header + its row})."""
    from gdcore.comparison import results_markdown

    md = results_markdown(results)
    lines = md.splitlines()
    hdr = [i for i, ln in enumerate(lines) if ln.startswith("| method |")]
    rows = {}
    if hdr:
        head = lines[hdr[0]:hdr[0] + 2]
        for tag in results.get("methods", {}):
            mine = [ln for ln in lines if ln.startswith(f"| {tag} |")]
            if mine:
                rows[tag] = "\n".join(head + mine[:1])
    return md, rows


def _run_scene(results: dict, run_dir: Path):
    """The run's scene: ``scene_spec`` as given, or relative to the run directory or its parent."""
    from scenes.resolve import load_scene

    spec = str(results.get("scene_spec") or results.get("scene") or "")
    if not spec:
        raise ValueError(f"{run_dir / 'results.json'}: scene_spec: expected the scene the run compared on, got none")
    candidates = [spec] if os.path.isabs(spec) else [spec, str(run_dir / spec), str(run_dir.parent / spec)]
    for c in candidates:
        if os.path.exists(c):
            return load_scene(c)
    if os.sep in spec or Path(spec).suffix:
        raise FileNotFoundError(f"{run_dir / 'results.json'}: scene_spec: the scene file {spec!r} is neither there "
                                f"from the current directory nor from {run_dir} or its parent; run gdgen view "
                                "from the directory compare.py ran in")
    return load_scene(spec)  # a registry / zoo name (or a one-line error naming it)


def _check_scene(scene, results: dict, run_dir: Path) -> None:
    """Refuse a ground truth other than the one the run's methods were scored against."""
    from gdcore.cache import scene_digest

    recorded = {(rec.get("cache_inputs") or {}).get("scene", {}).get("content_sha256")
                for rec in results.get("methods", {}).values()} - {None}
    if not recorded:
        return
    got = scene_digest(scene)["content_sha256"]
    if got not in recorded:
        raise ValueError(f"{run_dir / 'results.json'}: scene_spec {results.get('scene_spec')!r}: expected the scene "
                         f"content the run compared on (sha256 {sorted(recorded)[0][:12]}), the scene loads as "
                         f"{got[:12]} (it changed since the run; rerun compare.py)")


def _entry_name(rec: dict) -> str | None:
    """The cache entry folder of a method record (from its recorded files)."""
    for rel in rec.get("files") or {}:
        parts = Path(rel).parts
        if len(parts) == 3 and parts[0] == "methods" and parts[2] == "predictions.npz":
            return parts[1]
    return None


def _skinning(scene):
    if scene.mesh is None:
        return None
    from scenes.mesh_skinning import MeshSkinning

    return MeshSkinning.fit(scene.rest_points, scene.mesh.vertices)


def load_run(run_dir: str | os.PathLike) -> ViewData:
    """A ``compare.py`` run directory -> ViewData (segments observed / future / novel that the
    run scored; the ground truth plus every method with predictions for that segment). A mesh
    scene's vertices follow each track's points through :class:`scenes.mesh_skinning.MeshSkinning`
    (the ground truth's observed vertices where the scene has them). A splat scene's splats keep
    their rest covariances at the predicted centres (the runner stores centres only)."""
    from gdcore.cache import Entry
    from gdcore.comparison import SEGMENTS
    from gdcore.snapshots import scene_colours

    run_dir = Path(run_dir)
    path = run_dir / "results.json"
    try:
        results = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no results.json (not a compare.py run directory)") from None
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: expected the JSON compare.py writes ({type(e).__name__}: {e})") from None
    if not isinstance(results, dict) or not isinstance(results.get("methods"), dict):
        raise ValueError(f"{path}: methods: expected an object of method records")
    scene = _run_scene(results, run_dir)
    _check_scene(scene, results, run_dir)
    md, rows = _table_rows(results)
    colours = scene_colours(scene)
    g = scene.gaussians
    splats = {} if g is None or len(g.centres) != scene.n_points else \
        {"covariances": np.asarray(g.covariances, float), "opacities": np.asarray(g.opacities, float)}
    skin = _skinning(scene)
    faces = None if scene.mesh is None else np.asarray(scene.mesh.faces, np.int64)
    notes = []
    preds = {}
    for tag, rec in results["methods"].items():
        name = _entry_name(rec)
        if rec.get("status") != "ok" or name is None:
            notes.append(f"{tag}: no predictions ({rec.get('reason') or rec.get('status')})")
            continue
        try:
            preds[tag] = Entry(run_dir, name).load_predictions(rec)
        except (OSError, ValueError) as e:
            notes.append(f"{tag}: predictions not shown ({e})")
    segments = {}
    for seg_name in SEGMENTS:
        seg = scene.segment(seg_name)
        if seg is None or seg_name not in results.get("frames", {}):
            continue
        gt_frames = seg.points if seg.tracked else list(seg.frames)
        gt_verts = None
        if skin is not None:
            if seg_name == "observed" and scene.mesh.observed_vertices is not None \
                    and len(scene.mesh.observed_vertices) == seg.n_frames:
                gt_verts = np.asarray(scene.mesh.observed_vertices, float)
            elif seg.tracked:
                gt_verts = skin.deform(seg.points)
        tracks = {GROUND_TRUTH: Track(GROUND_TRUTH, gt_frames, colours if seg.tracked else None, gt_verts,
                                      faces if gt_verts is not None else None, **(splats if seg.tracked else {}))}
        for tag, p in preds.items():
            if seg_name not in p:
                continue
            tracks[tag] = Track(tag, p[seg_name], colours, None if skin is None else skin.deform(p[seg_name]),
                                faces, rows.get(tag, ""), **splats)
        segments[seg_name] = tracks
    if not segments:
        raise ValueError(f"{path}: frames: expected at least one segment of the scene, got {results.get('frames')}")
    return ViewData(title=f"{results.get('scene', scene.name)} [{results.get('representation', scene.representation)}]",
                    kind="run", segments=segments, dt=float(scene.dt), table=md,
                    floor_z=None if scene.floor is None else float(scene.floor.z), source=str(run_dir), notes=notes,
                    gaussians=scene.gaussians, rest_points=np.asarray(scene.rest_points, float))


# --------------------------------------------------------------------------- gdgen simulate output
def load_simulation_dir(sim_dir: str | os.PathLike) -> ViewData:
    """A ``gdgen simulate`` output directory -> ViewData with one segment "simulated"."""
    from scenes.observation import read_observation

    sim_dir = Path(sim_dir)
    p = sim_dir / "points.npy"
    if not p.exists():
        raise FileNotFoundError(f"{p}: no points.npy (not a gdgen simulate output directory)")
    pts = np.load(p)
    if pts.ndim != 3 or pts.shape[-1] != 3 or not np.isfinite(pts).all():
        raise ValueError(f"{p}: expected finite (T,N,3) positions, got shape {pts.shape}")
    dt, floor_z, title, rest = 1.0 / 30.0, None, sim_dir.name, None
    obs = sim_dir / "prediction.h5"
    if obs.exists():
        sc = read_observation(obs)
        dt, title, rest = float(sc.dt), f"{sc.name} (simulated)", np.asarray(sc.rest_points, float)
        floor_z = None if sc.floor is None else float(sc.floor.z)
    verts = faces = None
    if (sim_dir / "mesh_vertices.npy").exists() and (sim_dir / "mesh_faces.npy").exists():
        verts = np.load(sim_dir / "mesh_vertices.npy")
        faces = np.load(sim_dir / "mesh_faces.npy")
        if verts.ndim != 3 or len(verts) != len(pts) or faces.ndim != 2 or faces.shape[1] != 3 \
                or (faces.size and (faces.min() < 0 or faces.max() >= verts.shape[1])):
            raise ValueError(f"{sim_dir / 'mesh_vertices.npy'}: expected (T={len(pts)},V,3) vertices with "
                             f"(F,3) faces indexing them, got {verts.shape} and {faces.shape}")
    colours, cov, opac = _splat_sequence(sim_dir / "splats", pts.shape)
    table = ""
    sj = sim_dir / "summary.json"
    if sj.exists():
        try:
            s = json.loads(sj.read_text())
            table = (f"**{s.get('scene', '')}**: {s.get('frames')} frames, gravity {s.get('gravity')} m/s^2, "
                     f"force {s.get('force')} N on {s.get('on') or 'all'}, stiffness scale "
                     f"{s.get('stiffness_scale', float('nan')):.4g}, simulated in {s.get('time_s', float('nan')):.1f} s")
        except (OSError, ValueError, TypeError):
            table = f"{sj}: unreadable"
    tr = Track("simulated", pts, colours, verts, faces, covariances=cov, opacities=opac)
    return ViewData(title=title, kind="simulation", segments={"simulated": {"simulated": tr}}, dt=dt, table=table,
                    floor_z=floor_z, source=str(sim_dir), rest_points=rest)


def _splat_sequence(splat_dir: Path, shape: tuple) -> tuple:
    """(colours (N,3), covariances (T,N,3,3) m^2, opacities (N,)) of a simulate output's
    ``splats/`` 3DGS PLY sequence, or Nones where there is none matching ``shape`` (T,N,3)."""
    if not splat_dir.is_dir():
        return None, None, None
    plys = sorted(splat_dir.glob("*.ply"))
    T, N, _ = shape
    if len(plys) != T:
        return None, None, None
    from scenes.gaussians import read_gs_ply

    gs = [read_gs_ply(p) for p in plys]
    if any(len(g.centres) != N for g in gs):
        return None, None, None
    return (np.asarray(gs[0].colours, float), np.stack([np.asarray(g.covariances, float) for g in gs]),
            np.asarray(gs[0].opacities, float))


def kind_of(path: str | os.PathLike) -> str:
    """"run", "simulation" or "model" for a PATH of ``gdgen view`` (ValueError otherwise)."""
    p = Path(path)
    if p.is_dir():
        if (p / "results.json").exists():
            return "run"
        if (p / "points.npy").exists():
            return "simulation"
        raise ValueError(f"{p}: expected a compare.py run directory (results.json) or a gdgen simulate output "
                         "directory (points.npy), found neither")
    if p.is_file():
        return "model"
    raise FileNotFoundError(f"{p}: no such file or directory")
