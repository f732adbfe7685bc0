"""Exports of simulated sequences (scenes.export): written, read back with trimesh / the project's
3DGS reader / a plain glTF parse, same geometry."""
import json
import struct

import numpy as np
import pytest
import trimesh

from scenes.export import FORMATS, export_sequence, parse_formats
from scenes.gaussians import SH_C0, covariance, quat_to_rotmat, read_gs_ply, read_ply_vertices, write_gs_ply
from scenes.mesh_skinning import MeshSkinning
from scenes.scene import Gaussians

F32 = float(np.finfo(np.float32).eps)


def _rotation(axis, angle):
    """Rodrigues: R = I + sin(a) K + (1 - cos(a)) K^2 for the unit axis' cross-product matrix K."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _splats(G, rng):
    """Random anisotropic splats with distinct scales, 45 SH coefficients and DC terms partly
    outside the displayable colour range (colour = clip(0.5 + C0 f_dc, 0, 1))."""
    X = rng.uniform(-0.1, 0.1, (G, 3))
    q = rng.normal(size=(G, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = np.sort(rng.uniform(1e-3, 1e-2, (G, 3)), axis=1) * np.array([1.0, 1.7, 2.9])
    dc = rng.normal(scale=2.0, size=(G, 3))
    return Gaussians(centres=X, covariances=covariance(s, q), opacities=rng.uniform(0.05, 0.95, G),
                     colours=np.clip(0.5 + SH_C0 * dc, 0, 1), scales=s, rotations=q,
                     sh_rest=rng.normal(scale=0.1, size=(G, 45)), sh_dc=dc)


def _tol(x):
    return 4 * F32 * max(1.0, float(np.abs(x).max()))


def _mesh_sequence(T=4):
    m = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    V0 = np.asarray(m.vertices)
    frames = [V0 @ _rotation([0, 0, 1], 0.3 * t).T * (1 + 0.1 * t) + [0, 0, 0.05 * t] for t in range(T)]
    return np.stack(frames), np.asarray(m.faces)


def test_parse_formats():
    assert parse_formats("ply,obj") == ("ply", "obj")
    assert parse_formats(" GLB , gs,glb") == ("glb", "gs")
    assert set(parse_formats(",".join(FORMATS))) == set(FORMATS)
    with pytest.raises(ValueError) as e:
        parse_formats("ply,usd")
    msg = str(e.value)
    assert "\n" not in msg and "--export" in msg and "'usd'" in msg and "ply,obj,glb,gs" in msg


def test_ply_and_obj_sequences_read_back_with_trimesh(tmp_path):
    V, faces = _mesh_sequence()
    w = export_sequence(tmp_path, ("ply", "obj"), V, faces=faces, vertices=V, prefix="sim")
    assert [p.name for p in w["ply"]] == [f"sim_{t:05d}.ply" for t in range(len(V))]
    assert len(w["obj"]) == len(V)
    for t in range(len(V)):
        pc = trimesh.load(w["ply"][t])
        assert isinstance(pc, trimesh.PointCloud)
        np.testing.assert_allclose(pc.vertices, V[t], atol=_tol(V))
        mesh = trimesh.load(w["obj"][t], process=False)
        np.testing.assert_allclose(mesh.vertices, V[t], atol=_tol(V))
        np.testing.assert_array_equal(mesh.faces, faces)
    assert not list(tmp_path.rglob(".tmp-*"))  # atomic writes leave no temporaries


def _parse_glb(path):
    """(gltf JSON, accessor reader) from a GLB: 12-byte header, JSON chunk, BIN chunk (glTF 2.0 spec)."""
    data = path.read_bytes()
    magic, version, total = struct.unpack_from("<4sII", data, 0)
    assert magic == b"glTF" and version == 2 and total == len(data)
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A
    gltf = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942
    blob = data[28 + jlen:28 + jlen + blen]
    ncomp = {"SCALAR": 1, "VEC3": 3}
    dtype = {5126: "<f4", 5125: "<u4"}

    def accessor(i):
        a = gltf["accessors"][i]
        v = gltf["bufferViews"][a["bufferView"]]
        arr = np.frombuffer(blob, dtype[a["componentType"]], a["count"] * ncomp[a["type"]], v["byteOffset"])
        return arr.reshape(a["count"], -1) if ncomp[a["type"]] > 1 else arr

    return gltf, accessor


def test_glb_morph_animation_reproduces_every_frame(tmp_path):
    V, faces = _mesh_sequence(T=5)
    dt = 0.04
    (path,) = export_sequence(tmp_path, ["glb"], V, faces=faces, vertices=V, dt=dt)["glb"]
    # trimesh reads the frame-0 mesh (its local, z-up coordinates) and the z-up -> y-up root node
    scene = trimesh.load(path)
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, V[0], atol=_tol(V))
    np.testing.assert_array_equal(geom.faces, faces)
    flat = trimesh.load(path, force="mesh")
    np.testing.assert_allclose(flat.vertices, np.stack([V[0][:, 0], V[0][:, 2], -V[0][:, 1]], 1), atol=_tol(V))
    # the animation: at time t*dt the morphed positions base + sum_i w_i target_i are frame t
    gltf, acc = _parse_glb(path)
    prim = gltf["meshes"][0]["primitives"][0]
    base = acc(prim["attributes"]["POSITION"])
    targets = [acc(tg["POSITION"]) for tg in prim["targets"]]
    assert len(targets) == len(V) - 1
    (anim,) = gltf["animations"]
    sampler = anim["samplers"][0]
    times = acc(sampler["input"])
    weights = acc(sampler["output"]).reshape(len(times), len(targets))
    np.testing.assert_allclose(times, dt * np.arange(len(V)), rtol=F32)
    for t in range(len(V)):
        morphed = base + np.tensordot(weights[t], np.stack(targets), 1)
        np.testing.assert_allclose(morphed, V[t], atol=_tol(V))
    np.testing.assert_array_equal(acc(prim["indices"]).reshape(-1, 3), faces)


def test_glb_of_a_point_cloud(tmp_path):
    rng = np.random.default_rng(3)
    P = rng.uniform(-1, 1, (3, 50, 3))
    (path,) = export_sequence(tmp_path, "glb", P)["glb"]
    (geom,) = trimesh.load(path).geometry.values()
    assert isinstance(geom, trimesh.PointCloud)
    np.testing.assert_allclose(geom.vertices, P[0], atol=_tol(P))


def _rotation_axes_match(R_out, s_out, A, s_in):
    """R_out diag(s_out) equals A diag(s_in) up to a permutation and signs of the columns: |R_out^T A|
    is a permutation matrix mapping s_in onto s_out."""
    P = np.abs(np.swapaxes(R_out, 1, 2) @ A)
    np.testing.assert_allclose(np.sort(P, axis=2)[:, :, :2], 0, atol=1e-5)  # one 1 per row
    np.testing.assert_allclose(np.einsum("gij,gj->gi", P, s_in), s_out, rtol=1e-5)


def test_gs_pure_rotation_rotates_splats_and_keeps_scales(tmp_path):
    rng = np.random.default_rng(0)
    g = _splats(300, rng)
    X = g.centres
    R = _rotation([1, 2, 0.5], 0.7)
    pts = np.stack([X, X @ R.T + [0.3, -0.1, 0.2]])  # a rigid motion
    w = export_sequence(tmp_path, ["gs"], pts, gaussians=g, rest_points=X)
    assert len(w["gs"]) == 2
    g1 = read_gs_ply(w["gs"][1])
    np.testing.assert_allclose(g1.centres, pts[1], atol=_tol(pts))
    # scales unchanged (as a set: the SVD sorts them), axes rotated by R
    np.testing.assert_allclose(np.sort(g1.scales, 1), np.sort(g.scales, 1), rtol=1e-5)
    _rotation_axes_match(quat_to_rotmat(g1.rotations), g1.scales, R @ quat_to_rotmat(g.rotations), g.scales)
    want = R @ g.covariances @ R.T
    np.testing.assert_allclose(g1.covariances, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    # opacity and SH coefficients: the same float32 columns as the rest splats written directly
    write_gs_ply(tmp_path / "rest.ply", g)
    raw0, raw1 = read_ply_vertices(tmp_path / "rest.ply"), read_ply_vertices(w["gs"][1])
    for col in ["opacity", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)]:
        np.testing.assert_array_equal(raw1[col], raw0[col], err_msg=col)
    # the DC terms are the splats' own, also where the colour they give is clipped
    assert (np.abs(0.5 + SH_C0 * g.sh_dc) > 1).any()
    for i in range(3):
        np.testing.assert_array_equal(raw1[f"f_dc_{i}"], g.sh_dc[:, i].astype(np.float32))
    # and survive a read -> export round trip of the file
    g_read = read_gs_ply(tmp_path / "rest.ply")
    w2 = export_sequence(tmp_path / "again", ["gs"], pts, gaussians=g_read, rest_points=g_read.centres)
    raw2 = read_ply_vertices(w2["gs"][1])
    for i in range(3):
        np.testing.assert_array_equal(raw2[f"f_dc_{i}"], raw0[f"f_dc_{i}"])


def test_gs_uniform_stretch_scales_the_scales(tmp_path):
    rng = np.random.default_rng(1)
    g = _splats(200, rng)
    X = g.centres
    lam = 1.5
    pts = np.stack([X, lam * X])
    g1 = read_gs_ply(export_sequence(tmp_path, "gs", pts, gaussians=g, rest_points=X)["gs"][1])
    np.testing.assert_allclose(np.sort(g1.scales, 1), lam * np.sort(g.scales, 1), rtol=1e-5)
    _rotation_axes_match(quat_to_rotmat(g1.rotations), g1.scales, quat_to_rotmat(g.rotations), lam * g.scales)
    np.testing.assert_allclose(g1.opacities, g.opacities, rtol=1e-5)


def test_gs_given_gradients_and_splats_between_the_points(tmp_path):
    """Given gradients are used as they are; splats that are not sample points move with the
    local affine fit (exact for an affine motion x = A X + c)."""
    rng = np.random.default_rng(2)
    X = rng.uniform(-0.1, 0.1, (400, 3))
    g = _splats(30, rng)
    A = np.array([[1.1, 0.2, 0.0], [0.0, 0.9, 0.1], [0.05, 0.0, 1.2]])
    c = np.array([0.0, 0.1, -0.2])
    pts = np.stack([X, X @ A.T + c])
    g1 = read_gs_ply(export_sequence(tmp_path / "fit", "gs", pts, gaussians=g, rest_points=X)["gs"][1])
    np.testing.assert_allclose(g1.centres, g.centres @ A.T + c, atol=1e-6)
    want = A @ g.covariances @ A.T
    np.testing.assert_allclose(g1.covariances, want, rtol=1e-4, atol=1e-5 * np.abs(want).max())
    F = np.broadcast_to(np.eye(3), (2, 30, 3, 3))  # translation-only gradients: covariances stay
    g2 = read_gs_ply(export_sequence(tmp_path / "given", "gs", pts, gaussians=g, rest_points=X,
                                     gradients=F)["gs"][1])
    np.testing.assert_allclose(g2.covariances, g.covariances, rtol=1e-4, atol=1e-5 * np.abs(g.covariances).max())


def test_skinning_gradients_exact_for_affine_motion_and_rigid_flat_sheet():
    """F of the affine fit equals A for x -> A x + b; a planar point set leaves F undetermined
    along the normal and the fit completes it with the rotation: a rigid motion gives F = R."""
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (200, 3))
    A = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.3], [0.05, 0.0, 1.2]])
    F = MeshSkinning.fit(X, X[:20], k=10).gradients(np.stack([X, X @ A.T + 0.5]))
    np.testing.assert_allclose(F[0], np.broadcast_to(np.eye(3), F[0].shape), atol=1e-12)
    np.testing.assert_allclose(F[1], np.broadcast_to(A, F[1].shape), atol=1e-12)
    flat = np.c_[rng.uniform(-1, 1, (200, 2)), np.zeros(200)]
    R = _rotation([0.3, -1, 0.4], 1.1)
    F = MeshSkinning.fit(flat, flat, k=12).gradients(np.stack([flat, flat @ R.T]))
    np.testing.assert_allclose(F[1], np.broadcast_to(R, F[1].shape), atol=1e-12)


def test_formats_the_input_cannot_provide_are_one_line_errors_and_write_nothing(tmp_path):
    P = np.random.default_rng(5).uniform(-1, 1, (2, 20, 3))
    for fmt, needs in (("obj", "surface mesh"), ("gs", "Gaussian splats")):
        with pytest.raises(ValueError) as e:
            export_sequence(tmp_path, ("ply", fmt), P)
        assert f"--export {fmt}" in str(e.value) and needs in str(e.value) and "\n" not in str(e.value)
    assert not any(tmp_path.iterdir())  # checked before anything is written
    with pytest.raises(ValueError, match="points: expected finite"):
        export_sequence(tmp_path, "ply", np.full((1, 3, 3), np.nan))
    with pytest.raises(ValueError, match="faces"):
        export_sequence(tmp_path, "obj", P, vertices=P, faces=np.array([[0, 1, 99]]))


def test_scene_export_moves_mesh_vertices_with_the_sample_points(tmp_path):
    """A mesh scene's vertices follow its sample points through the local affine fit: exact for
    an affine motion (here rotation + stretch + translation); check_formats refuses gs."""
    from scenes.export import check_formats, export_scene_sequence
    from scenes.scene import MeshData, make_scene

    rng = np.random.default_rng(6)
    m = trimesh.creation.box(extents=[0.2, 0.1, 0.05])
    X = rng.uniform(m.bounds[0], m.bounds[1], (300, 3))
    scene = make_scene("box", "mesh", X, mesh=MeshData(np.asarray(m.vertices, float), np.asarray(m.faces)))
    A = _rotation([0, 1, 1], 0.4) @ np.diag([1.2, 1.0, 0.8])
    pts = np.stack([X, X @ A.T + [0.0, 0.0, 0.1]])
    w = export_scene_sequence(tmp_path, "obj,glb", scene, pts)
    mesh1 = trimesh.load(w["obj"][1], process=False)
    np.testing.assert_allclose(mesh1.vertices, m.vertices @ A.T + [0.0, 0.0, 0.1], atol=1e-6)
    np.testing.assert_array_equal(mesh1.faces, m.faces)
    assert check_formats("obj,ply", scene) == ("obj", "ply")
    with pytest.raises(ValueError, match="--export gs: expected a scene of 3D Gaussian splats.*'box' .mesh."):
        check_formats("gs", scene)


def test_scene_export_keeps_each_part_to_its_own_motion(tmp_path):
    """Two bodies side by side, one still and one rotated about the hinge line between them:
    with part ids the vertices of each follow their own body exactly (a vertex by the hinge
    would otherwise blend both motions)."""
    from scenes.export import export_scene_sequence
    from scenes.scene import MeshData, make_scene

    rng = np.random.default_rng(7)
    a = trimesh.creation.box(bounds=[[-0.2, 0, 0], [0, 0.1, 0.05]])
    b = trimesh.creation.box(bounds=[[0.002, 0, 0], [0.2, 0.1, 0.05]])
    V = np.vstack([a.vertices, b.vertices])
    faces = np.vstack([a.faces, b.faces + len(a.vertices)])
    Xa = rng.uniform([-0.2, 0, 0], [0, 0.1, 0.05], (150, 3))
    Xb = rng.uniform([0.002, 0, 0], [0.2, 0.1, 0.05], (150, 3))
    X = np.vstack([Xa, Xb])
    part = np.r_[np.zeros(150, int), np.ones(150, int)]
    vpart = np.r_[np.zeros(len(a.vertices), int), np.ones(len(b.vertices), int)]
    R = _rotation([0, 1, 0], 0.6)  # about the y axis through the origin (the hinge line)
    pts = np.stack([X, np.where(part[:, None] == 1, X @ R.T, X)])
    want = np.where(vpart[:, None] == 1, V @ R.T, V)
    scene = make_scene("hinge", "mesh", X, part=part, mesh=MeshData(V, faces, part=vpart))
    got = trimesh.load(export_scene_sequence(tmp_path / "parts", "obj", scene, pts)["obj"][1], process=False)
    np.testing.assert_allclose(got.vertices, want, atol=1e-6)
    scene.part = None  # without part ids the vertices by the hinge blend the two motions
    blended = trimesh.load(export_scene_sequence(tmp_path / "none", "obj", scene, pts)["obj"][1], process=False)
    assert np.abs(blended.vertices - want).max() > 1e-3
