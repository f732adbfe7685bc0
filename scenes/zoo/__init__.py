"""The scene zoo: procedurally generated scenes, a few seeds per family, that no method was
tuned on.

Every family is a row of :data:`scenes.zoo.families.FAMILIES` (builder, parameter ranges,
count, representations, novel influences); a seed draws that row's parameters, the MuJoCo
families run through the project's generic runner (:func:`scenes.generate.generate`, with
the builders of :mod:`scenes.zoo.builders`) and the pile family through PyBullet
(:mod:`scenes.zoo.bullet`). Each scene has ``observed`` (from rest), ``future`` (continued)
and ``novel`` (from rest under a new influence) segments in the observation format.

Novel influences: a force along or against the initial observed motion of one part
(|F| = a sampled fraction of that part's weight; the direction is the mean displacement of
the part's points over the first frames of the observed run), a horizontal push for scenes
that start at rest, or tilted gravity.

Scenes are cached under ``<cache root>/zoo/`` (the registry's root, ``$GDGEN_CACHE`` or
``~/.cache/gdgen/scenes``) as ``<family>-s<seed>-<hash>.h5`` (+ ``.ply`` for splats); the
hash covers the drawn parameters, the zoo and generator versions and the simulator
versions.

>>> from scenes.zoo import zoo_scenes, load_zoo_scene
>>> [s.name for s in zoo_scenes()][:1]
['zoo/door-hinge-z-limit-s0']
>>> scene = load_zoo_scene("zoo/door-hinge-z-limit-s0")      # generated once, then cached
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenes.errors import SceneError
from scenes.zoo.families import DEFAULT_SIZES, FAMILIES, FAMILY, G, sample

#: bump when a zoo generator's output changes: it is part of every cache file name
ZOO_VERSION = "1"
PREFIX = "zoo/"


@dataclass(frozen=True)
class ZooSpec:
    """One zoo scene: ``name`` ``zoo/<family>-s<seed>``, its family, seed and representation
    ('points', 'mesh' or 'gaussians')."""

    name: str
    family: str
    seed: int
    representation: str


def zoo_scenes() -> list[ZooSpec]:
    """Every zoo scene, in family-table order then seed order (deterministic)."""
    return [ZooSpec(f"{PREFIX}{f.name}-s{s}", f.name, s, f.representations[s % len(f.representations)])
            for f in FAMILIES for s in range(f.count)]


def _find(name: str) -> ZooSpec:
    for z in zoo_scenes():
        if z.name == name:
            return z
    raise SceneError(name, "<scene>", "a zoo scene name (python scripts/make_scenes.py --zoo --list)", "unknown name")


# ----------------------------------------------------------------------------- plans
@dataclass(frozen=True)
class ZooPlan:
    """Everything drawn for one zoo scene: the scene spec (novel force still open for the
    force influences), the novel influence kind, the force as a fraction of the part's
    weight and the push direction."""

    zoo: ZooSpec
    spec: object                 # scenes.registry.SceneSpec
    novel: str
    force_factor: float
    push_dir: tuple

    def digest(self) -> str:
        """Cache key: the spec's digest (parameters, generator and MuJoCo versions), the novel
        plan, the zoo version and, for PyBullet scenes, PyBullet's API level."""
        blob = self.spec.digest() + json.dumps([self.novel, self.force_factor, list(self.push_dir)])
        blob += f"|zoo{ZOO_VERSION}"
        if FAMILY[self.zoo.family].engine == "pybullet":
            import pybullet

            blob += f"|bullet{pybullet.getAPIVersion()}"
        return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _tilted(angle: float, azimuth: float) -> tuple:
    """Gravity of magnitude g tilted ``angle`` rad from -z toward the azimuth (rad)."""
    return (G * np.sin(angle) * np.cos(azimuth), G * np.sin(angle) * np.sin(azimuth), -G * np.cos(angle))


def plan_scene(z: ZooSpec) -> ZooPlan:
    """Draw the parameters of zoo scene ``z`` (a pure function of its family row and seed)."""
    from scenes.registry import SceneSpec

    fam = FAMILY[z.family]
    rng = np.random.default_rng([zlib.crc32(fam.name.encode()), z.seed])
    v = sample(fam.ranges, rng, z.seed)
    sizes = sample(dict(DEFAULT_SIZES, **fam.sizes), rng)
    params = fam.compose(v, rng)
    params["substeps"] = int(params.pop("substeps", fam.substeps))
    if z.representation == "mesh":
        params["mesh"] = True
    gravity = (0.0, 0.0, -G)
    if "gravity_tilt" in v:
        gravity = _tilted(v["gravity_tilt"], rng.uniform(0, 2 * np.pi))
    kind = fam.novel[z.seed % len(fam.novel)]
    az = float(rng.uniform(0, 2 * np.pi))
    novel_gravity = _tilted(v["tilt_gravity"], az) if kind == "tilt" else gravity
    desc = f"gravity tilted {np.degrees(v['tilt_gravity']):.0f} deg off vertical" if kind == "tilt" else ""
    spec = SceneSpec(name=z.name, kind=fam.builder, representation=z.representation, description=fam.description,
                     params=params, n_points=sizes["n_points"], seed=int(zlib.crc32(z.name.encode()) % 2**31),
                     dt=fam.dt, n_observed=sizes["n_observed"], n_future=sizes["n_future"], n_novel=sizes["n_novel"],
                     gravity=tuple(float(x) for x in gravity), novel_gravity=tuple(float(x) for x in novel_gravity),
                     novel_desc=desc)
    return ZooPlan(z, spec, kind, float(v["force_factor"]), (float(np.cos(az)), float(np.sin(az)), 0.0))


