"""Property-based tests (hypothesis): loaders accept every valid input and answer every
invalid one with SceneError (never another exception); metrics obey their definitions."""
import os
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gdcore.metrics import chamfer, chamfer_sequence, tracked_l2
from scenes.errors import SceneError
from scenes.gaussians import gaussians_from_points, read_gs_ply, write_gs_ply
from scenes.loaders import load_geometry
from scenes.resolve import load_scene

SETTINGS = settings(max_examples=int(os.environ.get("GDGEN_HYPOTHESIS_EXAMPLES", 40)), deadline=None, database=None, suppress_health_check=list(HealthCheck))
FORMATS = ["npy", "npz", "xyz", "ply", "gs"]


def _cloud(seed, n, scale, offset):
    """Generic random cloud: uniform in a box, so (with probability 1) distinct and not collinear."""
    rng = np.random.default_rng(seed)
    return offset + scale * rng.uniform(-1, 1, size=(n, 3))


def _write(path, fmt, pts):
    if fmt == "npy":
        np.save(path, pts)
    elif fmt == "npz":
        np.savez(path, points=pts)
    elif fmt == "xyz":
        np.savetxt(path, pts, fmt="%.17g")
    elif fmt == "ply":
        head = f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n"
        head += "".join(f"property double {c}\n" for c in "xyz") + "end_header\n"
        with open(path, "wb") as f:
            f.write(head.encode())
            f.write(np.ascontiguousarray(pts, "<f8").tobytes())
    elif fmt == "gs":
        write_gs_ply(path, gaussians_from_points(pts, scale=0.01))


def _ext(fmt):
    return ".ply" if fmt == "gs" else "." + fmt


valid_clouds = st.tuples(st.integers(0, 2**32 - 1), st.integers(3, 300),
                         st.floats(1e-3, 1e3), st.floats(-100, 100), st.sampled_from(FORMATS))


@SETTINGS
@given(valid_clouds)
def test_random_valid_clouds_load(args):
    seed, n, scale, rel_offset, fmt = args
    offset = rel_offset * scale  # float32 (gs) quantum 6e-8 |x| stays far below the point spacing
    pts = _cloud(seed, n, scale, offset)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "c" + _ext(fmt))
        _write(p, fmt, pts)
        s = load_geometry(p)
    assert s.n_points == n
    assert s.representation == ("gaussians" if fmt == "gs" else "points")
    # gs stores float32: relative round-off 2^-24 of |x| <= |offset| + scale
    tol = 0.0 if fmt in ("npy", "npz", "ply", "xyz") else 1e-7 * (abs(offset) + scale)
    np.testing.assert_allclose(s.rest_points, pts, rtol=0 if tol == 0 else 1e-6, atol=tol)
    assert np.isfinite(s.mass).all() and (s.mass > 0).all()


CORRUPTIONS = ["nan", "inf", "one_point", "identical", "collinear", "duplicate", "wrong_cols", "truncate",
               "garbage", "empty"]


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(3, 100), st.sampled_from(FORMATS), st.sampled_from(CORRUPTIONS),
       st.floats(0.0, 1.0))
def test_random_invalid_inputs_raise_scene_error(seed, n, fmt, corruption, where):
    rng = np.random.default_rng(seed)
    pts = _cloud(seed, n, 1.0, 0.0)
    if corruption == "nan":
        pts[rng.integers(n), rng.integers(3)] = np.nan
    elif corruption == "inf":
        pts[rng.integers(n), rng.integers(3)] = -np.inf
    elif corruption == "one_point":
        pts = pts[:1]
    elif corruption == "identical":
        pts = np.tile(pts[:1], (n, 1))
    elif corruption == "collinear":
        pts = np.outer(rng.uniform(size=n), rng.normal(size=3)) + rng.normal(size=3)
    elif corruption == "duplicate":
        pts = np.vstack([pts, pts[rng.integers(n)][None]])
    elif corruption == "wrong_cols" and fmt not in ("gs", "ply"):
        pts = pts[:, :2]
    elif corruption == "empty":
        pts = pts[:0]
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "c" + _ext(fmt))
        if corruption == "garbage":
            with open(p, "wb") as f:
                f.write(rng.bytes(int(1 + 500 * where)))
        elif fmt == "gs" and corruption in ("nan", "inf", "one_point", "identical", "empty", "wrong_cols"):
            # write_gs_ply refuses non-finite input; corrupt the splat file itself instead
            _write(p, fmt, _cloud(seed, n, 1.0, 0.0))
            _corrupt_gs_column(p, rng, np.nan if corruption != "inf" else np.inf)
        else:
            _write(p, fmt, pts)
        if corruption == "truncate":
            size = os.path.getsize(p)
            with open(p, "r+b") as f:
                f.truncate(int(where * (size - 1)))
        must_fail = corruption not in ("truncate", "wrong_cols") or fmt not in ("xyz",)
        if corruption == "wrong_cols" and fmt in ("gs", "ply"):
            must_fail = False  # not applicable to these formats: the file is valid
        try:
            s = load_geometry(p)
        except SceneError as e:
            assert p in str(e) and "expected" in str(e)
            return
        # an .xyz truncated at a line boundary is a smaller valid cloud; anything that loads is sane
        assert not must_fail, f"{corruption} {fmt} loaded"
        assert s.n_points >= 2 and np.isfinite(s.rest_points).all()


