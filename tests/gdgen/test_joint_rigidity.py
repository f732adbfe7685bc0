"""The rigid-turn residual of a detected joint (gdgen.fit.joint_rigidity) and the joint model
selection that uses it (gdgen.method.GDGenMethod): a part turning rigidly about its hinge line
or pivot has residual ~0 and keeps its anchors without a second fit; a clamped bending rod
(its still points by the clamp look like a hinge) has residual ~1 and gets both fits."""
import numpy as np
import pytest

from gdgen.fit.anchors import detect_joint
from gdgen.fit.joint_rigidity import rigid_turn_residual
from gdgen.sim.synthetic import lattice_box

pytestmark = pytest.mark.filterwarnings("ignore::SyntaxWarning")


def _rot(axis, th):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K  # Rodrigues


def _door(n=(10, 12, 2)):
    """Fixed block (y < 0) and a door plate (y in [0, 0.2]) with its hinge along x at y = 0."""
    body, _ = lattice_box([0.2, 0.08, 0.02], [8, 3, 2], centre=(0.0, -0.045, 0.0))
    door, _ = lattice_box([0.2, 0.2, 0.02], list(n), centre=(0.0, 0.1, 0.0))
    return np.concatenate([body, door]), np.r_[np.zeros(len(body), bool), np.ones(len(door), bool)]


def _diag(X):
    return float(np.linalg.norm(X.max(0) - X.min(0)))


