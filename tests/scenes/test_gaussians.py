"""3DGS PLY reader/writer and splat transforms."""
import numpy as np
import pytest

from scenes.errors import SceneError
from scenes.gaussians import (SH_C0, covariance, gaussians_from_points, quat_to_rotmat, read_gs_ply,
                              read_ply_header, rotmat_to_quat, transform_gaussians, write_gs_ply,
                              write_gs_ply_sequence)
from scenes.scene import Gaussians


def _raw_gs_ply(path, cols: dict, fmt="binary_little_endian"):
    """Write a 3DGS-style PLY from raw (pre-activation) columns, independently of write_gs_ply."""
    names = list(cols)
    G = len(cols[names[0]])
    arr = np.empty(G, dtype=[(n, "<f4") for n in names])
    for n in names:
        arr[n] = cols[n]
    head = f"ply\nformat {fmt} 1.0\nelement vertex {G}\n" + "".join(f"property float {n}\n" for n in names)
    head += "end_header\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        if fmt == "ascii":
            for row in arr:
                f.write((" ".join(repr(float(v)) for v in row) + "\n").encode())
        else:
            f.write(arr.tobytes())


def _random_raw(G, rng, K=45):
    cols = {}
    xyz = rng.normal(size=(G, 3))
    for i, n in enumerate("xyz"):
        cols[n] = xyz[:, i]
    for n in ("nx", "ny", "nz"):
        cols[n] = np.zeros(G)
    dc = rng.normal(size=(G, 3))
    for i in range(3):
        cols[f"f_dc_{i}"] = dc[:, i]
    rest = rng.normal(size=(G, K))
    for i in range(K):
        cols[f"f_rest_{i}"] = rest[:, i]
    cols["opacity"] = rng.normal(scale=3, size=G)
    ls = rng.uniform(-6, -1, size=(G, 3))
    for i in range(3):
        cols[f"scale_{i}"] = ls[:, i]
    q = rng.normal(size=(G, 4)) * rng.uniform(0.2, 5, size=(G, 1))  # deliberately not normalised
    for i in range(4):
        cols[f"rot_{i}"] = q[:, i]
    return cols


def _f32(x):
    return np.asarray(x, np.float32).astype(np.float64)


def _independent_cov(ls, q):
    """R S S^T R^T via an independent route: rotate the scaled axes e_j s_j as pure quaternions
    v' = q v q^* (Hamilton product), then Sigma = sum_j s_j^2 (R e_j)(R e_j)^T."""
    def qmul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    out = []
    for lsi, qi in zip(ls, q):
        qi = qi / np.linalg.norm(qi)
        qc = qi * np.array([1, -1, -1, -1])
        S = np.zeros((3, 3))
        for j in range(3):
            e = np.zeros(4)
            e[1 + j] = 1.0
            axis = qmul(qmul(qi, e), qc)[1:]
            S += np.exp(lsi[j]) ** 2 * np.outer(axis, axis)
        out.append(S)
    return np.array(out)