def zoo_builders() -> dict:
    """The builders a zoo scene spec's ``kind`` names (the zoo's plus the registry's rope)."""
    from scenes.generate.builders import rope
    from scenes.zoo.builders import BUILDERS

    return dict(BUILDERS, rope=rope)


def _force(plan: ZooPlan, displacement: np.ndarray, part_mass: float) -> tuple[np.ndarray, str]:
    """The novel force (3,) N and its description from the part's initial displacement (3,) m."""
    if plan.novel == "push":
        u, how = np.asarray(plan.push_dir), "horizontal push"
    else:
        n = float(np.linalg.norm(displacement))
        if n == 0.0:
            raise ValueError(f"{plan.zoo.name}: the novel part does not move, no 'along'/'against' direction")
        u = displacement / n * (1.0 if plan.novel == "along" else -1.0)
        how = f"force {plan.novel} the part's initial motion"
    f = plan.force_factor * part_mass * G * u
    return f, f"{np.linalg.norm(f):.3g} N {how} (direction {np.round(u, 3).tolist()}) on one part, under gravity"


def _probe_frames(spec) -> int:
    return max(2, min(6, spec.n_observed - 1))


def _mujoco_force(plan: ZooPlan):
    """Simulate the first frames of the observed run to get the novel part's initial motion."""
    import mujoco

    from scenes.generate import _point_masses
    from scenes.generate.mjrun import run_segment

    spec = plan.spec
    params = dict(spec.params)
    substeps = int(params.pop("substeps"))
    params["timestep"] = spec.dt / substeps
    build = zoo_builders()[spec.kind](params, spec.n_points, np.random.default_rng(spec.seed), np.asarray(spec.gravity))
    mask = np.asarray(build.novel_mask, bool)
    model = mujoco.MjModel.from_xml_string(build.xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rest = np.asarray(build.rest_points, np.float32).astype(np.float64)
    disp = np.zeros(3)
    b = build.attachment.resolve(model, data, rest)
    if plan.novel != "push":
        out = run_segment(model, data, [b], _probe_frames(spec), substeps, gravity=spec.gravity)[0]
        disp = out[-1, mask].mean(0) - out[0, mask].mean(0)
    masses = _point_masses(model, build)
    part_mass = float(masses[np.isin(build.part, np.unique(build.part[mask]))].sum())
    return _force(plan, disp, part_mass)


def _pile_scene(plan: ZooPlan, progress=None):
    """Generate a PyBullet pile scene (the analogue of :func:`scenes.generate.generate`)."""
    from scenes.generate import make_gaussians
    from scenes.scene import Floor, Segment, make_scene
    from scenes.zoo.bullet import pile_build, run_pile

    spec = plan.spec
    params = dict(spec.params)
    substeps = int(params.pop("substeps"))
    build, bodies, meshes = pile_build(params, spec.n_points, np.random.default_rng(spec.seed))
    build.rest_points = np.asarray(build.rest_points, np.float32).astype(np.float64)  # files store float32
    rest = build.rest_points
    top = int(np.argmax([b.pos[2] for b in bodies]))
    mask = build.part == top
    n_run = spec.n_observed + spec.n_future
    pts, masses = run_pile(params, bodies, meshes, build, n_run, substeps, spec.dt, spec.gravity, progress=progress)
    part_mass = float(masses[top])
    disp = pts[_probe_frames(spec) - 1, mask].mean(0) - rest[mask].mean(0)
    force, desc = (None, spec.novel_desc) if plan.novel == "tilt" else _force(plan, disp, part_mass)
    nov, _ = run_pile(params, bodies, meshes, build, spec.n_novel, substeps, spec.dt, spec.novel_gravity,
                      force=force, mask=mask if force is not None else None, progress=progress)
    t = spec.dt * np.arange(n_run)
    g = np.asarray(spec.gravity, float)
    counts = np.bincount(build.part, minlength=len(bodies))
    mu = float(params["friction"])
    scene = make_scene(
        spec.name, spec.representation, rest, mass=masses[build.part] / counts[build.part], volume=build.volume,
        fixed=np.zeros(len(rest), bool), gravity=g, dt=spec.dt, floor=Floor(z=0.0, friction=mu),
        observed=Segment(time=t[:spec.n_observed], gravity=g, points=pts[:spec.n_observed],
                         description="released from rest"),
        future=Segment(time=t[spec.n_observed:], gravity=g, points=pts[spec.n_observed:],
                       description="observed run continued"),
        novel=Segment(time=spec.dt * np.arange(spec.n_novel), gravity=np.asarray(spec.novel_gravity, float), points=nov,
                      force=force, force_mask=mask if force is not None else None, description=desc),
        normals=build.normals, part=build.part, kind=spec.kind, description=spec.description,
        attrs={"generator": "scenes.zoo PyBullet pile", "contact_time": spec.dt / substeps, "seed": int(spec.seed),
               "gt_shapes": " ".join(b.shape for b in bodies)},
    )
    if spec.representation == "gaussians":
        scene.gaussians = make_gaussians(rest, (0.6, 0.6, 0.6), np.random.default_rng([spec.seed, 1]))
    return scene


def generate_zoo_scene(z: ZooSpec | str, progress=None, *, max_frames: int | None = None):
    """Generate zoo scene ``z`` (a spec or name) without touching the cache; ``progress`` is
    called once per recorded frame. Deterministic: the same spec gives identical arrays.

    ``max_frames`` (>= 8) caps every segment's frame count (a quick preview: its observed and
    novel frames equal the full scene's first frames; its future continues the shorter run).
    """
    from scenes.generate import generate

    z = _find(z) if isinstance(z, str) else z
    plan = plan_scene(z)
    if max_frames is not None:
        if max_frames < 8:
            raise ValueError(f"max_frames must be >= 8 (the novel force probes the first frames), got {max_frames}")
        sp = plan.spec
        plan = dataclasses.replace(plan, spec=dataclasses.replace(
            sp, n_observed=min(sp.n_observed, max_frames), n_future=min(sp.n_future, max_frames),
            n_novel=min(sp.n_novel, max_frames)))
    fam = FAMILY[z.family]
    if fam.engine == "pybullet":
        scene = _pile_scene(plan, progress)
    else:
        spec = plan.spec
        if plan.novel != "tilt":
            force, desc = _mujoco_force(plan)
            spec = dataclasses.replace(spec, novel_force=tuple(float(x) for x in force), novel_desc=desc)
        scene = generate(spec, progress=progress, builders=zoo_builders())
    scene.kind = fam.name
    scene.attrs.update({"zoo_family": fam.name, "zoo_seed": int(z.seed), "zoo_novel": plan.novel,
                        "zoo_static": bool(fam.static), "zoo_settles": bool(fam.settles), "zoo_version": ZOO_VERSION})
    return scene


# ----------------------------------------------------------------------------- cache
def zoo_cache_dir() -> Path:
    from scenes.registry import cache_dir

    return cache_dir() / "zoo"


def zoo_cache_path(z: ZooSpec | str) -> Path:
    """Cache file (.h5) of zoo scene ``z``; a splat scene's .ply has the same stem."""
    z = _find(z) if isinstance(z, str) else z
    return zoo_cache_dir() / f"{z.name[len(PREFIX):]}-{plan_scene(z).digest()}.h5"


def build_zoo_scene(z: ZooSpec | str, *, progress=None, path: str | os.PathLike | None = None) -> Path:
    """Generate zoo scene ``z`` and write it atomically to ``path`` (default: its cache path)."""
    from scenes.observation import write_observation

    z = _find(z) if isinstance(z, str) else z
    out = Path(path) if path is not None else zoo_cache_path(z)
    scene = generate_zoo_scene(z, progress=progress)
    if scene.gaussians is not None:
        from scenes.gaussians import write_gs_ply

        ply = out.with_suffix(".ply")
        write_gs_ply(ply, scene.gaussians)  # atomic
        scene.attrs["gs_ply"] = ply.name
    write_observation(out, scene)  # atomic (gdcore.io.atomic_path)
    return out


def is_cached(z: ZooSpec | str) -> bool:
    z = _find(z) if isinstance(z, str) else z
    p = zoo_cache_path(z)
    return p.exists() and (z.representation != "gaussians" or p.with_suffix(".ply").exists())


def load_zoo_scene(name: str, force: bool = False):
    """Zoo scene ``name`` (``zoo/<family>-s<seed>``): generated on first use (or when
    ``force``), then read from the cache. Splat scenes come with ``scene.gaussians``."""
    from scenes.observation import read_observation

    z = _find(name)
    path = zoo_cache_path(z)
    if force or not is_cached(z):
        build_zoo_scene(z, path=path)
    scene = read_observation(path)
    if z.representation == "gaussians":
        from scenes.gaussians import attach_splats

        attach_splats(scene, path.with_suffix(".ply"))
    return scene
