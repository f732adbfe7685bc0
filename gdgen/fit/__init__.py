"""GDGen fitting in Torch (paper section 4, appendix A): ``gdgen fit``.

Public API::

    from gdgen.fit import fit_gdgen, fit_eigenmodes_geometry_only, FitConfig, FitResult
    from gdgen.fit import save_model, load_model

    res = fit_gdgen(scene, {"preset": "quick"}, seed=0)
    rm = res.reduced_model()              # gdgen.reduced_model.ReducedModel
    w, grad_w = res.eigenmodes(points)    # (M,J+1), (M,J+1,3) at any points
    save_model("model.pt", res, scene); res2 = load_model("model.pt", scene)

The names are imported on first access, so ``import gdgen.fit.cli`` (``gdgen --help``) does
not load Torch.
"""
import importlib

_EXPORTS = {"FitConfig": "gdgen.fit.config", "handles_to_z": "gdgen.fit.handles",
            "load_model": "gdgen.fit.model_io", "save_model": "gdgen.fit.model_io",
            "FitResult": "gdgen.fit.train", "fit_eigenmodes_geometry_only": "gdgen.fit.train",
            "fit_gdgen": "gdgen.fit.train", "kinematic_fit": "gdgen.fit.train"}

__all__ = ["FitConfig", "FitResult", "fit_gdgen", "fit_eigenmodes_geometry_only", "save_model",
           "load_model", "handles_to_z", "kinematic_fit"]


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'gdgen.fit' has no attribute {name!r}")
