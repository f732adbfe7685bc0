"""Geometry loaders, scene-file dispatch, mesh skinning and `gdgen validate`."""
import numpy as np
import pytest
import trimesh

from scenes.errors import SceneError
from scenes.gaussians import gaussians_from_points, write_gs_ply
from scenes.loaders import load_geometry
from scenes.resolve import load_scene
from scenes.mesh_skinning import MeshSkinning


def _cloud(n=200, seed=0):
    return np.random.default_rng(seed).uniform(-0.1, 0.1, size=(n, 3))


def _write_ply_points(path, pts, normals=None, fmt="binary_little_endian"):
    names = ["x", "y", "z"] + (["nx", "ny", "nz"] if normals is not None else [])
    data = pts if normals is None else np.hstack([pts, normals])
    head = f"ply\nformat {fmt} 1.0\nelement vertex {len(pts)}\n"
    head += "".join(f"property double {n}\n" for n in names) + "end_header\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        if fmt == "ascii":
            np.savetxt(f, data)
        else:
            f.write(np.ascontiguousarray(data, "<f8").tobytes())


# ---------------------------------------------------------------------------- point clouds
@pytest.mark.parametrize("fmt", ["npz", "npy", "xyz", "ply", "ply_ascii"])
def test_point_cloud_round_trip(tmp_path, fmt):
    pts = _cloud()
    nrm = np.random.default_rng(1).normal(size=pts.shape)
    mass = np.random.default_rng(2).uniform(0.1, 1.0, size=len(pts))
    p = tmp_path / f"c.{fmt.split('_')[0]}"
    if fmt == "npz":
        np.savez(p, points=pts, normals=nrm, mass=mass)
    elif fmt == "npy":
        np.save(p, pts)
    elif fmt == "xyz":
        np.savetxt(p, np.hstack([pts, nrm]), fmt="%.17g")
    else:
        _write_ply_points(p, pts, nrm, "ascii" if fmt == "ply_ascii" else "binary_little_endian")
    s = load_geometry(p, density=500.0)
    assert s.representation == "points" and s.n_points == len(pts)
    np.testing.assert_allclose(s.rest_points, pts, rtol=1e-12 if fmt != "ply_ascii" else 1e-7)
    assert s.observed is None and not s.fixed.any() and s.floor is None
    if fmt == "npy":
        assert s.normals is None
    else:
        np.testing.assert_allclose(s.normals, nrm, rtol=1e-7)
    if fmt == "npz":
        np.testing.assert_allclose(s.mass, mass)
    else:
        # no mass in the file: density x (median nearest-neighbour spacing)^3 per point
        from scipy.spatial import cKDTree
        d, _ = cKDTree(pts).query(pts, k=2)
        np.testing.assert_allclose(s.mass, 500.0 * np.median(d[:, 1]) ** 3, rtol=1e-6)


def test_max_points_subsample_is_seeded(tmp_path):
    np.save(tmp_path / "c.npy", _cloud(300))
    a = load_geometry(tmp_path / "c.npy", max_points=100, seed=3)
    b = load_geometry(tmp_path / "c.npy", max_points=100, seed=3)
    assert a.n_points == 100
    np.testing.assert_array_equal(a.rest_points, b.rest_points)


# ---------------------------------------------------------------------------- meshes
def test_box_mesh_interior_and_surface_samples(tmp_path):
    ext = np.array([0.4, 0.2, 0.1])
    trimesh.creation.box(extents=ext).export(tmp_path / "box.obj")
    s = load_geometry(tmp_path / "box.obj", n_samples=1000, seed=0, density=800.0)
    assert s.representation == "mesh" and s.n_points == 1000
    assert s.mesh.vertices.shape == (8, 3) and s.mesh.faces.shape == (12, 3)
    n_surf = s.attrs["surface_samples"]
    assert n_surf == 300 and s.attrs["watertight"]
    surf, inner = s.rest_points[:n_surf], s.rest_points[n_surf:]
    half = ext / 2
    # a surface point of an axis-aligned box has at least one coordinate on a face |x_i| = h_i
    on_face = np.isclose(np.abs(surf), half, atol=1e-9).any(1)
    assert on_face.all()
    assert (np.abs(surf) <= half + 1e-9).all()
    assert (np.abs(inner) < half).all()
    # interior samples uniform: mean ~ 0 within 4 standard errors (std of U(-h,h) = h/sqrt 3)
    se = half / np.sqrt(3) / np.sqrt(len(inner))
    assert (np.abs(inner.mean(0)) < 4 * se).all()
    # mass = density x mesh volume, shared equally
    np.testing.assert_allclose(s.total_mass, 800.0 * np.prod(ext), rtol=1e-12)