def _corrupt_gs_column(path, rng, value):
    raw = bytearray(open(path, "rb").read())
    hdr = raw.index(b"end_header\n") + len(b"end_header\n")
    ncol = 9 + 45 + 1 + 3 + 4
    arr = np.frombuffer(bytes(raw[hdr:]), "<f4").reshape(-1, ncol).copy()
    # a centre, a log scale, a quaternion component or the opacity logit
    col = rng.choice([0, 1, 2, 9 + 45, 9 + 45 + 1, 9 + 45 + 3, 9 + 45 + 4, 9 + 45 + 7])
    arr[rng.integers(len(arr)), col] = value
    with open(path, "wb") as f:
        f.write(bytes(raw[:hdr]) + arr.tobytes())


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1.0))
def test_truncated_observation_h5_raises_scene_error(seed, where):
    from scenes.observation import write_observation

    pts = _cloud(seed, 30, 1.0, 0.0)
    with tempfile.TemporaryDirectory() as d:
        np.save(os.path.join(d, "c.npy"), pts)
        s = load_geometry(os.path.join(d, "c.npy"))
        p = os.path.join(d, "o.h5")
        write_observation(p, s)
        size = os.path.getsize(p)
        with open(p, "r+b") as f:
            f.truncate(int(where * (size - 1)))
        with pytest.raises(SceneError):
            load_scene(p)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 80))
def test_gs_round_trip_random_splats(seed, G):
    from scenes.gaussians import covariance
    from scenes.scene import Gaussians

    rng = np.random.default_rng(seed)
    scales = np.exp(rng.uniform(-7, 0, size=(G, 3)))
    q = rng.normal(size=(G, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    g = Gaussians(rng.normal(size=(G, 3)), covariance(scales, q), rng.uniform(0.01, 0.99, G), rng.uniform(0, 1, (G, 3)),
                  scales, q, rng.normal(size=(G, 45)))
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "g.ply")
        write_gs_ply(p, g)
        h = read_gs_ply(p)
    # float32 storage of log scales (abs err ~ 2^-24 * 7) and quaternions: relative ~1e-6
    err = np.abs(h.covariances - g.covariances)
    assert (err <= 1e-5 * np.abs(g.covariances) + 1e-5 * scales.max(1)[:, None, None] ** 2).all()
    np.testing.assert_allclose(h.opacities, g.opacities, rtol=1e-5)
    np.testing.assert_allclose(h.colours, g.colours, atol=1e-6)
    np.testing.assert_allclose(np.sort(h.scales, 1), np.sort(scales, 1), rtol=1e-6)


# ---------------------------------------------------------------------------- metrics
def _brute_chamfer(p, q, diag):
    d = np.linalg.norm((p[:, None] - q[None]) / diag, axis=-1) ** 2
    return d.min(1).mean() + d.min(0).mean()


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 60), st.integers(1, 60), st.floats(1e-3, 1e3))
def test_chamfer_matches_brute_force_and_is_symmetric(seed, m, k, diag):
    rng = np.random.default_rng(seed)
    p, q = rng.normal(size=(m, 3)) * diag, rng.normal(size=(k, 3)) * diag
    c = chamfer(p, q, diag)
    assert c >= 0
    np.testing.assert_allclose(c, _brute_chamfer(p, q, diag), rtol=1e-10)
    np.testing.assert_allclose(chamfer(q, p, diag), c, rtol=1e-12)
    np.testing.assert_allclose(chamfer(p[rng.permutation(m)], q, diag), c, rtol=1e-12)
    assert chamfer(p, p, diag) == 0.0
    # normalisation: scaling both sets and diag together leaves CD unchanged
    np.testing.assert_allclose(chamfer(3 * p, 3 * q, 3 * diag), c, rtol=1e-10)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(1, 5), st.integers(1, 40))
