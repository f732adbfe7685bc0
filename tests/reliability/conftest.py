import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # badinputs, toy methods


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def fitted_model():
    """(FitResult, scene): a 2+2-step quick GDGen fit of the base scene (seconds)."""
    from badinputs import base_scene
    from gdgen.fit import fit_gdgen

    scene = base_scene()
    res = fit_gdgen(scene, {"preset": "quick", "steps_stage1": 2, "steps_stage2": 2}, seed=0, progress=False)
    return res, scene


@pytest.fixture(scope="session")
def model_file(fitted_model, tmp_path_factory):
    """(model .pt path, scene .h5 path) of :func:`fitted_model`."""
    from badinputs import write_base_h5
    from gdgen.fit import save_model

    res, scene = fitted_model
    d = tmp_path_factory.mktemp("model")
    save_model(d / "model.pt", res, scene)
    return str(d / "model.pt"), write_base_h5(str(d / "scene.h5"))