def test_sphere_mesh_samples(tmp_path):
    r = 0.05
    trimesh.creation.icosphere(subdivisions=3, radius=r).export(tmp_path / "s.ply")
    s = load_geometry(tmp_path / "s.ply", n_samples=600, seed=1)
    assert s.representation == "mesh" and s.mesh.faces.shape[0] == 1280
    n_surf = s.attrs["surface_samples"]
    rad = np.linalg.norm(s.rest_points, axis=1)
    # surface samples lie on the faceted sphere: between the inscribed radius of the flat
    # triangles (r cos(theta), theta ~ edge angle) and r
    assert (rad[:n_surf] <= r + 1e-12).all() and (rad[:n_surf] > 0.99 * r).all()
    assert (rad[n_surf:] < r).all()


def test_open_mesh_is_surface_only(tmp_path):
    m = trimesh.creation.box(extents=(1, 1, 1))
    m = trimesh.Trimesh(m.vertices, m.faces[:-2], process=False)  # remove one side: not watertight
    m.export(tmp_path / "open.obj")
    s = load_geometry(tmp_path / "open.obj", n_samples=200)
    assert s.attrs["surface_samples"] == 200 and not s.attrs["watertight"]
    assert np.isclose(np.abs(s.rest_points), 0.5, atol=1e-9).any(1).all()


def test_triangle_soup_stl_is_solid(tmp_path):
    trimesh.creation.box(extents=(1, 1, 1)).export(tmp_path / "b.stl")
    s = load_geometry(tmp_path / "b.stl", n_samples=100)
    assert s.attrs["watertight"]
    np.testing.assert_allclose(s.total_mass, 1000.0, rtol=1e-12)


def test_gs_ply_routed_to_gaussians(tmp_path):
    pts = _cloud(50)
    write_gs_ply(tmp_path / "g.ply", gaussians_from_points(pts, colours=(1, 0, 0), scale=0.01))
    s = load_geometry(tmp_path / "g.ply")
    assert s.representation == "gaussians" and s.n_points == 50
    np.testing.assert_allclose(s.rest_points, s.gaussians.centres)
    np.testing.assert_allclose(s.rest_points, pts, rtol=1e-6, atol=1e-8)


def test_load_scene_dispatches_geometry_and_h5(tmp_path):
    from scenes.observation import write_observation

    np.save(tmp_path / "c.npy", _cloud())
    s = load_scene(tmp_path / "c.npy")
    write_observation(tmp_path / "c.h5", s)
    t = load_scene(tmp_path / "c.h5")
    np.testing.assert_allclose(t.rest_points, s.rest_points, rtol=1e-6)


