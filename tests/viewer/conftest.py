"""Small inputs for ``gdgen view``: a run directory in compare.py's format and a tiny fitted model."""
import numpy as np
import pytest


def bar_scene(name="viewbar", n=(8, 2, 2), extents=(0.2, 0.05, 0.05), mesh: bool = False):
    """A bar of lattice points clamped at its -x end (a MuJoCo-free scene); ``mesh``: with its
    box surface as a triangle mesh (a "mesh" scene)."""
    from gdgen.sim.synthetic import lattice_box
    from scenes.scene import MeshData, make_scene

    X, v = lattice_box(list(extents), list(n))
    kw = {}
    if mesh:
        import trimesh

        box = trimesh.creation.box(extents=extents).subdivide()
        kw["mesh"] = MeshData(np.asarray(box.vertices, float), np.asarray(box.faces, np.int64))
    return make_scene(name, "mesh" if mesh else "points", X, volume=np.full(len(X), v),
                      fixed=X[:, 0] < X[:, 0].min() + 1e-9, **kw)


def write_run_dir(out, scene_h5, scene, predictions: dict) -> dict:
    """A compare.py run directory for ``scene`` (read back from ``scene_h5``) with one cache entry
    per method of ``predictions`` ({tag: {segment: (T,N,3)}}), written with the runner's own
    writers (prediction files, checksummed result.json, results.json scored by gdcore.metrics)."""
    from gdcore.cache import Entry, scene_digest, write_npz_atomic
    from gdcore.comparison import score_predictions, trivial_predictions, write_predictions
    from gdcore.io import write_json_atomic

    results = {"scene": scene.name, "scene_spec": str(scene_h5), "representation": scene.representation,
               "n_points": scene.n_points, "frames": {k: s.n_frames for k, s in scene.segments().items()},
               "bbox_diag_m": scene.bbox_diag, "seed": 0, "preset": "quick", "arch": "cpu", "methods": {},
               "trivial": {k: score_predictions(scene, v) for k, v in trivial_predictions(scene).items()}}
    digest = scene_digest(scene, str(scene_h5))
    for tag, preds in predictions.items():
        entry = Entry(out, tag)
        write_predictions(entry.path(entry.h5), scene, preds)
        write_npz_atomic(entry.path(entry.npz), preds)
        rec = {"method": tag, "status": "ok", "reason": "", "fit_time_s": 0.1, "peak_rss_mb": 1.0,
               "segments": {k: {"status": "ok", "rollout_time_s": 0.01, **v}
                            for k, v in score_predictions(scene, preds).items()},
               "files": entry.file_records([entry.h5, entry.npz]), "cache_inputs": {"scene": digest},
               "code_version": "test"}
        results["methods"][tag] = entry.commit(rec)
    write_json_atomic(out / "results.json", results)
    return results


def _swinging_bar_run(out, mesh: bool):
    from dataclasses import replace

    from scenes.observation import read_observation, write_observation
    from scenes.scene import Segment

    sc = bar_scene(mesh=mesh)
    X = sc.rest_points
    T = 12
    s = (X[:, 0] - X[:, 0].min()) / np.ptp(X[:, 0])
    gt = np.stack([X + np.outer(s**2, [0, 0, -0.08 * t / (T - 1)]) for t in range(T)])
    sc = replace(sc, observed=Segment(time=np.arange(T) * sc.dt, gravity=sc.gravity, points=gt))
    h5 = out / "bar.h5"
    write_observation(h5, sc)
    sc = read_observation(h5)
    late = gt.copy()
    late[2 * T // 3:] = late[2 * T // 3 - 1]
    write_run_dir(out, h5, sc, {"offset": {"observed": gt + [0, 0, 0.02]}, "stops": {"observed": late}})
    return out


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory):
    """A run directory: the bar swinging down (observed, 12 frames) and two methods, one
    offset (+2 cm in z, the same error at every point) and one exact but for its last third."""
    return _swinging_bar_run(tmp_path_factory.mktemp("run"), mesh=False)


@pytest.fixture(scope="session")
def mesh_run_dir(tmp_path_factory):
    """:func:`run_dir` on the bar with its surface mesh."""
    return _swinging_bar_run(tmp_path_factory.mktemp("meshrun"), mesh=True)


def _tiny_model(d, splats: bool):
    fit = pytest.importorskip("gdgen.fit")
    from dataclasses import replace

    from scenes.gaussians import gaussians_from_points, write_gs_ply
    from scenes.observation import write_observation
    from scenes.resolve import load_scene

    h5 = d / "bar.h5"
    sc = bar_scene()
    if splats:  # a splat scene: the sample points are the splat centres (gs_ply names the PLY)
        write_gs_ply(d / "bar.ply", gaussians_from_points(sc.rest_points, colours=(0.1, 0.7, 0.2)))
        sc = replace(sc, representation="gaussians", attrs={"gs_ply": "bar.ply"})
    write_observation(h5, sc)
    sc = load_scene(str(h5))
    res = fit.fit_eigenmodes_geometry_only(sc, {"preset": "quick", "steps_notraj": 5}, seed=0, progress=False)
    fit.save_model(d / "bar.pt", res, sc)
    return d / "bar.pt", h5


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """(model .pt, scene .h5) of a geometry-only fit of the clamped bar (5 steps)."""
    return _tiny_model(tmp_path_factory.mktemp("model"), splats=False)


@pytest.fixture(scope="session")
def tiny_splat_model(tmp_path_factory):
    """:func:`tiny_model` of the bar as 3D Gaussian splats."""
    return _tiny_model(tmp_path_factory.mktemp("splatmodel"), splats=True)
