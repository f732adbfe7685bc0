"""Saved GDGen model: one ``torch.save`` dict (format version ``FORMAT_VERSION``).

Keys: ``format``, ``version``; ``field`` = {arch, state} of the eigenmode MLP (its state holds
the rest-bbox normalisation buffers ``centre`` (3,) m and ``scale`` m); ``material`` = {arch,
state} or None; ``J``; ``E`` (N,4) Pa; ``nu``; ``axes`` (3,3); ``config`` (FitConfig as a dict);
``handles`` list of (T_o,J+1,7) world handles; ``losses``; ``info``; ``kinematic_fit``;
``rest_points`` (N,3) m, ``volume`` (N,) m^3, ``mass`` (N,) kg; ``fingerprint`` (the scene's
``Scene.fingerprint()``), ``scene_name``, ``scene_source``. Only tensors, numbers, strings,
lists and dicts are stored, so it loads with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from gdgen.fit.config import FitConfig
from gdgen.fit.eigenmodes import EigenmodeField
from gdgen.fit.material_field import MaterialField

FORMAT = "gdgen-fit"
FORMAT_VERSION = 1

#: FitConfig fields stored under an earlier name in model files: {stored name: field}
_CONFIG_RENAMES = {"n_global_anchors": "n_global_keys"}


def _plain(v):
    """JSON-like copy (numpy -> lists/floats) for info/losses/config."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer, np.bool_)):
        return v.item()
    return v


def save_model(path, result, scene=None) -> None:
    """Write ``result`` (a :class:`~gdgen.fit.train.FitResult`) to ``path`` atomically.
    ``scene`` (optional) supplies the fingerprint/name/source if the result lacks them."""
    from gdcore.io import atomic_path

    d = {
        "format": FORMAT, "version": FORMAT_VERSION,
        "field": {"arch": dict(result.field.arch), "state": {k: v.detach().clone() for k, v in result.field.state_dict().items()}},
        "material": None if result.material is None else {
            "arch": dict(result.material.arch),
            "state": {k: v.detach().clone() for k, v in result.material.state_dict().items()},
            "dtype": str(next(result.material.parameters()).dtype).replace("torch.", ""),
        },
        "field_dtype": str(next(result.field.parameters()).dtype).replace("torch.", ""),
        "J": int(result.field.n_handles),
        "E": torch.as_tensor(np.asarray(result.E, np.float64)),
        "nu": float(result.nu),
        "axes": torch.as_tensor(np.asarray(result.axes, np.float64)),
        "config": _plain(result.config.to_dict()),
        "handles": [torch.as_tensor(np.asarray(h, np.float64)) for h in result.handles],
        "losses": {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in result.losses.items()},
        "info": _plain(result.info),
        "kinematic_fit": _plain(result.kinematic_fit),
        "rest_points": torch.as_tensor(np.asarray(result.rest_points, np.float64)),
        "volume": torch.as_tensor(np.asarray(result.volume, np.float64)),
        "mass": torch.as_tensor(np.asarray(result.mass, np.float64)),
        "fingerprint": result.fingerprint or (scene.fingerprint() if scene is not None else ""),
        "scene_name": result.scene_name or (scene.name if scene is not None else ""),
        "scene_source": result.scene_source or (getattr(scene, "source", "") if scene is not None else ""),
        "joint_anchors": None if result.joint_anchors is None else {
            k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in result.joint_anchors.items()},
    }
    tmp, commit = atomic_path(path)
    try:
        torch.save(d, tmp)
        commit()
    except BaseException:
        import os

        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def load_model(path, scene=None):
    """Read a model written by :func:`save_model` -> FitResult. With ``scene``, refuse
    (ValueError) a model fitted to a scene with another fingerprint."""
    from gdgen.fit.train import FitResult

    import os

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such model file")
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated / corrupt / not a torch file: torch raises many types
        msg = " ".join(str(e).split())[:120]
        raise ValueError(f"{path}: not a readable gdgen model file ({type(e).__name__}: {msg})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ValueError(f"{path}: not a gdgen fit model (format key {d.get('format') if isinstance(d, dict) else type(d)})")
    if int(d["version"]) > FORMAT_VERSION:
        raise ValueError(f"{path}: model format version {d['version']} is newer than this code ({FORMAT_VERSION})")
    if scene is not None and d["fingerprint"] and d["fingerprint"] != scene.fingerprint():
        raise ValueError(
            f"{path}: model was fitted to scene '{d['scene_name']}' (fingerprint {d['fingerprint']}), "
            f"not to scene '{scene.name}' (fingerprint {scene.fingerprint()}); refit it for this scene")
    cfg_d = dict(d["config"])
    for old, new in _CONFIG_RENAMES.items():
        if old in cfg_d and new not in cfg_d:
            cfg_d[new] = cfg_d.pop(old)
    cfg_d["axes"] = tuple(tuple(r) for r in cfg_d["axes"])
    cfg = FitConfig(**cfg_d)
    fa = d["field"]["arch"]
    field = EigenmodeField(fa["n_handles"], fa["layers"], fa["width"]).to(getattr(torch, d["field_dtype"]))
    st = d["field"]["state"]
    if "dir_points" in st:  # Dirichlet gate buffers (models of scenes with fixed points)
        field.set_dirichlet(st["dir_points"].numpy(), st["dir_free"].numpy() < 0.5,
                            float(st["dir_ramp"]) if "dir_ramp" in st else 0.0)
    field.load_state_dict(st)
    material = None
    if d["material"] is not None:
        ma = d["material"]["arch"]
        material = MaterialField(ma["n_handles"], ma["inputs"], ma["d"], ma["layers"], ma["isotropic"])
        material = material.to(getattr(torch, d["material"]["dtype"]))
        material.load_state_dict(d["material"]["state"])
    return FitResult(
        config=cfg, field=field, material=material, E=d["E"].numpy(), nu=float(d["nu"]),
        axes=d["axes"].numpy(), handles=[h.numpy() for h in d["handles"]],
        losses={k: v.tolist() for k, v in d["losses"].items()}, info=d["info"],
        kinematic_fit=d["kinematic_fit"], rest_points=d["rest_points"].numpy(),
        volume=d["volume"].numpy(), mass=d["mass"].numpy(), fingerprint=d["fingerprint"],
        scene_name=d["scene_name"], scene_source=d["scene_source"],
        joint_anchors=None if d.get("joint_anchors") is None else {k: v.numpy() for k, v in d["joint_anchors"].items()},
    )
