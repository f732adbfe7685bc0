"""Joint anchors from a tracked observation (gdgen.fit.anchors) and their use in the reduced
solver: a door pinned on its hinge line swings as a rigid body about it; unpinned it falls."""
import numpy as np
import pytest

from gdgen.fit.anchors import observed_anchors
from gdgen.sim.reduced_solver import ReducedSolver, SolverConfig
from gdgen.sim.synthetic import lattice_box, model_from_weights

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")

G = np.array([0.0, 0.0, -9.81])


def _rot(axis, th):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _block_and_door(n_door=(8, 8, 2)):
    """Fixed block (y < 0) and a door plate (y in [0, 0.2]) hinged along the x axis."""
    body, vb = lattice_box([0.2, 0.08, 0.02], [8, 3, 2], centre=(0.0, -0.045, 0.0))
    door, vd = lattice_box([0.2, 0.2, 0.02], list(n_door), centre=(0.0, 0.1, 0.0))
    X = np.concatenate([body, door])
    is_door = np.r_[np.zeros(len(body), bool), np.ones(len(door), bool)]
    return X, is_door, vd


def test_observed_anchors_find_the_hinge_line():
    X0, is_door, _ = _block_and_door(n_door=(10, 12, 2))
    # hinge along x through the door's first row of points; the whole scene then tilted
    R = _rot([0.3, -0.5, 1.0], 0.7)
    X = X0 @ R.T
    axis = R @ np.array([1.0, 0.0, 0.0])
    p0 = R @ np.array([0.0, 0.2 / 24, 0.0])
    frames = np.stack([np.where(is_door[:, None], (X - p0) @ _rot(axis, th).T + p0, X)
                       for th in np.linspace(0, 1.2, 12)])
    w = np.stack([np.ones(len(X)), is_door.astype(float)], 1)
    diag = float(np.linalg.norm(X0.max(0) - X0.min(0)))
    anchors, why = observed_anchors(X, frames, w, ~is_door, diag, still=0.03)
    assert anchors is not None and anchors["kind"] == "line", why
    P = anchors["points"]
    d = P - p0
    dist = np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)
    assert dist.max() < 0.02 / 2 + 1e-9             # on the hinge line to within half the plate thickness
    u = (P[-1] - P[0]) / np.linalg.norm(P[-1] - P[0])
    assert abs(u @ axis) > 0.999
    assert np.linalg.norm(P[-1] - P[0]) > 0.15       # spans the door's edge (0.2 m, end points 0.18 m apart)
    np.testing.assert_allclose(anchors["w"], np.tile([1.0, 1.0], (len(P), 1)))  # the door's weights
    # nothing moves -> no anchors; a still region spread over a plane is not a joint
    assert observed_anchors(X, np.stack([X, X]), w, ~is_door, diag)[0] is None
    shift = np.where(is_door[:, None] & (X[:, 1] > 0.1)[:, None], X + [0.0, 0.0, 0.05], X)
    none, why = observed_anchors(X, np.stack([X, shift]), w, ~is_door, diag)
    assert none is None and "not a joint" in why


