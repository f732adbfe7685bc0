"""GDGen fitting in Torch (paper section 4, appendix A): ``gdgen fit``.

Public API::

    from gdgen.fit import fit_gdgen, fit_eigenmodes_geometry_only, FitConfig, FitResult
    from gdgen.fit import save_model, load_model

    res = fit_gdgen(scene, {"preset": "quick"}, seed=0)
    rm = res.reduced_model()              # gdgen.reduced_model.ReducedModel
    w, grad_w = res.eigenmodes(points)    # (M,J+1), (M,J+1,3) at any points
    save_model("model.pt", res, scene); res2 = load_model("model.pt", scene)
"""
from gdgen.fit.config import FitConfig
from gdgen.fit.handles import handles_to_z
from gdgen.fit.model_io import load_model, save_model
from gdgen.fit.train import FitResult, fit_eigenmodes_geometry_only, fit_gdgen, kinematic_fit

__all__ = ["FitConfig", "FitResult", "fit_gdgen", "fit_eigenmodes_geometry_only", "save_model",
           "load_model", "handles_to_z", "kinematic_fit"]
