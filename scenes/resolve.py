"""The one scene resolver: any scene argument of the project -> :class:`scenes.scene.Scene`.

Every entry point (``gdgen fit`` / ``simulate`` / ``validate``, ``scripts/compare.py``, the
scripts) turns its scene argument into a Scene here:

=========================  ==============================================================
a built-in name            :mod:`scenes.registry` (generated on first use, then cached)
a zoo name ``zoo/...``     :mod:`scenes.zoo` (``make_scenes.py --zoo --list``; generated on first use)
``.h5`` / ``.hdf5``        observation file, :func:`scenes.observation.read_observation`
any other existing file    geometry file, :func:`scenes.loaders.load_geometry`
=========================  ==============================================================

An observation file whose ``gs_ply`` attribute names a 3DGS PLY (a built-in splat scene's
cache file, or one written the same way) gets ``scene.gaussians`` from that PLY. Every failure
is one line naming the file (or argument), the field and what was expected
(:class:`scenes.errors.SceneError`).
"""
from __future__ import annotations

import os
from pathlib import Path

from scenes import registry, zoo
from scenes.errors import SceneError
from scenes.gaussians import attach_splats
from scenes.loaders import OBS_EXTS, load_geometry
from scenes.observation import read_observation
from scenes.scene import Scene


def load_scene(spec: str | os.PathLike, *, regenerate: bool = False, **geometry) -> Scene:
    """A registry name, an observation ``.h5/.hdf5`` path or a geometry file path -> Scene.

    regenerate: rebuild a registry scene's cache file. ``geometry``: keyword arguments of
    :func:`scenes.loaders.load_geometry` (n_samples, seed, density, min_opacity, ...), used
    for geometry files only.
    """
    key = str(spec)
    if key in registry.SCENES and not os.path.exists(key):
        return _read_observation_file(str(registry.scene_file(key, regenerate=regenerate)))
    if key.startswith(zoo.PREFIX) and not os.path.exists(key):
        return zoo.load_zoo_scene(key, force=regenerate)
    if Path(key).suffix.lower() in OBS_EXTS:
        return _read_observation_file(key)
    if not os.path.exists(key):
        raise SceneError(key, "<scene>", f"a built-in scene name ({', '.join(registry.SCENES)}), a zoo scene name "
                         f"({zoo.PREFIX}..., see make_scenes.py --zoo --list), an observation .h5 file or a geometry file", "neither an existing file nor a built-in name")
    return load_geometry(key, **geometry)


def _read_observation_file(path: str) -> Scene:
    try:
        scene = read_observation(path)
    except SceneError:
        raise
    except (ValueError, TypeError, KeyError, OSError, IndexError) as e:
        # the input boundary: a malformed file the reader did not anticipate (e.g. a string where
        # a number belongs) still gets a one-line answer naming the file
        raise SceneError(path, "<file>", "a valid observation file (docs/observation_format.md)",
                         f"{type(e).__name__}: {str(e)[:120]}") from e
    return attach_gaussians(scene, path)


def attach_gaussians(scene: Scene, h5_path: str) -> Scene:
    """Set ``scene.gaussians`` from the 3DGS PLY named by the scene's ``gs_ply`` attribute (a path
    relative to the .h5's folder, or absolute); the splat centres must equal the rest points."""
    ply = scene.attrs.get("gs_ply")
    if scene.representation != "gaussians" or ply is None:
        return scene
    ply = str(ply.decode() if isinstance(ply, bytes) else ply)
    ply_path = ply if os.path.isabs(ply) else os.path.join(os.path.dirname(os.path.abspath(h5_path)), ply)
    attach_splats(scene, ply_path)
    return scene