@pytest.mark.parametrize("anchored", [True, False])
def test_anchored_door_swings_rigidly_about_its_hinge_unanchored_falls(anchored):
    """Door hinged along x, released horizontal under gravity -z (a physical pendulum from
    90 deg). Anchored: the hinge line is a hard constraint (its points stay to round-off), the
    door stays rigid (its far edge keeps its distance to the axis within 2 %) and swings down.
    Unanchored (its weights are 0 on the fixed block, as with the Dirichlet gate): free fall,
    the backward-Euler drop sum_k k h^2 g = g h^2 n (n+1)/2 to the Newton tolerance."""
    X, is_door, vd = _block_and_door()
    w = np.stack([np.ones(len(X)), is_door.astype(float)], 1)
    model = model_from_weights(X, w, np.zeros((len(X), 2, 3)), vd, density=500.0, E=(1e6, 0, 0, 0))
    hinge = np.array([[-0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    if anchored:
        model.joint_anchors = {"points": hinge, "w": np.ones((3, 2))}
    dt, n = 1 / 30, 8
    s = ReducedSolver(model, dt, fixed=~is_door, config=SolverConfig())
    Zs, _ = s.rollout(n + 1, G)
    x = s.frames_to_points(Zs)
    xa = s.frames_to_points(Zs, points=hinge, w=np.ones((3, 2)))
    far = is_door & (X[:, 1] > X[is_door, 1].max() - 1e-9)
    if anchored:
        assert s.n_anchors == 3
        assert np.abs(xa - hinge[None]).max() < 1e-6
        r0 = np.linalg.norm(X[far][:, 1:], axis=1)
        r = np.linalg.norm(x[-1][far][:, 1:], axis=1)
        assert np.abs(r / r0 - 1).max() < 0.02
        assert (X[far, 2] - x[-1][far, 2]).min() > 0.05   # swung down by > ~15 deg
        assert np.abs(x[-1][~is_door] - X[~is_door]).max() < 1e-9
    else:
        drop = X[is_door, 2].mean() - x[-1][is_door, 2].mean()
        be = 9.81 * dt**2 * n * (n + 1) / 2
        assert abs(drop - be) < 1e-3 * be


def test_fitted_two_cube_hinge_turns_under_lateral_gravity_and_holds_under_vertical():
    """The appendix two-cube experiment from a fit (quick preset): observed rotating about the
    vertical axis through the corner, the fitted system turns under lateral gravity and barely
    moves under vertical gravity (the hinge carries the weight). Measured at the quick preset,
    20 frames: 5.1 / 4.4 deg lateral, 0.16 deg vertical; asserted with a 2x margin each way."""
    from dataclasses import replace

    from scenes.resolve import load_scene
    from gdcore.methods import get_method
    from scenes.scene import Segment

    scene = load_scene("two_cube_articulated")
    m = get_method("gdgen")
    fitted = m.fit(scene, {"preset": "quick"}, 0)
    assert "joint" not in " ".join(fitted.info["skipped"])  # a joint was found
    top = (~scene.fixed) & (scene.rest_points[:, 2] > 0)
    angle = {}
    for axis, g in {"x": (9.81, 0, 0), "z": (0, 0, -9.81)}.items():
        seg = Segment(time=np.arange(20) * scene.dt, gravity=np.asarray(g, float),
                      points=np.repeat(scene.rest_points[None], 20, 0))
        x = m.rollout(fitted, replace(scene, novel=seg), "novel")
        a, b = scene.rest_points[top], x[-1][top]
        ca, cb = a - a.mean(0), b - b.mean(0)
        U, _, Vt = np.linalg.svd(ca.T @ cb)
        R = Vt.T @ np.diag([1, 1, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
        angle[axis] = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert angle["x"] > 2.5
    assert angle["z"] < 0.35


def test_joint_selection_keeps_the_better_calibrated_model_on_a_clamped_rod():
    """A stiff rod clamped at one end (simulated by the reduced solver itself): its still points
    by the clamp lie on a line, so a "hinge" is detected although nothing is jointed. GDGen then
    also fits without joint anchors and keeps the model with the lower calibrated observed loss."""
    from gdcore.methods import get_method
    from gdgen.sim.synthetic import smooth_model, synthetic_scene

    X, v = lattice_box([0.3, 0.012, 0.012], [30, 2, 2])
    model = smooth_model(X, v, 6, E=(2e7, 0, 0, 0))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    scene = synthetic_scene(model, fixed, name="clamped_rod", n_obs=20, n_future=5, n_novel=5)
    fitted = get_method("gdgen").fit(scene, {"preset": "quick"}, 0)
    sel = fitted.info["joint_selection"]
    assert sel["joint"].startswith("line joint")
    kept_anchors = fitted.payload["model"].joint_anchors is not None
    assert kept_anchors == (sel["kept"] == "anchors")
    assert fitted.info["calibration_loss"] == min(sel["loss_with_anchors"], sel["loss_without"])


def _tilted_scene():
    X0, is_door, vd = _block_and_door(n_door=(10, 12, 2))
    R = _rot([0.3, -0.5, 1.0], 0.7)
    diag = float(np.linalg.norm(X0.max(0) - X0.min(0)))
    return X0 @ R.T, is_door, vd, R, diag


def test_kinematic_joint_tells_slide_hinge_and_ball_apart():
    """The rigid motion of the part next to the fixed body: a translation along d is a
    prismatic joint (direction d); a rotation about a fixed axis a hinge on
    that axis; a rotation about a fixed point with a turning axis a ball joint there; a
    non-rigid motion no joint."""
    from gdgen.fit.anchors import detect_joint, kinematic_joint

    X, door, _, R, diag = _tilted_scene()
    fixed = ~door
    d = R @ np.array([0.0, 1.0, 0.2]) / np.hypot(1.0, 0.2)
    slide = np.stack([np.where(door[:, None], X + s * d, X) for s in np.linspace(0, 0.08, 10)])
    j, why = kinematic_joint(X, slide, fixed, diag)
    assert j["kind"] == "slide" and len(j["points"]) == 0, why
    assert abs(j["direction"] @ d) > 1 - 1e-9 and j["part"].sum() == door.sum()
    # the still-point detection finds nothing here (no point of the drawer is still)
    assert detect_joint(X, slide, fixed, diag, detection="still")[0] is None
    assert detect_joint(X, slide, fixed, diag)[0]["kind"] == "slide"
    # a slide that comes back without a stop has a spring the gated modes would cut: no joint
    spring = np.stack([np.where(door[:, None], X + 0.04 * (1 - np.cos(a)) * d, X) for a in np.linspace(0, 4, 12)])
    j, why = detect_joint(X, spring, fixed, diag)
    assert j is None and "slides back" in why

    axis = R @ np.array([1.0, 0.0, 0.0])
    p0 = R @ np.array([0.0, -0.01, 0.0])        # off the door: no door point is still
    hinge = np.stack([np.where(door[:, None], (X - p0) @ _rot(axis, th).T + p0, X) for th in np.linspace(0, 1.0, 10)])
    j, why = kinematic_joint(X, hinge, fixed, diag)
    assert j["kind"] == "line", why
    q = j["points"] - p0
    assert np.linalg.norm(q - np.outer(q @ axis, axis), axis=1).max() < 1e-9   # exactly on the axis
    assert np.linalg.norm(j["points"][-1] - j["points"][0]) > 0.179    # spans the door points (0.18 m along x)

    ball = np.stack([np.where(door[:, None], (X - p0) @ _rot([1.0, np.sin(3 * th), 0.5 * th], th).T + p0, X)
                     for th in np.linspace(0, 1.0, 10)])
    j, why = kinematic_joint(X, ball, fixed, diag)
    assert j["kind"] == "point", why
    assert np.linalg.norm(j["points"][0] - p0) < 1e-9

    rng = np.random.default_rng(0)
    soft = np.stack([np.where(door[:, None], X + s * rng.normal(size=X.shape), X) for s in (0.0, 0.02, 0.04)])
    j, why = kinematic_joint(X, soft, fixed, diag)
    assert j is None and "rigidly" in why


@pytest.mark.parametrize("limited", [False, True])
def test_slide_joint_keeps_the_part_on_its_slide(limited):
    """A door plate on a prismatic joint along d (its weights 0 on the fixed block, as with the
    Dirichlet gate) under gravity tilted off d: free along d, backward Euler moves it
    sum_k k h^2 (g . d) = (g . d) h^2 n (n+1)/2; off d the penalty (stiffness c_fix m / h^2)
    leaves at most the static offset |g_perp| h^2 / c_fix per point. With the range [0, s_hi]
    it stops at s_hi, beyond it by at most the stop's offset for the whole load g h^2 / c_floor."""
    X, door, vd, R, diag = _tilted_scene()
    w = np.stack([np.ones(len(X)), door.astype(float)], 1)
    model = model_from_weights(X, w, np.zeros((len(X), 2, 3)), vd, density=500.0, E=(1e6, 0, 0, 0))
    d = R @ np.array([0.0, 1.0, 0.0])
    g = -9.81 * (0.6 * d + 0.8 * R @ np.array([0.0, 0.0, 1.0]))  # |g| = 9.81, g . d = -5.886
    s_hi = 0.01
    model.joint_anchors = {"points": np.zeros((0, 3)), "w": np.zeros((0, 2)), "slide_direction": -d,
                           "slide_points": X[door], "slide_w": w[door]}
    if limited:
        model.joint_anchors.update(stop_direction=-d, stop_range=np.array([0.0, s_hi]), stop_points=X[door],
                                   stop_w=w[door])
    dt, n = 1 / 30, 8
    cfg = SolverConfig(tol=1e-8)
    s = ReducedSolver(model, dt, fixed=~door, config=cfg)
    Zs, _ = s.rollout(n + 1, g)
    u = s.frames_to_points(Zs)[-1][door] - X[door]
    along = u @ -d
    perp = np.linalg.norm(u - np.outer(u @ d, d), axis=1)
    gd = 9.81 * 0.6
    assert perp.max() < 9.81 * 0.8 * dt**2 / cfg.c_fix * 1.01
    if limited:
        assert s_hi <= along.mean() < s_hi + 9.81 * dt**2 / cfg.c_floor * 1.01
    else:
        be = gd * dt**2 * n * (n + 1) / 2
        assert abs(along.mean() - be) < 1e-3 * be


def test_observed_stop_is_an_impact_not_a_turnaround():
    """A part that slides at constant speed into a stop and rests there shows a stop (range
    [0, final travel]); one that swings back and forth (a cosine) or settles smoothly
    (critically damped, 1 - (1 + t) e^-t) does not."""
    from gdgen.fit.anchors import observed_stop

    X, door, _, R, _ = _tilted_scene()
    d = R @ np.array([0.0, 1.0, 0.0])
    t = np.arange(40)

    def run(s):
        return np.stack([np.where(door[:, None], X + si * d, X) for si in s])

    hit = np.minimum(t * 0.01, 0.15)
    st = observed_stop(X, run(hit), door)
    assert st is not None and abs(st["direction"] @ d) > 1 - 1e-9
    np.testing.assert_allclose(st["range"], [0.0, 0.15], atol=1e-9)
    assert observed_stop(X, run(0.1 * (1 - np.cos(2 * np.pi * t / 20))), door) is None
    tau = t / 6.0
    assert observed_stop(X, run(0.15 * (1 - (1 + tau) * np.exp(-tau))), door) is None