# ---------------------------------------------------------------------------- bad inputs
def _bad_files(tmp_path):
    pts = _cloud(20)
    cases = {}
    cases["missing"] = (tmp_path / "nope.npy", "<file>")
    (tmp_path / "a.foo").write_text("1 2 3\n")
    cases["extension"] = (tmp_path / "a.foo", "<extension>")
    nan = pts.copy()
    nan[3, 1] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    cases["nan"] = (tmp_path / "nan.npy", "points")
    np.save(tmp_path / "shape.npy", pts[:, :2])
    cases["shape"] = (tmp_path / "shape.npy", "points")
    np.save(tmp_path / "one.npy", pts[:1])
    cases["one"] = (tmp_path / "one.npy", "points")
    np.save(tmp_path / "same.npy", np.ones((5, 3)))
    cases["same"] = (tmp_path / "same.npy", "points")
    np.save(tmp_path / "line.npy", np.outer(np.arange(5.0), [1, 2, 3]))
    cases["collinear"] = (tmp_path / "line.npy", "points")
    np.save(tmp_path / "dup.npy", np.vstack([pts, pts[:2]]))
    cases["duplicates"] = (tmp_path / "dup.npy", "points")
    np.savez(tmp_path / "nokey.npz", pos=pts)
    cases["npz key"] = (tmp_path / "nokey.npz", "points")
    np.savez(tmp_path / "badmass.npz", points=pts, mass=-np.ones(20))
    cases["mass"] = (tmp_path / "badmass.npz", "mass")
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04garbage")
    cases["corrupt npz"] = (tmp_path / "bad.npz", "<file>")
    _write_ply_points(tmp_path / "trunc.ply", pts)
    data = (tmp_path / "trunc.ply").read_bytes()
    (tmp_path / "trunc.ply").write_bytes(data[:-30])
    cases["truncated ply"] = (tmp_path / "trunc.ply", "vertex")
    (tmp_path / "t.xyz").write_text("1 2 3\n4 5\n")
    cases["xyz columns"] = (tmp_path / "t.xyz", "points")
    (tmp_path / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    cases["mesh no faces"] = (tmp_path / "nofaces.obj", "mesh")
    (tmp_path / "flat.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")
    cases["degenerate faces"] = (tmp_path / "flat.obj", "mesh.faces")
    g = gaussians_from_points(pts, scale=0.01)
    write_gs_ply(tmp_path / "gs.ply", g)
    raw = bytearray((tmp_path / "gs.ply").read_bytes())
    hdr = raw.index(b"end_header\n") + len(b"end_header\n")
    ncol = 9 + 45 + 1 + 3 + 4
    arr = np.frombuffer(bytes(raw[hdr:]), "<f4").reshape(20, ncol).copy()
    arr[5, 9 + 45 + 1] = np.nan  # scale_0 of splat 5
    (tmp_path / "gsnan.ply").write_bytes(bytes(raw[:hdr]) + arr.tobytes())
    cases["gs nan scale"] = (tmp_path / "gsnan.ply", "scale_0..2")
    return cases


def test_bad_inputs_raise_scene_error_naming_field(tmp_path):
    for name, (path, field) in _bad_files(tmp_path).items():
        with pytest.raises(SceneError) as ei:
            load_geometry(path)
        assert ei.value.field.startswith(field), (name, str(ei.value))
        assert str(path) in str(ei.value) and "expected" in str(ei.value)


# ---------------------------------------------------------------------------- mesh skinning
@pytest.mark.parametrize("mode", ["affine", "rigid"])
def test_mesh_skinning_exact_for_global_motion(mode):
    rng = np.random.default_rng(7)
    x = rng.uniform(-0.5, 0.5, size=(400, 3))
    v = rng.uniform(-0.6, 0.6, size=(60, 3))
    b = MeshSkinning.fit(x, v, k=8, mode=mode)
    frames, expect = [], []
    for t in range(3):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        Q *= np.sign(np.linalg.det(Q))
        A = Q if mode == "rigid" else Q @ np.diag(rng.uniform(0.5, 2, 3)) + 0.2 * rng.normal(size=(3, 3))
        c = rng.normal(size=3)
        frames.append(x @ A.T + c)
        expect.append(v @ A.T + c)
    out = b.deform(np.stack(frames))
    assert out.shape == (3, 60, 3)
    # the fit reproduces any global affine (rigid) map exactly, up to float64 round-off
    np.testing.assert_allclose(out, np.stack(expect), atol=1e-10)
    np.testing.assert_allclose(b.deform(frames[0]), expect[0], atol=1e-10)
    np.testing.assert_allclose(b.deform(x), v, atol=1e-12)


def test_mesh_skinning_on_flat_patch():
    """Coplanar neighbourhoods (a flat cloth) with vertices in the plane stay exact (pseudo-inverse)."""
    rng = np.random.default_rng(8)
    x = np.c_[rng.uniform(size=(300, 2)), np.zeros(300)]
    v = np.c_[rng.uniform(0.1, 0.9, size=(30, 2)), np.zeros(30)]
    b = MeshSkinning.fit(x, v)
    A = np.array([[1.2, 0.1, 0.0], [-0.3, 0.9, 0.0], [0.5, 0.2, 1.0]])
    np.testing.assert_allclose(b.deform(x @ A.T + 1.0), v @ A.T + 1.0, atol=1e-10)


def test_mesh_skinning_follows_loaded_mesh(tmp_path):
    trimesh.creation.box(extents=(0.2, 0.2, 0.2)).export(tmp_path / "b.obj")
    s = load_geometry(tmp_path / "b.obj", n_samples=300)
    b = MeshSkinning.fit(s.rest_points, s.mesh.vertices)
    A = np.diag([1.5, 1.0, 0.8])
    np.testing.assert_allclose(b.deform(s.rest_points @ A.T), s.mesh.vertices @ A.T, atol=1e-10)


# ---------------------------------------------------------------------------- CLI
def test_validate_cli(tmp_path, capsys):
    from gdgen.cli import main

    np.save(tmp_path / "c.npy", _cloud())
    assert main(["validate", str(tmp_path / "c.npy")]) == 0
    out = capsys.readouterr().out
    assert "N=200" in out and "representation points" in out and "mass=" in out and "bbox" in out
    bad = tmp_path / "nan.npy"
    a = _cloud()
    a[0, 0] = np.inf
    np.save(bad, a)
    assert main(["validate", str(tmp_path / "c.npy"), str(bad)]) == 2
    cap = capsys.readouterr()
    assert cap.err.strip() == f"error: {bad}: points: expected finite coordinates (m) (got 1 rows with NaN/inf)"
    assert "Traceback" not in cap.err
    with pytest.raises(SceneError):
        main(["--debug", "validate", str(bad)])


def test_validate_cli_subprocess(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "gdgen.cli", "validate", str(tmp_path / "missing.h5")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.startswith("error: ") and "missing.h5" in r.stderr and "Traceback" not in r.stderr


def test_load_scene_names(monkeypatch, tmp_path):
    import scenes.registry as reg
    from scenes.observation import write_observation

    with pytest.raises(SceneError, match="built-in scene name") as ei:
        load_scene("no_such_scene")
    assert str(ei.value).startswith("no_such_scene: ") and "\n" not in str(ei.value)
    # a registry name resolves to the registry's cache file (here a stand-in written beforehand)
    np.save(tmp_path / "c.npy", _cloud())
    write_observation(tmp_path / "duck.h5", load_scene(tmp_path / "c.npy"))
    seen = []
    monkeypatch.setattr(reg, "scene_file", lambda key, regenerate=False: seen.append(key) or tmp_path / "duck.h5")
    s = load_scene("duck")
    assert seen == ["duck"] and s.n_points == len(_cloud())


def test_big_endian_ply_and_empty_face_element(tmp_path):
    pts = _cloud(30)
    p = tmp_path / "be.ply"
    head = (f"ply\nformat binary_big_endian 1.0\ncomment scanner output\nelement vertex {len(pts)}\n"
            "property float x\nproperty float y\nproperty float z\nproperty uchar red\n"
            "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    rows = np.empty(len(pts), dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("red", "u1")])
    rows["x"], rows["y"], rows["z"], rows["red"] = pts[:, 0], pts[:, 1], pts[:, 2], 7
    p.write_bytes(head.encode() + rows.tobytes())
    s = load_geometry(p)
    assert s.representation == "points"
    np.testing.assert_allclose(s.rest_points, pts.astype(np.float32))


def test_malformed_observation_gets_one_line(tmp_path, capsys):
    import h5py

    from gdgen.cli import main

    p = tmp_path / "o.h5"
    with h5py.File(p, "w") as f:
        f.attrs["dt"] = "one thirtieth"  # a string where seconds belong
        f.attrs["gravity"] = [0, 0, -9.81]
        f["rest/points"] = _cloud()
    with pytest.raises(SceneError) as ei:
        load_scene(p)
    assert str(p) in str(ei.value)
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {p}: ")