@pytest.mark.parametrize("fmt", ["binary_little_endian", "ascii"])
def test_read_activations_match_independent_formulas(tmp_path, fmt):
    rng = np.random.default_rng(0)
    cols = _random_raw(40, rng)
    p = tmp_path / "s.ply"
    _raw_gs_ply(p, cols, fmt)
    g = read_gs_ply(p)
    c = {k: _f32(v) for k, v in cols.items()}
    np.testing.assert_allclose(g.centres, np.stack([c["x"], c["y"], c["z"]], 1))
    np.testing.assert_allclose(g.opacities, 1 / (1 + np.exp(-c["opacity"])), rtol=1e-12)
    dc = np.stack([c[f"f_dc_{i}"] for i in range(3)], 1)
    np.testing.assert_allclose(g.colours, np.clip(0.5 + 0.28209479177387814 * dc, 0, 1))
    ls = np.stack([c[f"scale_{i}"] for i in range(3)], 1)
    np.testing.assert_allclose(g.scales, np.exp(ls), rtol=1e-12)
    q = np.stack([c[f"rot_{i}"] for i in range(4)], 1)
    np.testing.assert_allclose(np.linalg.norm(g.rotations, axis=1), 1, atol=1e-12)
    np.testing.assert_allclose(g.rotations, q / np.linalg.norm(q, axis=1, keepdims=True), atol=1e-12)
    cov = _independent_cov(ls, q)
    np.testing.assert_allclose(g.covariances, cov, rtol=1e-10, atol=1e-12 * cov.max())
    assert g.sh_rest.shape == (40, 45)
    np.testing.assert_allclose(g.sh_rest[:, 7], c["f_rest_7"])


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    p = tmp_path / "a.ply"
    _raw_gs_ply(p, _random_raw(64, rng, K=9))
    g = read_gs_ply(p)
    q = tmp_path / "b.ply"
    write_gs_ply(q, g)
    h = read_gs_ply(q)
    # float32 storage: relative round-off ~6e-8 per stored value, a few ulps through exp/sigmoid
    np.testing.assert_allclose(h.centres, g.centres, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(h.covariances, g.covariances, rtol=1e-5, atol=1e-6 * g.covariances.max())
    np.testing.assert_allclose(h.scales, g.scales, rtol=1e-6)
    np.testing.assert_allclose(h.opacities, g.opacities, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(h.colours, g.colours, atol=1e-6)
    np.testing.assert_allclose(h.sh_rest, g.sh_rest, rtol=1e-6)
    assert read_ply_header(q).format == "binary_little_endian"


def test_min_opacity_drops_low_splats(tmp_path):
    rng = np.random.default_rng(2)
    cols = _random_raw(50, rng)
    p = tmp_path / "s.ply"
    _raw_gs_ply(p, cols)
    all_g = read_gs_ply(p)
    g = read_gs_ply(p, min_opacity=0.5)
    keep = 1 / (1 + np.exp(-_f32(cols["opacity"]))) >= 0.5
    assert 0 < keep.sum() < 50
    assert len(g.centres) == keep.sum() == len(g.covariances) == len(g.sh_rest)
    np.testing.assert_allclose(g.centres, all_g.centres[keep])
    assert (g.opacities >= 0.5).all()
    with pytest.raises(SceneError, match="opacity"):
        read_gs_ply(p, min_opacity=1.1)


def test_bad_gs_files_raise_scene_error(tmp_path):
    rng = np.random.default_rng(3)
    cols = _random_raw(10, rng, K=0)
    cols["scale_1"] = np.where(np.arange(10) == 4, np.nan, cols["scale_1"])
    p = tmp_path / "nan.ply"
    _raw_gs_ply(p, cols)
    with pytest.raises(SceneError, match="scale_0..2"):
        read_gs_ply(p)
    cols = _random_raw(10, rng, K=0)
    for i in range(4):
        cols[f"rot_{i}"][2] = 0.0
    _raw_gs_ply(p, cols)
    with pytest.raises(SceneError, match="rot_0..3"):
        read_gs_ply(p)
    _raw_gs_ply(p, _random_raw(10, rng, K=0))
    data = p.read_bytes()
    p.write_bytes(data[:-20])
    with pytest.raises(SceneError, match="truncated"):
        read_gs_ply(p)
    cols = _random_raw(10, rng, K=0)
    del cols["opacity"]
    _raw_gs_ply(p, cols)
    with pytest.raises(SceneError, match="opacity"):
        read_gs_ply(p)
    with pytest.raises(SceneError, match="file"):
        read_gs_ply(tmp_path / "missing.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply")
    with pytest.raises(SceneError, match="header"):
        read_gs_ply(tmp_path / "junk.ply")


def test_quaternion_rotation_conversions():
    rng = np.random.default_rng(4)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    R = quat_to_rotmat(q)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1, atol=1e-12)
    np.testing.assert_allclose(rotmat_to_quat(R), q, atol=1e-10)
    # 180 degree rotations (trace = -1) exercise the non-w branches of Shepperd's method
    R180 = np.array([np.diag([1, -1, -1]), np.diag([-1, 1, -1]), np.diag([-1, -1, 1])], float)
    np.testing.assert_allclose(quat_to_rotmat(rotmat_to_quat(R180)), R180, atol=1e-12)


def test_transform_gaussians_covariance_and_consistency(tmp_path):
    rng = np.random.default_rng(5)
    g = read_gs_ply_from_random(tmp_path, rng, 30)
    F = np.eye(3) + 0.3 * rng.normal(size=(30, 3, 3))
    c = g.centres + 1.0
    h = transform_gaussians(g, c, F)
    ref = F @ g.covariances @ np.swapaxes(F, 1, 2)  # Sigma' = F Sigma F^T
    np.testing.assert_allclose(h.covariances, ref, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(covariance(h.scales, h.rotations), ref, rtol=1e-9, atol=1e-14)
    np.testing.assert_allclose(h.centres, c)
    # a pure rotation leaves the scales unchanged (as a set per splat)
    Q = quat_to_rotmat(rng.normal(size=(1, 4)))[0]
    r = transform_gaussians(g, g.centres, Q)
    np.testing.assert_allclose(np.sort(r.scales, 1), np.sort(g.scales, 1), rtol=1e-10)


def read_gs_ply_from_random(tmp_path, rng, G):
    p = tmp_path / "r.ply"
    _raw_gs_ply(p, _random_raw(G, rng, K=3))
    return read_gs_ply(p)


def test_sequence_and_from_points(tmp_path):
    rng = np.random.default_rng(6)
    pts = rng.uniform(size=(20, 3))
    g = gaussians_from_points(pts, colours=(1.0, 0.0, 0.0), scale=0.01)
    np.testing.assert_allclose(g.covariances, np.broadcast_to(1e-4 * np.eye(3), (20, 3, 3)), rtol=1e-12)
    T = 3
    stretch = np.diag([2.0, 1.0, 0.5])
    centres = np.stack([pts + t for t in range(T)])
    F = np.broadcast_to(stretch, (T, 20, 3, 3))
    paths = write_gs_ply_sequence(tmp_path / "seq", g, centres, F)
    assert len(paths) == T
    last = read_gs_ply(paths[-1])
    np.testing.assert_allclose(last.centres, centres[-1], rtol=1e-6)
    # Sigma' = F (s^2 I) F^T = s^2 diag(4, 1, 0.25)
    np.testing.assert_allclose(last.covariances, np.broadcast_to(1e-4 * np.diag([4, 1, 0.25]), (20, 3, 3)),
                               rtol=1e-5, atol=1e-10)
    np.testing.assert_allclose(last.colours, np.broadcast_to([1.0, 0.0, 0.0], (20, 3)), atol=1e-6)


def test_write_rederives_from_edited_covariance(tmp_path):
    g = gaussians_from_points(np.eye(3), scale=0.1)
    A = np.array([[0.02, 0.005, 0.0], [0.005, 0.01, 0.0], [0.0, 0.0, 0.03]])
    g = Gaussians(g.centres, np.broadcast_to(A, (3, 3, 3)).copy(), g.opacities, g.colours, g.scales,
                  g.rotations)
    write_gs_ply(tmp_path / "e.ply", g)
    h = read_gs_ply(tmp_path / "e.ply")
    np.testing.assert_allclose(h.covariances, g.covariances, rtol=1e-5, atol=1e-9)