def test_tracked_l2_and_sequence(seed, T, n):
    rng = np.random.default_rng(seed)
    a, b = rng.normal(size=(T, n, 3)), rng.normal(size=(T, n, 3))
    ref = np.mean([[np.sqrt(((a[t, i] - b[t, i]) ** 2).sum()) for i in range(n)] for t in range(T)]) / 2.0
    np.testing.assert_allclose(tracked_l2(a, b, 2.0), ref, rtol=1e-12)
    np.testing.assert_allclose(chamfer_sequence(list(a), list(b), 2.0),
                               np.mean([_brute_chamfer(a[t], b[t], 2.0) for t in range(T)]), rtol=1e-10)
    with pytest.raises(ValueError):
        tracked_l2(a, b[:, :-1] if n > 1 else b[:-1] if T > 1 else b[:, :, :2], 1.0)
    with pytest.raises(ValueError):
        chamfer(a[0], a[0][:0])


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(4, 40), st.sampled_from([".obj", ".stl", ".ply", ".glb", ".off"]),
       st.floats(0.01, 10.0))
def test_random_convex_meshes_load_as_solids(seed, n, ext, size):
    import trimesh

    rng = np.random.default_rng(seed)
    hull = trimesh.convex.convex_hull(size * rng.normal(size=(n, 3)))
    if hull.volume < 1e-6 * size**3:  # (nearly) flat hull: not a solid
        return
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "m" + ext)
        hull.export(p)
        s = load_geometry(p, n_samples=200, seed=seed, density=700.0)
        # the file stores rounded vertices (OBJ: 8 digits): compare with the mesh it holds
        hull = trimesh.load(p, force="mesh")
        hull.merge_vertices()
    assert s.representation == "mesh" and s.n_points == 200 and s.attrs["watertight"]
    # mass = density x enclosed volume, shared equally by the samples
    np.testing.assert_allclose(s.total_mass, 700.0 * abs(hull.volume), rtol=1e-9)
    n_surf = s.attrs["surface_samples"]
    inside = hull.contains(s.rest_points[n_surf:])
    assert inside.all()
    # surface samples lie on the hull: for a convex polytope max_f (n_f . x - o_f) is the signed
    # distance for points inside or on it, zero on the surface (up to float32/float64 round-off)
    nrm = hull.face_normals
    off = (hull.triangles[:, 0] * nrm).sum(1)
    sd = (s.rest_points[:n_surf] @ nrm.T - off).max(1)
    assert np.abs(sd).max() < 1e-5 * size


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # trimesh casting NaN garbage while parsing
@SETTINGS
@given(st.integers(0, 2**32 - 1), st.sampled_from([".obj", ".stl", ".ply", ".glb", ".off"]), st.floats(0.0, 1.0),
       st.booleans())
def test_corrupt_meshes_never_raise_other_exceptions(seed, ext, where, garbage):
    import trimesh

    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "m" + ext)
        trimesh.creation.icosphere(subdivisions=1).export(p)
        data = open(p, "rb").read()
        if garbage:  # overwrite a random span with random bytes
            i = int(where * (len(data) - 1))
            data = data[:i] + rng.bytes(min(64, len(data) - i)) + data[i + 64:]
        else:
            data = data[: int(where * (len(data) - 1))]
        open(p, "wb").write(data)
        try:
            s = load_geometry(p, n_samples=50)
        except SceneError as e:
            assert p in str(e)
            return
    # a partially readable file may still hold a valid mesh; then the scene must be sane
    assert s.n_points == 50 and np.isfinite(s.rest_points).all() and (s.mass > 0).all()
