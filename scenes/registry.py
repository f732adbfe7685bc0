"""Built-in scenes as data: one :class:`SceneSpec` per scene, one generic generator.

Reference motion comes from MuJoCo (see :mod:`scenes.generate`), generated on demand and
cached under ``$GDGEN_CACHE`` (default ``~/.cache/gdgen/scenes/``) in files named
``<name>-<hash>.h5`` where the hash covers the spec, the generator version and the MuJoCo
version; a Gaussian-splat scene also gets ``<name>-<hash>.ply`` (INRIA 3DGS layout) next to it.

>>> from scenes.resolve import load_scene
>>> scene = load_scene("cabinet")          # generated the first time (seconds), then instant

This module knows the built-in scenes and their cache files; turning any scene argument (a
name, an observation file, a geometry file) into a Scene is :func:`scenes.resolve.load_scene`.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scenes.gaussians import write_gs_ply
from scenes.generate import GENERATOR_VERSION, generate
from scenes.observation import write_observation

G = (0.0, 0.0, -9.81)


@dataclass(frozen=True)
class SceneSpec:
    """Everything that determines one built-in scene (changing any field changes its hash).

    kind: builder in :data:`scenes.generate.builders.BUILDERS`; params: that builder's
    parameters (SI units). n_points sample points; dt (s) between recorded frames; frame
    counts per segment; gravity (3,) m/s^2 of the observed run; novel_gravity / novel_force
    (3,) N total over the builder's novel force mask; seed drives all sampling.
    """

    name: str
    kind: str
    representation: str
    description: str
    params: dict = field(default_factory=dict)
    n_points: int = 1000
    seed: int = 0
    dt: float = 1.0 / 30.0
    n_observed: int = 30
    n_future: int = 20
    n_novel: int = 30
    gravity: tuple = G
    novel_gravity: tuple = G
    novel_force: tuple | None = None
    novel_desc: str = ""

    def digest(self) -> str:
        """Hash of the spec + generator version + MuJoCo version (the cache key)."""
        import mujoco

        blob = json.dumps(dataclasses.asdict(self), sort_keys=True, default=list)
        blob += f"|gen{GENERATOR_VERSION}|mujoco{mujoco.__version__}"
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


# Euler: MuJoCo 4 integrates flex elasticity explicitly; 1/960 s steps are stable for these
# lattices (the "discrete" integrator is ~4x slower here)
_SOFT = dict(substeps=32, pitch=0.04, radius=0.004, friction=0.8, density=300.0, drop=0.12,
             young=1.5e4, poisson=0.3, damping=0.001, solref="0.004 1", up="y", integrator="Euler")
_ARM = dict(substeps=32, width=0.07, base_height=0.12, links=[0.22, 0.30, 0.26, 0.12],
            axes=[[0, 0, 1], [0, 1, 0], [0, 1, 0], [1, 0, 0]],
            directions=[[0, 0, 1], [1, 0, 0], [1, 0, 0.35], [1, 0, 0]], damping=2.5, density=600.0)
_CAB = dict(substeps=32, width=0.40, depth=0.30, height=0.60, thickness=0.02, handle=[0.03, 0.03, 0.12],
            tilt=0.30, lift=0.0, damping=0.15, density=600.0)
_CUBE = dict(substeps=32, edge=0.2, density=500.0, damping=0.02)
_G_TILT = (9.81 * np.sin(np.pi / 6), 0.0, -9.81 * np.cos(np.pi / 6))  # 30 deg off vertical, toward +x

SCENES: dict[str, SceneSpec] = {s.name: s for s in [
    SceneSpec("duck", "soft", "gaussians",
              "pybullet_data duck as 3D Gaussian splats; soft elastic (MuJoCo flex: 6 tetrahedra per lattice "
              "cube, splat centres bound to the lattice by trilinear interpolation), dropped 12 cm onto a floor",
              dict(_SOFT, mesh="duck.obj", size=0.30, colour=(0.95, 0.8, 0.15)), n_points=1200, seed=1,
              novel_force=(3.0, 0.0, 0.0), novel_desc="3 N push along +x on the top 30% of the duck, under gravity"),
    SceneSpec("torus", "soft", "gaussians",
              "pybullet_data torus as 3D Gaussian splats lying flat; soft elastic MuJoCo flex (lattice "
              "embedding), dropped 12 cm onto a floor",
              dict(_SOFT, mesh="torus/torus_textured.obj", size=0.30, young=1e4, colour=(0.3, 0.55, 0.9),
                   surface_frac=0.6),
              n_points=1200, seed=2, novel_gravity=(4.0, 0.0, -9.81),
              novel_desc="gravity tilted: 4 m/s^2 along +x added"),
    SceneSpec("rope", "rope", "points",
              "rope of 16 cylinder segments on ball joints (MuJoCo capsule-chain style), first segment welded "
              "(fixed end); released straight 0.8 rad below the horizontal, it swings under gravity",
              dict(substeps=64, segments=16, length=0.64, radius=0.015, height=0.8, angle=0.8, damping=1e-2,
                   stiffness=3e-3, armature=1e-5, density=500.0),
              n_points=1000, seed=3, novel_force=(0.0, 0.3, 0.0),
              novel_desc="0.3 N side force (+y) on the free tip segment, under gravity"),
    SceneSpec("robot_arm", "robot_arm", "mesh",
              "4-link arm (yaw, pitch, pitch, roll hinges; fixed base) released from a stretched pose; it "
              "swings and droops under gravity (joint damping)",
              dict(_ARM, mesh=True), n_points=1000, seed=4, novel_force=(0.0, 4.0, 0.0),
              novel_desc="4 N side force (+y) on the end link, under gravity"),
    SceneSpec("robot_arm_pc", "robot_arm", "points",
              "point-cloud variant of robot_arm (same points and motion)",
              dict(_ARM), n_points=1000, seed=4, novel_force=(0.0, 4.0, 0.0),
              novel_desc="4 N side force (+y) on the end link, under gravity"),
    SceneSpec("cabinet", "cabinet", "mesh",
              "cabinet leaning back 0.3 rad, fixed; its closed door on a hinge along the left edge swings open "
              "under gravity",
              dict(_CAB, mesh=True), n_points=1000, seed=5, novel_force=(0.0, -8.0, 0.0),
              novel_desc="8 N pull (-y, outward) on the door handle, under gravity"),
    SceneSpec("cabinet_pc", "cabinet", "points",
              "point-cloud variant of cabinet (same points and motion)",
              dict(_CAB), n_points=1000, seed=5, novel_force=(0.0, -8.0, 0.0),
              novel_desc="8 N pull (-y, outward) on the door handle, under gravity"),
    SceneSpec("cabinet_2000", "cabinet", "mesh",
              "cabinet at the size of the end-to-end speed and memory targets: 2000 sample points, "
              "50 observed + 30 future + 50 novel frames (not a table column)",
              dict(_CAB, mesh=True), n_points=2000, seed=5, n_observed=50, n_future=30, n_novel=50,
              novel_force=(0.0, -8.0, 0.0), novel_desc="8 N pull (-y, outward) on the door handle, under gravity"),
    SceneSpec("multi_object", "multi_object", "points",
              "five separate rigid bodies (box, sphere, cylinder, capsule, plank) released above a floor; "
              "they fall, collide and settle",
              dict(substeps=32, density=500.0, friction=0.8, force_body=0, objects=[
                  dict(type="box", size=[0.05, 0.04, 0.03], pos=[-0.16, 0.0, 0.12], euler=[0.3, 0.2, 0.0]),
                  dict(type="sphere", size=[0.045], pos=[0.0, 0.0, 0.10], euler=[0.0, 0.0, 0.0]),
                  dict(type="cylinder", size=[0.04, 0.03], pos=[0.15, 0.02, 0.15], euler=[0.2, 0.0, 0.0]),
                  dict(type="capsule", size=[0.025, 0.05], pos=[-0.05, 0.14, 0.22], euler=[1.57, 0.0, 0.3]),
                  dict(type="box", size=[0.07, 0.025, 0.012], pos=[0.06, -0.14, 0.18], euler=[0.0, 0.4, 0.2]),
              ]),
              n_points=1000, seed=6, novel_gravity=(2.0, 0.0, -9.81), novel_force=(0.0, 1.0, 0.0),
              novel_desc="gravity with 2 m/s^2 along +x, and a 1 N push (+y) on the box"),
    SceneSpec("two_cube_articulated", "two_cube", "points",
              "two 0.2 m cubes touching at a corner (origin); bottom fixed, top on a hinge about the vertical "
              "axis through the corner; gravity tilted 30 deg toward +x turns the top cube about z",
              dict(_CUBE, mode="articulated"), n_points=1000, seed=7, gravity=_G_TILT, dt=1.0 / 120.0,
              novel_gravity=(0.0, -9.81, 0.0), novel_desc="gravity along -y (horizontal)"),
    SceneSpec("two_cube_discontinuum", "two_cube", "points",
              "two 0.2 m cubes touching at a corner; bottom fixed, top a separate free body that translates "
              "away under gravity tilted 30 deg toward +x",
              dict(_CUBE, mode="discontinuum"), n_points=1000, seed=7, gravity=_G_TILT, dt=1.0 / 120.0,
              novel_gravity=(0.0, -9.81, 0.0), novel_desc="gravity along -y (horizontal)"),
    SceneSpec("two_cube_soft", "two_cube", "points",
              "two 0.2 m cubes touching at a corner, no observation; novel reference: one soft MuJoCo flex "
              "(lattice, 6 tetrahedra per cube cell) with the bottom cube pinned, under horizontal gravity",
              dict(_CUBE, mode="soft", cells=3, young=5e4, poisson=0.3, damping=0.002), n_points=1000, seed=7, dt=1.0 / 120.0,
              n_observed=0, n_future=0, novel_gravity=(0.0, -9.81, 0.0), novel_desc="gravity along -y (horizontal)"),
]}

#: the paper's eight table columns, in order
TABLE_SCENES = ["duck", "torus", "rope", "robot_arm", "robot_arm_pc", "cabinet", "cabinet_pc", "multi_object"]


def scene_names() -> list[str]:
    return list(SCENES)


def cache_dir() -> Path:
    return Path(os.environ.get("GDGEN_CACHE") or Path.home() / ".cache" / "gdgen" / "scenes")


def cache_path(name: str) -> Path:
    """Cache file of a registry scene (the .h5; a GS scene's .ply has the same stem)."""
    spec = SCENES[name]
    return cache_dir() / f"{name}-{spec.digest()}.h5"


def build_scene(name: str, *, progress: bool = False, path: str | os.PathLike | None = None) -> Path:
    """Generate registry scene ``name`` and write it (atomically) to ``path`` (default: its
    cache path); returns the .h5 path."""
    spec = SCENES[name]
    out = Path(path) if path is not None else cache_path(name)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=spec.n_observed + spec.n_future + spec.n_novel, desc=name, unit="frame", leave=False)
    try:
        scene = generate(spec, progress=bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    if scene.gaussians is not None:
        ply = out.with_suffix(".ply")
        write_gs_ply(ply, scene.gaussians)  # atomic (scenes.gaussians writes via atomic_path)
        scene.attrs["gs_ply"] = ply.name
    write_observation(out, scene)
    return out


def scene_file(name: str, *, regenerate: bool = False) -> Path:
    """The cached .h5 of registry scene ``name``, generated first when it is missing (or a GS
    scene's .ply is) or ``regenerate`` is set."""
    if name not in SCENES:
        raise KeyError(f"{name}: not a built-in scene (choose from {', '.join(SCENES)})")
    path = cache_path(name)
    if regenerate or not path.exists() or (SCENES[name].representation == "gaussians"
                                           and not path.with_suffix(".ply").exists()):
        build_scene(name, path=path)
    return path
