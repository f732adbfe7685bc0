"""The procedural scene zoo: names and family table as data, determinism per seed, and
physically sane motion for one scene per family (every scene under ``-m slow``).

Scenes are generated into a temporary $GDGEN_CACHE.
"""
from __future__ import annotations

import os
import re

import numpy as np
import pytest

from scenes.errors import SceneError
from scenes.zoo import (FAMILIES, build_zoo_scene, generate_zoo_scene, load_zoo_scene, plan_scene,
                        zoo_cache_path, zoo_scenes)
from scenes.zoo.families import FAMILY

FLEX = {"soft-solid", "soft-on-rigid"}
#: floor penetration allowed at rest (m): flex vertices are spheres of radius 4 mm on a soft
#: contact and the sample points lie inside their lattice cells; PyBullet's contacts resolve
#: resting penetration to about a millimetre
#: time constant (s) of MuJoCo's default soft constraints (joint limits): solref = (0.02, 1)
SOLREF_TIME = 0.02
FLOOR_TOL = {"pile-bullet": 2e-3, "soft-solid": 5e-3, "soft-on-rigid": 5e-3}



def _first(family: str):
    return next(z for z in zoo_scenes() if z.family == family)


def _rigid_within(points: np.ndarray, sel: np.ndarray, k: int = 50) -> float:
    """Max relative change of pairwise distances among (a subset of) the selected points,
    relative to the rest distance + 1 cm (so the float32 round-off of the stored points,
    ~1e-7 m, does not dominate for points a millimetre apart)."""
    idx = np.nonzero(sel)[0][:: max(1, int(sel.sum()) // k)][:k]
    X = points[:, idx]
    D = np.linalg.norm(X[:, :, None] - X[:, None], axis=-1)
    return float((np.abs(D - D[0]) / (D[0] + 0.01)).max())


def _hull_depth(points: np.ndarray, body: np.ndarray) -> float:
    """Deepest penetration (m) of ``points`` into the convex hull of ``body`` (0 if none)."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(body).equations  # n . x + d <= 0 inside, |n| = 1
    signed = points @ eq[:, :3].T + eq[:, 3]
    inside = (signed <= 0).all(1)
    return float((-signed[inside].max(1)).max()) if inside.any() else 0.0


def _hinge_angle(points, rest, p0, axis):
    """Rotation angle (rad) of each point about the axis through p0, relative to rest."""
    u0 = rest - p0
    u0 -= np.outer(u0 @ axis, axis)
    u1 = points - p0
    u1 -= (u1 @ axis)[..., None] * axis
    return np.arctan2(np.cross(u0, u1) @ axis, (u0 * u1).sum(-1))


def check_zoo_scene(s, z):
    fam = FAMILY[z.family]
    n, diag = s.n_points, s.bbox_diag
    assert s.name == z.name and s.representation == z.representation and s.kind == z.family
    assert 500 <= n <= 2000
    assert (s.mass > 0).all() and (s.volume > 0).all() and s.part.shape == (n,)
    segs = s.segments()
    assert set(segs) == {"observed", "future", "novel"}
    assert 30 <= s.observed.n_frames <= 60 and 20 <= s.future.n_frames <= 30 and 30 <= s.novel.n_frames <= 50
    for key, seg in segs.items():
        assert seg.points.shape[1:] == (n, 3) and np.isfinite(seg.points).all()
        assert np.allclose(np.diff(seg.time), s.dt)
        if key != "future":
            assert np.array_equal(seg.points[0], s.rest_points), f"{z.name}/{key}: frame 0 is not the rest state"
        # fixed points never move (float32 storage)
        assert np.abs(seg.points[:, s.fixed] - s.rest_points[s.fixed]).max(initial=0.0) < 1e-6
    assert np.isclose(s.future.time[0], s.observed.time[-1] + s.dt)
    run = np.concatenate([s.observed.points, s.future.points])
    obs_move = np.abs(s.observed.points - s.rest_points).max()
    if fam.static:
        # starts at static equilibrium: the observed run stays at rest (float32 round-off)
        assert obs_move < 1e-5 * diag
        assert np.abs(s.novel.points - s.rest_points).max() > 0.02 * diag  # the novel push moves it
    else:
        assert obs_move > 0.05 * diag, f"{z.name}: observed motion {obs_move / diag:.3g} x size"
    if fam.settles:
        # it ends at rest: the last observed speed is < 2 % of the peak speed
        v = np.linalg.norm(np.diff(s.observed.points, axis=0), axis=2).max(1) / s.dt
        assert v[-1] < 0.02 * v.max(), f"{z.name}: still moving at {v[-1]:.3g} m/s (peak {v.max():.3g})"
    # the novel segment is a different motion
    k = min(s.observed.n_frames, s.novel.n_frames)
    assert np.abs(s.novel.points[:k] - s.observed.points[:k]).max() > 0.01 * diag
    # ... and a motion: the non-fixed points' mean displacement from rest peaks above 5 % of the
    # size (a force that only presses a part into its joint stop moves it ~1e-4 of the size)
    free = ~s.fixed
    nov_move = np.linalg.norm(s.novel.points[:, free] - s.rest_points[free], axis=2).mean(1).max()
    assert nov_move > 0.05 * diag, f"{z.name}: the novel segment barely moves ({nov_move / diag:.3g} x size)"
    # novel influence: along / against the initial motion of one part, a push, or tilted gravity
    kind = s.attrs["zoo_novel"]
    kind = kind.decode() if isinstance(kind, bytes) else str(kind)
    nov = s.novel
    if kind == "tilt":
        assert nov.force is None and np.isclose(np.linalg.norm(nov.gravity), 9.81)
        cos = nov.gravity @ s.gravity / (np.linalg.norm(nov.gravity) * np.linalg.norm(s.gravity))
        assert cos < np.cos(0.2)
    else:
        m = nov.force_mask
        assert m.any() and len(np.unique(s.part[m])) == 1, "the force acts on one part"
        assert np.allclose(nov.external_force(n).sum(0), nov.force)
        part_weight = 9.81 * s.mass[s.part == s.part[m][0]].sum()
        assert 0.29 * part_weight < np.linalg.norm(nov.force) < 1.01 * part_weight
        d0 = s.observed.points[5, m].mean(0) - s.rest_points[m].mean(0)
        if kind == "along":
            assert nov.force @ d0 > 0.9 * np.linalg.norm(nov.force) * np.linalg.norm(d0)
        elif kind == "against":
            assert nov.force @ d0 < -0.9 * np.linalg.norm(nov.force) * np.linalg.norm(d0)
        else:
            assert kind == "push" and abs(nov.force[2]) < 1e-9
    # rigid parts stay rigid (MuJoCo / PyBullet rigid bodies; flex parts excluded)
    rigid_parts = [0] if z.family == "soft-on-rigid" else ([] if z.family in FLEX else np.unique(s.part))
    for p in rigid_parts:
        for seg in (run, nov.points):
            assert _rigid_within(seg, s.part == p) < 1e-4, f"{z.name}: part {p} is not rigid"
    # floor: nothing sinks through it; at rest (the end of the run) within FLOOR_TOL
    if s.floor is not None:
        tol = FLOOR_TOL[z.family]
        assert run[-1, :, 2].min() > s.floor.z - tol
        for seg in (run, nov.points):
            # during an impact a body may go speed x contact_time into the floor before the
            # contact pushes it back (MuJoCo flex: the soft contact's time constant; PyBullet:
            # one step)
            v = np.abs(np.diff(seg[:, :, 2], axis=0)).max() / s.dt
            slack = tol + v * float(s.attrs["contact_time"])
            assert seg[:, :, 2].min() > s.floor.z - slack
    # no interpenetration of separate bodies at rest, the end of the run (every body here is
    # convex; 2 mm is 4 % of the smallest body, the contacts' penetration is a fraction of that)
    if z.family == "pile-bullet":
        for frame in (s.rest_points, run[-1]):  # released apart, settled in contact
            for a in np.unique(s.part):
                for b in np.unique(s.part):
                    if a != b:
                        assert _hull_depth(frame[s.part == a], frame[s.part == b]) < 2e-3
    if z.family == "pile-bullet":
        # the bodies tumble / roll and slide: some body turns > 30 deg, some moves > 2 cm sideways
        turn, shift = [], []
        for p in np.unique(s.part):
            X, Y = s.rest_points[s.part == p], run[-1][s.part == p]
            U, _, Vt = np.linalg.svd((X - X.mean(0)).T @ (Y - Y.mean(0)))
            turn.append(np.arccos(np.clip((np.trace(U @ Vt) - 1) / 2, -1, 1)))
            shift.append(np.linalg.norm((Y.mean(0) - X.mean(0))[:2]))
        assert max(turn) > np.radians(30) and max(shift) > 0.02
    if z.family == "soft-on-rigid":
        assert _hull_depth(run[-1][s.part == 1], run[-1][s.part == 0]) < 2e-3
    # representation payloads
    if z.representation == "mesh":
        assert s.mesh is not None and s.mesh.observed_vertices.shape[0] == s.observed.n_frames
    if z.representation == "gaussians":
        assert s.gaussians is not None and np.abs(s.gaussians.centres - s.rest_points).max() < 1e-6
    return s


# ----------------------------------------------------------------------------- data / API
def test_zoo_names_and_table():
    a, b = zoo_scenes(), zoo_scenes()
    assert a == b  # deterministic
    names = [z.name for z in a]
    assert len(set(names)) == len(names) >= 30
    assert len(FAMILIES) >= 8 and len({f.name for f in FAMILIES}) == len(FAMILIES)
    for z in a:
        assert re.fullmatch(r"zoo/[a-z0-9-]+-s\d+", z.name) and z.name == f"zoo/{z.family}-s{z.seed}"
        assert z.representation in FAMILY[z.family].representations
    for f in FAMILIES:
        assert sum(z.family == f.name for z in a) == f.count
    assert {z.representation for z in a} == {"points", "mesh", "gaussians"}
    kinds = {plan_scene(z).novel for z in a}
    assert {"along", "against", "tilt", "push"} <= kinds
    assert "zoo/door-hinge-z-limit-s0" in names


def test_plans_are_seeded():
    zs = [z for z in zoo_scenes() if z.family == "chain-hinge"]
    p0, p0b, p1 = plan_scene(zs[0]), plan_scene(zs[0]), plan_scene(zs[1])
    assert p0 == p0b and p0.digest() == p0b.digest()
    assert p0.spec.params != p1.spec.params and p0.digest() != p1.digest()
    assert 2 <= len(p0.spec.params["lengths"]) <= 7


def test_soft_material_ranges():
    """The flex families draw E (soft solids: 1e3-1e6 Pa) and nu (0-0.49) from their table's
    ranges (nu may be lowered for explicit-integration stability, never raised)."""
    assert FAMILY["soft-solid"].ranges["young"][1:] == (1e3, 1e6)
    for f in FLEX:
        assert FAMILY[f].ranges["poisson"][1:] == (0.0, 0.49)
    for z in zoo_scenes():
        if z.family in FLEX:
            p = plan_scene(z).spec.params
            lo, hi = FAMILY[z.family].ranges["young"][1:]
            assert lo <= p["young"] <= hi and 0.0 <= p["poisson"] <= 0.49


def test_unknown_name_is_a_clear_error():
    with pytest.raises(SceneError, match="zoo scene name"):
        load_zoo_scene("zoo/no-such-family-s0")


@pytest.mark.parametrize("family", [f.name for f in FAMILIES])
def test_deterministic_per_seed(family):
    z = _first(family)
    a, b = generate_zoo_scene(z, max_frames=8), generate_zoo_scene(z, max_frames=8)
    assert np.array_equal(a.rest_points, b.rest_points) and np.array_equal(a.mass, b.mass)
    for k in ("observed", "future", "novel"):
        assert np.array_equal(a.segment(k).points, b.segment(k).points)
    if a.novel.force is not None:
        assert np.array_equal(a.novel.force, b.novel.force)


@pytest.mark.parametrize("family", [f.name for f in FAMILIES])
def test_family_scene_is_physical(cache, family):
    z = _first(family)
    check_family_physics(check_zoo_scene(load_zoo_scene(z.name), z), z)
    assert zoo_cache_path(z).parent == cache / "zoo"


def test_cache_reuse_and_force(cache):
    z = _first("rest-hang")
    p = build_zoo_scene(z)
    mtime = os.stat(p).st_mtime_ns
    a = load_zoo_scene(z.name)
    assert os.stat(p).st_mtime_ns == mtime  # read from the cache, not regenerated
    b = load_zoo_scene(z.name, force=True)
    assert os.stat(p).st_mtime_ns != mtime
    assert np.array_equal(a.novel.points, b.novel.points)


# ----------------------------------------------------------------------------- family physics
def check_door(s, z):
    """Limited doors reach their joint limit and stay within it; free doors swing past 0.5 rad.

    The limit is a soft constraint (MuJoCo's default solref time constant 0.02 s): it is
    overshot by at most the impact speed x 0.02 s."""
    door = s.part == 1
    p0, axis = np.asarray(s.attrs["gt_hinge_point"]), np.asarray(s.attrs["gt_hinge_axis"])
    run = np.concatenate([s.observed.points, s.future.points])[:, door]
    ang = _hinge_angle(run, s.rest_points[door], p0, axis)
    far = np.linalg.norm(np.cross(s.rest_points[door] - p0, axis), axis=1) > 0.05
    q = ang[:, far].mean(1)
    assert np.ptp(ang[:, far], axis=1).max() < 1e-3  # one rigid rotation about the hinge axis
    lo, hi = np.asarray(s.attrs["gt_limit"], float)
    if "limit" in z.family:
        over = np.abs(np.diff(q)).max() / s.dt * SOLREF_TIME + 1e-3
        assert q.min() > lo - over and q.max() < hi + over
        reached = min(abs(q.min() - lo), abs(q.max() - hi))
        assert reached < over, f"{z.name}: limit not reached ({q.min():.3f}, {q.max():.3f}) vs ({lo}, {hi})"
    else:
        assert np.isnan(lo) and np.abs(q).max() > 0.5


def check_drawer(s):
    """The drawer slides to its end stop (soft, see :func:`check_door`) and rests there."""
    axis = np.asarray(s.attrs["gt_slide_axis"])
    travel = float(np.asarray(s.attrs["gt_limit"])[1])
    run = np.concatenate([s.observed.points, s.future.points])[:, s.part == 1]
    x = ((run - s.rest_points[s.part == 1]) @ axis).mean(1)
    over = np.abs(np.diff(x)).max() / s.dt * SOLREF_TIME + 1e-4
    assert travel <= x.max() < travel + over
    assert abs(x[-1] - travel) < 1e-3 * travel  # it comes to rest at the stop (gravity holds it there)


def check_family_physics(s, z):
    if z.family.startswith("door-hinge"):
        check_door(s, z)
    elif z.family == "drawer-slide-limit":
        check_drawer(s)


@pytest.mark.slow
@pytest.mark.parametrize("name", [z.name for z in zoo_scenes()])
def test_every_zoo_scene(cache, name):
    z = next(z for z in zoo_scenes() if z.name == name)
    s = check_zoo_scene(load_zoo_scene(name), z)
    check_family_physics(s, z)
