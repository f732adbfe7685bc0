"""Built-in scene registry: every scene loads/validates, generation is deterministic and
cached, and the MuJoCo reference motion obeys the physics its description claims.

Cheap scenes are generated in the default suite (into a temporary $GDGEN_CACHE); all
scenes (incl. the two soft-body GS scenes, ~10 s each) under ``-m slow``.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

from scenes.errors import SceneError
from scenes.registry import SCENES, TABLE_SCENES, cache_path, scene_names
from scenes.resolve import load_scene

CHEAP = ["two_cube_articulated", "two_cube_discontinuum", "two_cube_soft", "cabinet", "cabinet_pc",
         "multi_object", "rope", "robot_arm", "robot_arm_pc"]
SOFT = ["duck", "torus"]



def _rigid_within(points: np.ndarray, sel: np.ndarray, k: int = 60) -> float:
    """Max relative change of pairwise distances among (a subset of) the selected points."""
    idx = np.nonzero(sel)[0][:k]
    X = points[:, idx]
    D = np.linalg.norm(X[:, :, None] - X[:, None], axis=-1)
    ref = D[0] + np.eye(len(idx))
    return float((np.abs(D - D[0]) / ref).max())


def check_scene(name: str):
    spec = SCENES[name]
    s = load_scene(name)
    n = spec.n_points
    assert s.name == name and s.representation == spec.representation
    assert s.rest_points.shape == (n, 3) and np.isfinite(s.rest_points).all()
    assert s.mass.shape == (n,) and (s.mass > 0).all() and s.volume.shape == (n,) and (s.volume > 0).all()
    assert s.fixed.shape == (n,) and s.part.shape == (n,)
    assert np.isclose(s.dt, spec.dt)
    segs = s.segments()
    want = {"novel"} if name == "two_cube_soft" else {"observed", "future", "novel"}
    assert set(segs) == want
    for key, seg in segs.items():
        T = getattr(spec, f"n_{key}")
        assert seg.points.shape == (T, n, 3) and np.isfinite(seg.points).all()
        # frames are dt apart; future continues the observed run
        assert np.allclose(np.diff(seg.time), spec.dt)
        if key != "future":
            assert np.array_equal(seg.points[0], s.rest_points), f"{name}/{key}: frame 0 is not the rest state"
        # fixed points never move (float32 storage)
        assert np.abs(seg.points[:, s.fixed] - s.rest_points[s.fixed]).max(initial=0.0) < 1e-6
        # something actually moves
        assert np.abs(seg.points - s.rest_points).max() > 0.01 * s.bbox_diag
    if "future" in segs:
        assert np.isclose(s.future.time[0], s.observed.time[-1] + s.dt)
    nov = s.novel
    assert np.allclose(nov.gravity, spec.novel_gravity)
    if spec.novel_force is not None:
        assert np.allclose(nov.force, spec.novel_force) and nov.force_mask.shape == (n,) and nov.force_mask.any()
        assert np.allclose(nov.external_force(n).sum(0), spec.novel_force)
    assert nov.description == spec.novel_desc
    if spec.representation == "mesh":
        m = s.mesh
        assert m is not None and m.faces.max() < len(m.vertices) and m.part.shape == (len(m.vertices),)
        assert m.observed_vertices.shape == (spec.n_observed, len(m.vertices), 3)
        assert np.array_equal(m.observed_vertices[0], m.vertices)
    else:
        assert s.mesh is None
    if spec.representation == "gaussians":
        g = s.gaussians
        assert g is not None and g.centres.shape == (n, 3)
        assert np.abs(g.centres - s.rest_points).max() < 1e-6  # read back from the 3DGS PLY
        assert ((g.opacities > 0) & (g.opacities < 1)).all()
        ev = np.linalg.eigvalsh(g.covariances)
        assert (ev > 0).all()
        assert str(s.attrs["gs_ply"]).endswith(".ply") and cache_path(name).with_suffix(".ply").exists()
    return s


def test_registry_is_data():
    assert TABLE_SCENES == ["duck", "torus", "rope", "robot_arm", "robot_arm_pc", "cabinet", "cabinet_pc",
                            "multi_object"]
    names = scene_names()
    for n in TABLE_SCENES + ["two_cube_articulated", "two_cube_discontinuum", "two_cube_soft"]:
        assert n in names
    assert SCENES["duck"].representation == SCENES["torus"].representation == "gaussians"
    assert SCENES["robot_arm"].representation == SCENES["cabinet"].representation == "mesh"
    for n in ("rope", "robot_arm_pc", "cabinet_pc", "multi_object"):
        assert SCENES[n].representation == "points"
    for name in TABLE_SCENES:  # the paper's scale (~1000 points)
        assert 800 <= SCENES[name].n_points <= 1500
    # the end-to-end target size: 2000 points, 50 + 30 + 50 frames
    big = SCENES["cabinet_2000"]
    assert (big.n_points, big.n_observed, big.n_future, big.n_novel) == (2000, 50, 30, 50)
    assert big.name not in TABLE_SCENES
    # the hash changes with the spec
    a = SCENES["rope"]
    assert a.digest() != dataclasses.replace(a, seed=a.seed + 1).digest()


@pytest.mark.parametrize("name", CHEAP)
def test_scene_loads_and_validates(cache, name):
    check_scene(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", SOFT)
def test_soft_scene_loads_and_validates(cache, name):
    s = check_scene(name)
    # dropped onto the floor: ends above it (flex vertex radius + soft-contact penetration)
    assert s.floor is not None and s.future.points[-1, :, 2].min() > s.floor.z - 5e-3
    assert s.future.points[-1, :, 2].mean() < s.rest_points[:, 2].mean() - 0.05  # it fell


def test_gaussian_scene_ply_round_trip(cache, monkeypatch):
    """A duck with few frames (fast): splats written as a 3DGS PLY and read back."""
    short = dataclasses.replace(SCENES["duck"], n_observed=3, n_future=2, n_novel=2)
    monkeypatch.setitem(SCENES, "duck", short)
    s = check_scene("duck")
    assert s.floor is not None and s.representation == "gaussians"
    assert np.abs(s.gaussians.colours.mean(0) - np.array(short.params["colour"])).max() < 0.05


def test_cache_and_paths(cache):
    p = cache_path("two_cube_articulated")
    assert p.parent == cache and SCENES["two_cube_articulated"].digest() in p.name
    load_scene("two_cube_articulated")
    mtime = os.stat(p).st_mtime_ns
    load_scene("two_cube_articulated")
    assert os.stat(p).st_mtime_ns == mtime  # cached: not regenerated
    s1 = load_scene(str(p))  # an .h5 path is read as an observation file
    s2 = load_scene("two_cube_articulated", regenerate=True)
    assert os.stat(p).st_mtime_ns != mtime
    assert np.array_equal(s1.observed.points, s2.observed.points)  # deterministic regeneration
    with pytest.raises(SceneError):
        load_scene("no_such_scene")


def test_deterministic_generation():
    from scenes.generate import generate

    spec = dataclasses.replace(SCENES["multi_object"], n_observed=12, n_future=2, n_novel=3)
    a, b = generate(spec), generate(spec)
    assert np.array_equal(a.rest_points, b.rest_points) and np.array_equal(a.mass, b.mass)
    for k in ("observed", "future", "novel"):
        assert np.array_equal(a.segment(k).points, b.segment(k).points)
    c = generate(dataclasses.replace(spec, seed=spec.seed + 1))
    assert not np.array_equal(a.rest_points, c.rest_points)


def test_mesh_and_pc_variants_share_motion(cache):
    for mesh_name, pc_name in (("robot_arm", "robot_arm_pc"), ("cabinet", "cabinet_pc")):
        m, p = load_scene(mesh_name), load_scene(pc_name)
        assert np.array_equal(m.rest_points, p.rest_points)
        assert np.array_equal(m.observed.points, p.observed.points)
        assert np.array_equal(m.novel.points, p.novel.points)


# ----------------------------------------------------------------------------- physics
def test_multi_object_rigid_bodies_settle_on_floor(cache):
    s = load_scene("multi_object")
    assert s.floor is not None and len(np.unique(s.part)) == 5 and not s.fixed.any()
    pts = np.concatenate([s.observed.points, s.future.points])
    for b in range(5):
        sel = s.part == b
        for seg in (pts, s.novel.points):
            assert _rigid_within(seg, sel) < 1e-4, f"body {b} is not rigid"
        last = pts[-1, sel]
        assert last[:, 2].min() > s.floor.z - 2e-3  # above the floor (soft-contact penetration ~mm)
        assert last[:, 2].min() < s.floor.z + 0.02  # ... and on it (or on a body lying on it)
        assert np.abs(pts[-1, sel] - pts[-2, sel]).max() / s.dt < 0.05  # at rest (m/s)
    # total mass = sum of MuJoCo body masses (density 500 kg/m^3 x volume of the sampled shapes)
    assert np.isclose(s.total_mass, 500.0 * s.volume.sum(), rtol=0.02)


def test_rope_fixed_end_and_rigid_segments(cache):
    s = load_scene("rope")
    anchor = s.part == 0
    assert np.array_equal(s.fixed, anchor) and anchor.sum() > 10
    for seg in s.segments().values():
        assert np.abs(seg.points[:, anchor] - s.rest_points[anchor]).max() < 1e-6
        for k in (1, 8, 15):
            assert _rigid_within(seg.points, s.part == k) < 1e-4
    # released 0.8 rad below the horizontal, the free tip swings down through the vertical
    # (anchor height - length = its lowest possible height); the +y novel force pushes it to +y
    tip = s.part == s.part.max()
    low = s.observed.points[:, tip, 2].mean(1).min()
    assert low < s.rest_points[tip, 2].mean() - 0.1
    assert low > s.attrs["gt_anchor"][2] - SCENES["rope"].params["length"] - 0.02
    assert s.novel.points[-1, tip, 1].mean() > s.observed.points[len(s.novel.points) - 1, tip, 1].mean() + 0.02
    assert np.array_equal(s.novel.force_mask, tip)


def _axis_distance(points, p0, axis):
    d = points - p0
    return np.linalg.norm(d - (d @ axis)[..., None] * axis, axis=-1), d @ axis


def test_cabinet_door_rotates_about_hinge(cache):
    s = load_scene("cabinet")
    p0, axis = np.asarray(s.attrs["gt_hinge_point"]), np.asarray(s.attrs["gt_hinge_axis"])
    door = s.part == 1
    assert np.array_equal(s.fixed, s.part == 0)
    for seg in s.segments().values():
        r, h = _axis_distance(seg.points[:, door], p0, axis)
        assert np.abs(r - r[0]).max() < 1e-5 * (1 + r[0].max())  # distance to the hinge axis is constant
        assert np.abs(h - h[0]).max() < 1e-5  # and so is the height along it
        assert _rigid_within(seg.points, door) < 1e-4
    # gravity opens the tilted door: rotation angle about the axis grows to > 0.3 rad
    x0 = s.rest_points[door] - p0
    x1 = s.future.points[-1, door] - p0
    u0, u1 = x0 - np.outer(x0 @ axis, axis), x1 - np.outer(x1 @ axis, axis)
    ang = np.arctan2(np.cross(u0, u1) @ axis, (u0 * u1).sum(1))
    assert np.abs(ang).mean() > 0.3 and np.ptp(ang[np.linalg.norm(u0, axis=1) > 0.05]) < 1e-3
    # the handle force mask lies on the door
    assert s.novel.force_mask.sum() >= 5 and not (s.novel.force_mask & ~door).any()
    # mesh vertices move with their parts too
    mv = s.mesh.observed_vertices[:, s.mesh.part == 1]
    r, _ = _axis_distance(mv, p0, axis)
    assert np.abs(r - r[0]).max() < 1e-5 * (1 + r[0].max())


def test_robot_arm_links_rigid_base_fixed(cache):
    s = load_scene("robot_arm_pc")
    assert np.array_equal(s.fixed, s.part == 0)
    for seg in s.segments().values():
        for k in range(1, s.part.max() + 1):
            assert _rigid_within(seg.points, s.part == k) < 1e-4
    tip = s.part == s.part.max()
    assert s.observed.points[-1, tip, 2].mean() < s.rest_points[tip, 2].mean() - 0.1  # it droops


def _two_cube_geometry(s):
    e = float(s.attrs["gt_edge"])
    bottom, top = s.part == 0, s.part == 1
    assert abs(bottom.sum() - top.sum()) <= 1
    tol = 1e-6
    assert (s.rest_points[bottom] <= tol).all() and (s.rest_points[bottom] >= -e - tol).all()
    assert (s.rest_points[top] >= -tol).all() and (s.rest_points[top] <= e + tol).all()
    # they touch at the corner (the origin): both have points within a few % of an edge of it
    for sel in (bottom, top):
        assert np.linalg.norm(s.rest_points[sel], axis=1).min() < 0.15 * e
    assert np.array_equal(s.fixed, bottom)
    return e, bottom, top


def test_two_cube_articulated_hinge(cache):
    s = load_scene("two_cube_articulated")
    e, bottom, top = _two_cube_geometry(s)
    for seg in s.segments().values():
        r, h = _axis_distance(seg.points[:, top], np.zeros(3), np.array([0.0, 0.0, 1.0]))
        assert np.abs(r - r[0]).max() < 1e-5 and np.abs(h - h[0]).max() < 1e-5  # rotation about z through the corner
        assert _rigid_within(seg.points, top) < 1e-4
    c0 = s.rest_points[top].mean(0)
    c1 = s.future.points[-1, top].mean(0)
    assert np.degrees(abs(np.arctan2(c1[1], c1[0]) - np.arctan2(c0[1], c0[0]))) > 10  # it turned


def test_two_cube_discontinuum_free_fall(cache):
    s = load_scene("two_cube_discontinuum")
    e, bottom, top = _two_cube_geometry(s)
    spec = SCENES["two_cube_discontinuum"]
    h = float(s.attrs["mujoco_timestep"])
    for seg, g in ((s.observed, s.gravity), (s.novel, s.novel.gravity)):
        d = seg.points[:, top] - s.rest_points[top]
        assert np.abs(d - d[:, :1]).max() < 1e-5  # pure translation (a separate rigid body)
        t = seg.time - seg.time[0]
        # free fall x = g t^2 / 2; MuJoCo's semi-implicit Euler with step h gives
        # x_n = g h^2 n(n+1)/2, i.e. an O(h) error g h t / 2
        err = np.abs(d[:, 0] - 0.5 * np.outer(t**2, g)).max(1)
        assert (err <= 0.5 * np.linalg.norm(g) * h * t + 1e-5).all()
    assert spec.gravity == SCENES["two_cube_articulated"].gravity


def test_two_cube_soft_novel_only(cache):
    s = load_scene("two_cube_soft")
    e, bottom, top = _two_cube_geometry(s)
    assert s.observed is None and s.future is None and s.novel is not None
    d = s.novel.points[-1, top] - s.rest_points[top]
    assert d[:, 1].mean() < -0.01  # pulled along the novel gravity (-y)
    assert _rigid_within(s.novel.points, top) > 1e-3  # and it deforms (soft, not rigid)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_from_scratch(tmp_path, monkeypatch, name):
    monkeypatch.setenv("GDGEN_CACHE", str(tmp_path))
    check_scene(name)


def test_novel_force_accelerates_free_body_by_f_over_m():
    """The novel force is applied as Segment.external_force says (total F over the masked
    points) and rest/mass is MuJoCo's body mass: a free cube with no gravity moves its
    centre by x = F t^2 / (2 m) (semi-implicit Euler error F h t / (2 m))."""
    from scenes.generate import generate

    spec = dataclasses.replace(SCENES["two_cube_discontinuum"], n_observed=0, n_future=0, n_novel=20,
                               novel_gravity=(0.0, 0.0, 0.0), novel_force=(0.0, 3.0, -1.0))
    s = generate(spec)
    top = s.novel.force_mask
    assert np.array_equal(top, s.part == 1)
    m = s.mass[top].sum()
    assert np.isclose(m, 500.0 * 0.2**3, rtol=1e-9)  # density x cube volume
    a = np.asarray(spec.novel_force) / m
    t = s.novel.time
    h = spec.dt / spec.params["substeps"]
    # the force acts at the points' centroid, off the COM: the cube also turns, so track the
    # COM (cube centre (e/2, e/2, e/2)) through the best rigid fit of each frame
    X = s.rest_points[top]
    com0 = np.full(3, 0.1)
    d = []
    for Y in s.novel.points[:, top]:
        U, _, Vt = np.linalg.svd((X - X.mean(0)).T @ (Y - Y.mean(0)))
        R = (U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt).T
        d.append(Y.mean(0) + R @ (com0 - X.mean(0)) - com0)
    d = np.array(d)
    err = np.linalg.norm(d - 0.5 * np.outer(t**2, a), axis=1)
    assert (err <= 0.5 * np.linalg.norm(a) * h * t + 1e-6).all()
    assert np.abs(s.novel.points[:, s.part == 0] - s.rest_points[s.part == 0]).max() < 1e-6