def test_a_rigidly_swinging_door_has_zero_residual_about_its_hinge():
    X, is_door = _door()
    frames = np.stack([np.where(is_door[:, None], X @ _rot([1, 0, 0], th).T, X) for th in np.linspace(0, 1.0, 10)])
    joint, why = detect_joint(X, frames, ~is_door, _diag(X), 0.03)
    assert joint is not None and joint["kind"] == "line", why
    # the detected line lies on the door's first row (y = 1/120 m), not on the true axis y = 0:
    # the turn about it explains the motion up to that offset, |offset| * theta / (motion)
    rho = rigid_turn_residual(X, frames, ~is_door, joint)
    assert rho < 0.1
    # the same motion about a line through the true axis: exact to round-off
    exact = dict(joint, points=np.array([[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    assert rigid_turn_residual(X, frames, ~is_door, exact) < 1e-12


def test_a_ball_joint_pendulum_turning_rigidly_has_zero_residual():
    X, is_door = _door()
    pivot = np.array([0.0, 0.0, 0.0])
    Rs = [_rot([0.3, 1.0, 0.5], th) @ _rot([1, 0, 0], 0.5 * th) for th in np.linspace(0, 0.8, 8)]
    frames = np.stack([np.where(is_door[:, None], (X - pivot) @ R.T + pivot, X) for R in Rs])
    joint = {"points": pivot[None], "kind": "point"}
    assert rigid_turn_residual(X, frames, ~is_door, joint) < 1e-12


def test_a_bending_part_is_not_a_rigid_turn():
    """The door bends instead of turning: displacement along z growing as (y / L)^2 (a clamped
    beam's shape, slope 0 at the 'hinge'). For small deflections the best turn is the least-
    squares line through the axis, so rho^2 = 1 - (int y^3)^2 / (int y^2 int y^4) = 1 - 15/16
    over y in [0, 1]: rho = 1/4 in the continuum (the 12-row lattice and the finite deflection
    move it by a few hundredths), well above the tolerance. A translation of the part along the
    axis (a slide) is no turn at all: residual 1 exactly (the best turn is the identity)."""
    X, is_door = _door()
    y = np.clip(X[:, 1], 0.0, None) / 0.2
    frames = np.stack([X + np.outer(is_door * a * y**2, [0, 0, 1.0]) for a in np.linspace(0, 0.06, 10)])
    joint = {"points": np.array([[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]), "kind": "line"}
    assert rigid_turn_residual(X, frames, ~is_door, joint) == pytest.approx(0.25, abs=0.03)
    slide = np.stack([X + np.outer(is_door * a, [1.0, 0, 0]) for a in np.linspace(0, 0.05, 6)])
    assert rigid_turn_residual(X, slide, ~is_door, joint) == pytest.approx(1.0, abs=1e-12)
    still = np.stack([X, X])
    assert rigid_turn_residual(X, still, ~is_door, joint) == np.inf
    with pytest.raises(ValueError, match="tracked positions"):
        rigid_turn_residual(X, frames[:, :5], ~is_door, joint)


def _clamped_rod_scene():
    from gdgen.sim.synthetic import smooth_model, synthetic_scene

    X, v = lattice_box([0.3, 0.012, 0.012], [30, 2, 2])
    model = smooth_model(X, v, 6, E=(2e7, 0, 0, 0))
    fixed = X[:, 0] < X[:, 0].min() + 1e-9
    return synthetic_scene(model, fixed, name="clamped_rod", n_obs=20, n_future=5, n_novel=5)


def _hinged_door_scene():
    """A door on a hinge along x, simulated by the reduced solver with the hinge pinned
    (released horizontal under a weak gravity -z, 1 m/s^2: it swings down ~0.6 rad as a rigid
    body over the 12 observed frames, slowly enough that its first row, 6 mm from the hinge,
    stays within 2 % of the diagonal: the joint is detected)."""
    from gdgen.sim.synthetic import model_from_weights, synthetic_scene

    X, is_door = _door(n=(8, 16, 2))
    _, vd = lattice_box([0.2, 0.2, 0.02], [8, 16, 2])
    w = np.stack([np.ones(len(X)), is_door.astype(float)], 1)
    model = model_from_weights(X, w, np.zeros((len(X), 2, 3)), vd, density=500.0, E=(1e6, 0, 0, 0))
    model.joint_anchors = {"points": np.array([[-0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]),
                           "w": np.ones((3, 2))}
    return synthetic_scene(model, ~is_door, name="hinged_door", n_obs=12, n_future=4, n_novel=4,
                           gravity=(0.0, 0.0, -1.0), novel_gravity=(0.0, 0.0, -1.0))


def test_residual_separates_the_hinged_door_from_the_clamped_rod():
    """Both scenes have a detected line joint; only the door turns rigidly about it."""
    from gdgen.method import GDGenMethod, ReducedMethodConfig

    cfg = ReducedMethodConfig.from_dict({"preset": "quick"})
    door, rod = _hinged_door_scene(), _clamped_rod_scene()
    for sc in (door, rod):
        joint, why = detect_joint(sc.rest_points, sc.observed.points, sc.fixed, sc.bbox_diag)
        assert joint is not None and joint["kind"] == "line", (sc.name, why)
    r_door = GDGenMethod.rigid_turn_residual(door, cfg)
    r_rod = GDGenMethod.rigid_turn_residual(rod, cfg)
    assert r_door < 0.5 * cfg.joint_rigid_tol
    assert r_rod > 5 * cfg.joint_rigid_tol


def test_clear_cut_joint_skips_the_fit_without_anchors_unless_the_tolerance_is_zero():
    from gdcore.methods import get_method

    scene = _hinged_door_scene()
    m = get_method("gdgen")
    fitted = m.fit(scene, {"preset": "quick"}, 0)
    sel = fitted.info["joint_selection"]
    assert sel["kept"] == "anchors" and sel["loss_without"] is None
    assert sel["rigid_turn_residual"] < 0.1
    assert fitted.payload["model"].joint_anchors is not None
    both = m.fit(scene, {"preset": "quick", "joint_rigid_tol": 0.0}, 0)
    sel0 = both.info["joint_selection"]
    assert sel0["loss_without"] is not None                  # the second fit ran
    # the skip keeps what the full selection keeps on this scene: the anchored model
    assert sel0["kept"] == "anchors", sel0
    assert sel0["loss_with_anchors"] == pytest.approx(sel["loss_with_anchors"], rel=1e-12)


def test_joint_rigid_tol_is_validated():
    from gdgen.method import ReducedMethodConfig

    with pytest.raises(ValueError, match="joint_rigid_tol"):
        ReducedMethodConfig.from_dict({"joint_rigid_tol": -1.0})
    with pytest.raises(ValueError, match="joint_rigid_tol"):
        ReducedMethodConfig.from_dict({"joint_rigid_tol": float("nan")})


def test_a_prismatic_joint_residual_is_that_of_a_translation_along_its_slide():
    """kind "slide" (a prismatic joint has no joint points): the best motion is x_ti = p_i + s_t a
    with s_t = mean_i (x_ti - p_i).a. A drawer translating along a: rho = 0 to round-off; the
    same drawer also sagging by b_t along z, orthogonal to a and uniform over the part: the
    translation along a explains only the a-component, rho^2 = sum b_t^2 / sum (s_t^2 + b_t^2)."""
    X, is_door = _door()
    a = np.array([0.0, 1.0, 0.0])
    s = np.linspace(0, 0.08, 8)
    slide = np.stack([X + np.outer(is_door * v, a) for v in s])
    joint = {"points": np.zeros((0, 3)), "kind": "slide", "direction": a}
    assert rigid_turn_residual(X, slide, ~is_door, joint) < 1e-12
    b = 0.5 * s
    sag = np.stack([X + np.outer(is_door * v, a) + np.outer(is_door * w, [0, 0, 1.0]) for v, w in zip(s, b)])
    expected = np.sqrt(np.sum(b ** 2) / np.sum(s ** 2 + b ** 2))
    assert rigid_turn_residual(X, sag, ~is_door, joint) == pytest.approx(expected, rel=1e-12)
    # a detected slide (gdgen.fit.anchors.detect_joint) gets the same residual
    found, why = detect_joint(X, slide, ~is_door, _diag(X), 0.03)
    assert found is not None and found["kind"] == "slide", why
    assert rigid_turn_residual(X, slide, ~is_door, found) < 1e-9
