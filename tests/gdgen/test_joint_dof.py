"""A pinned carcass leaves a hinged door, a prismatic drawer and a ball-joint pendulum their
DOF: fitted on a zoo scene (quick preset, seed 0), the physics rollout of the observed window
moves the part as far as observed. Measure: the mean displacement of the non-fixed points from
rest, its largest value over the window (the end value of a swinging pendulum compares phases,
not reach), physics / observed in [0.9, 1.5] (a part that left its joint and falls free
overshoots). Slow: one GDGen fit per scene (~20-45 s each on 2 cores)."""
import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.filterwarnings("ignore::SyntaxWarning")]


def _reach(points, rest, free):
    """max_t mean_i |x_t,i - X_i| (m) over the non-fixed points."""
    return float(np.linalg.norm(points[:, free] - rest[free], axis=2).mean(1).max())


@pytest.mark.parametrize("name", ["zoo/drawer-slide-limit-s0", "zoo/door-hinge-z-limit-s0", "zoo/pendulum-ball-s0"])
def test_pinned_carcass_leaves_the_part_its_dof(name):
    from gdgen.method import GDGenMethod
    from scenes.resolve import load_scene

    scene = load_scene(name)
    m = GDGenMethod()
    fitted = m.fit(scene, {"preset": "quick"})
    assert fitted.payload["model"].joint_anchors is not None, fitted.info["skipped"]
    x = m.rollout(fitted, scene, "observed")
    free = ~np.asarray(scene.fixed)
    ratio = _reach(x, scene.rest_points, free) / _reach(scene.observed.points, scene.rest_points, free)
    assert 0.9 <= ratio <= 1.5, f"{name}: physics / observed reach {ratio:.3f}"


def test_rigid_part_mode_reaches_mesh_vertices():
    """With a jointed rigid part (FitConfig.rigid_part_mode) the reduced model has one more
    column than the eigenmode network; the fitted model's weights at any points carry it too, so
    mesh vertices follow the part: at the rest sample points the mesh basis is the model's."""
    from gdgen.fit import fit_gdgen
    from gdgen.sim.outputs import mesh_vertex_basis
    from gdgen.sim.system import point_basis
    from scenes.resolve import load_scene

    scene = load_scene("zoo/drawer-slide-limit-s0")
    res = fit_gdgen(scene, {"preset": "quick", "steps_stage1": 20, "steps_stage2": 5}, progress=False)
    model = res.reduced_model()
    assert model.w.shape[1] == res.n_handles + 1
    np.testing.assert_array_equal(model.w[:, -1], ~np.asarray(scene.fixed))  # the drawer's indicator
    np.testing.assert_allclose(mesh_vertex_basis(res, scene.rest_points), point_basis(scene.rest_points, model.w))
