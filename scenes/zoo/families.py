"""The zoo's families as data: one :class:`Family` row per family (builder, engine, parameter
ranges, count, representations, novel influences), and the seeded sampler that turns a row
and a seed into builder parameters.

A range is ``("u", lo, hi)`` (uniform), ``("log", lo, hi)`` (log-uniform), ``("int", lo, hi)``
(inclusive), ``("choice", values)`` (random) or ``("cycle", values)`` (values[seed % len]: every
value appears across the family's seeds); a row's ``compose`` turns the sampled values into the
builder's parameters (derived quantities such as link directions, spring stiffness or the
explicit-integration substeps of a flex). Units SI, angles in radians.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

G = 9.81
#: frame-count and sample-count ranges every family uses unless it overrides them
DEFAULT_SIZES = {"n_points": ("int", 600, 1500), "n_observed": ("int", 30, 60), "n_future": ("int", 20, 30),
                 "n_novel": ("int", 30, 50)}


@dataclass(frozen=True)
class Family:
    """One zoo family.

    builder: key of :data:`scenes.zoo.builders.BUILDERS` (engine 'mujoco'), ``'rope'`` for
    :func:`scenes.generate.builders.rope`, or ``'pile'`` (engine 'pybullet').
    ranges: sampled parameters; compose(values, rng) -> builder params. representations and
    novel kinds are cycled by seed: 'along' / 'against' (a force along / against the initial
    observed motion of the novel part, |F| = ``force_factor`` x the part's weight), 'push'
    (a horizontal force in a random direction, for scenes at rest) and 'tilt' (gravity tilted
    by ``tilt`` rad toward a random azimuth, no force). A part released at one end of its
    joint range (the limited doors and drawer) gets 'along' only (``LIMITED_NOVEL``): 'against'
    and most tilts only press it into that stop (measured: zoo/door-hinge-z-limit-s1 'against'
    and 'tilt' moved it 1e-4 x its size), and it reaches the other stop sooner. static: the observed run starts at
    equilibrium (no motion expected); settles: it ends at rest within the observed window.
    """

    name: str
    builder: str
    count: int
    ranges: dict
    compose: Callable
    representations: tuple = ("points",)
    novel: tuple = ("along", "against", "tilt")
    engine: str = "mujoco"
    substeps: int = 32
    dt: float = 1.0 / 30.0
    sizes: dict = field(default_factory=dict)
    static: bool = False
    settles: bool = False
    description: str = ""


def sample(ranges: dict, rng: np.random.Generator, seed: int = 0) -> dict:
    """Draw every entry of ``ranges`` (in sorted key order, so the draw is reproducible)."""
    out = {}
    for k in sorted(ranges):
        r = ranges[k]
        if r[0] == "u":
            out[k] = float(rng.uniform(r[1], r[2]))
        elif r[0] == "log":
            out[k] = float(np.exp(rng.uniform(np.log(r[1]), np.log(r[2]))))
        elif r[0] == "int":
            out[k] = int(rng.integers(r[1], r[2] + 1))
        elif r[0] == "choice":
            out[k] = r[1][int(rng.integers(len(r[1])))]
        elif r[0] == "cycle":
            out[k] = r[1][seed % len(r[1])]
        else:
            raise ValueError(f"unknown range kind {r[0]!r} for {k!r}")
    return out


# ----------------------------------------------------------------------------- composers
def _door(axis: str, limited: bool):
    def compose(v, rng):
        p = dict(axis=axis, width=v["width"], height=v["height"], thickness=v["thickness"], density=v["density"],
                 damping=v["damping"], tilt=v.get("tilt", 0.0))
        if axis == "x":
            p.update(mount=v["width"] + 0.2, limit=v["raise"] if limited else None, **{"raise": v["raise"]})
        else:
            p.update(mount=0.2, limit=v["limit"] if limited else None)
        return p
    return compose


def _drawer(v, rng):
    return dict(mode="drawer", width=v["width"], depth=v["depth"], height=v["height"], thickness=v["thickness"],
                tilt=v["tilt"], travel=v["travel"] * v["depth"], damping=v["damping"], density=v["density"], mount=0.2)


def _spring(v, rng):
    return dict(mode="spring", rail=v["rail"], block=v["block"], incline=v["incline"], omega=v["omega"],
                zeta=v["zeta"], density=v["density"], mount=0.3)


def _dir(elev, yaw):
    return np.array([np.cos(elev) * np.cos(yaw), np.cos(elev) * np.sin(yaw), np.sin(elev)])


def _rotate(v, axis, ang):
    """Rodrigues rotation of v about the unit ``axis`` by ``ang`` rad."""
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(ang) + np.cross(axis, v) * np.sin(ang) + axis * (axis @ v) * (1 - np.cos(ang))


def _hinge_axis(d, rng, skew):
    a = np.cross(d, [0.0, 0.0, 1.0])
    a = a / np.linalg.norm(a) if np.linalg.norm(a) > 1e-6 else np.array([0.0, 1.0, 0.0])
    return _rotate(a, d, rng.uniform(-skew, skew)) if skew else a


def _chain(v, rng):
    n = v["links"]
    w = rng.uniform(0.6, 1.4, n)
    lengths = v["length"] * w / w.sum()
    radii = [v["radius"] * 0.9 ** i for i in range(n)]
    yaw = rng.uniform(-0.6, 0.6)
    dirs, joints = [], []
    limited = rng.random(n) < v["limit_prob"]
    limited[int(rng.integers(n))] = True          # at least one joint limit per chain
    for i in range(n):
        d = _dir(rng.uniform(-0.5, 0.4), yaw + rng.uniform(-0.4, 0.4))
        dirs.append(d.tolist())
        r = float(rng.uniform(0.25, 0.8))
        joints.append({"type": "hinge", "axis": _hinge_axis(d, rng, 0.6).tolist(),
                       "range": (-r, r) if limited[i] else None})
    return dict(anchor=[0.0, 0.0, 1.0], lengths=lengths.tolist(), radii=radii, directions=dirs, joints=joints,
                damping=v["damping"], stiffness=v["stiffness"], density=v["density"])


def _pendulum(v, rng):
    n = v["links"]
    th, ph = v["angle"], rng.uniform(0, 2 * np.pi)
    d = np.array([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), -np.cos(th)])
    dirs, joints = [], []
    for i in range(n):
        if i:
            d = _rotate(d, _hinge_axis(d, rng, np.pi), rng.uniform(-0.5, 0.5))
        dirs.append(d.tolist())
        cone = (0.0, float(rng.uniform(0.5, 1.0))) if rng.random() < v["limit_prob"] else None
        joints.append({"type": "ball", "range": cone})
    return dict(anchor=[0.0, 0.0, 1.0], lengths=[v["length"]] * n, radii=[v["radius"]] * n, directions=dirs,
                joints=joints, damping=v["damping"], stiffness=0.0, density=v["density"], bob=v["bob"])


def _hang(v, rng):
    n = v["links"]
    joints = []
    for i in range(n):
        if i and rng.random() < 0.5:  # the first joint is a ball: any horizontal push moves the chain
            az = rng.uniform(0, 2 * np.pi)
            joints.append({"type": "hinge", "axis": [float(np.cos(az)), float(np.sin(az)), 0.0], "range": None})
        else:
            joints.append({"type": "ball", "range": None})
    return dict(anchor=[0.0, 0.0, 1.0], lengths=[v["length"] / n] * n, radii=[v["radius"]] * n,
                directions=[[0.0, 0.0, -1.0]] * n, joints=joints, damping=v["damping"], stiffness=0.0,
                density=v["density"], bob=v["bob"])


def _settle(v, rng):
    """A 1-2 link hinge chain released from a tilted pose with about critical joint damping
    c = 2 zeta I omega (I the chain's inertia about the anchor, omega = sqrt(g / L))."""
    p = _chain(dict(v, limit_prob=0.0, damping=0.0), rng)
    for j in p["joints"]:
        j["range"] = None
    L = float(np.sum(p["lengths"]))
    m = sum(v["density"] * np.pi * r * r * l for r, l in zip(p["radii"], p["lengths"]))
    inertia, omega = m * L * L / 3.0, np.sqrt(G / L)
    p["damping"] = float(2 * v["zeta"] * inertia * omega)
    return p


def _rope(v, rng):
    return dict(segments=v["segments"], length=v["length"], radius=v["radius"], height=1.0, angle=v["angle"],
                damping=v["damping"], stiffness=v["stiffness"], armature=1e-5, density=v["density"])


def _flex_material(v, rng, size):
    """(young, poisson, density, damping, substeps) for an explicitly integrated flex.

    Stability of MuJoCo's explicit flex elasticity needs a step h <~ 0.2 pitch / c_p
    (measured on these lattices; h = 0.15 pitch / c_p is used) with the P-wave speed
    c_p = sqrt((lambda + 2 mu) / rho). The sampled density is clipped so that the
    body does not collapse under its own weight (strain rho g size / E <= 0.25) and c_p <= 30
    m/s (so at most ~200 substeps per frame), and at most 1500 kg/m^3; Poisson's ratio
    is lowered in steps of 0.05 when these cannot all hold (stiff and nearly incompressible).
    The damping (s, stiffness-proportional) is ``damping_ratio`` x pitch / c_p: explicit
    damping of the stiffest lattice mode stays well below its stability limit.
    """
    E, nu = v["young"], v["poisson"]
    c_max = 30.0
    rho_hi = E / (4.0 * G * size)
    while True:
        modulus = E * (1 - nu) / ((1 + nu) * (1 - 2 * nu))  # lambda + 2 mu (Pa)
        rho_lo = modulus / c_max**2
        if rho_lo <= min(rho_hi, 1500.0) or nu <= 0.0:
            break
        nu = max(0.0, nu - 0.05)
    rho = float(np.clip(v["density"], rho_lo, min(rho_hi, 1500.0)))
    c_p = np.sqrt(modulus / rho)
    pitch = size / 4.0
    substeps = int(np.ceil((1.0 / 30.0) * c_p / (0.15 * pitch)))
    return dict(young=E, poisson=float(nu), density=rho, damping=float(v["damping_ratio"] * pitch / c_p),
                pitch=pitch, substeps=max(16, substeps), radius=0.004)


def _soft(v, rng):
    p = dict(shape=v["shape"], size=v["size"], drop=v["drop"], friction=v["friction"],
             euler=[float(x) for x in rng.uniform(-0.5, 0.5, 3)], colour=tuple(float(x) for x in rng.uniform(0.2, 0.9, 3)))
    p.update(_flex_material(v, rng, v["size"]))
    return p


def _soft_rigid(v, rng):
    p = dict(shape=v["shape"], size=v["size"], drop=v["drop"], friction=v["friction"],
             base=[v["base_x"], v["base_y"], v["base_z"]], base_density=v["base_density"],
             offset=[float(x) for x in rng.uniform(-0.04, 0.04, 2)],
             euler=[float(x) for x in rng.uniform(-0.4, 0.4, 3)], colour=tuple(float(x) for x in rng.uniform(0.2, 0.9, 3)))
    p.update(_flex_material(v, rng, v["size"]))
    return p


_PILE_SHAPES = ("box", "sphere", "cylinder", "capsule", "hull")
_HULL_MESHES = ("duck.obj", "bunny.obj", "torus/torus_textured.obj")


def _bounding_radius(shape: str, size) -> float:
    """Radius (m) of a sphere about the body centre that holds the body (hull: the mesh's
    largest extent is 2 size[0])."""
    if shape == "box":
        return float(np.linalg.norm(size))
    if shape == "cylinder":
        return float(np.hypot(size[0], size[1]))
    if shape == "capsule":
        return float(size[0] + size[1])
    return float(size[0]) * (np.sqrt(3.0) if shape == "hull" else 1.0)


def _pile(v, rng):
    """``bodies`` convex bodies stacked loosely in a column (no initial overlap: bounding
    spheres separated by >= 5 mm) over a small footprint, so they fall onto each other."""
    bodies, z = [], 0.0
    prev_r = 0.0
    for i in range(v["bodies"]):
        shape = _PILE_SHAPES[int(rng.integers(len(_PILE_SHAPES)))]
        r = float(rng.uniform(0.025, 0.05))
        if shape == "box":
            size = [r, float(rng.uniform(0.5, 1.0)) * r, float(rng.uniform(0.4, 1.0)) * r]
        elif shape == "sphere":
            size = [r]
        elif shape in ("cylinder", "capsule"):
            size = [0.6 * r, float(rng.uniform(0.6, 1.2)) * r]
        else:
            size = [r]
        bound = _bounding_radius(shape, size)
        z = (bound + 0.01) if i == 0 else z + prev_r + bound + 0.005
        prev_r = bound
        bodies.append(dict(shape=shape, size=size, pos=[float(x) for x in rng.uniform(-0.6, 0.6, 2) * bound] + [z],
                           euler=[float(x) for x in rng.uniform(-np.pi, np.pi, 3)],
                           mesh=_HULL_MESHES[int(rng.integers(len(_HULL_MESHES)))] if shape == "hull" else ""))
    return dict(bodies=bodies, density=v["density"], friction=v["friction"], rolling=v["rolling"],
                restitution=v["restitution"])


#: novel kinds of a family whose part starts at an end of its joint range
LIMITED_NOVEL = ("along",)

_DOOR = {"width": ("u", 0.25, 0.5), "height": ("u", 0.3, 0.6), "thickness": ("u", 0.015, 0.03),
         "density": ("u", 300.0, 900.0), "damping": ("log", 0.01, 0.2), "force_factor": ("u", 0.3, 1.0),
         "tilt_gravity": ("u", 0.25, 0.6)}
_SOFT_SIZES = {"n_points": ("int", 500, 900), "n_observed": ("int", 30, 40), "n_future": ("int", 20, 24),
               "n_novel": ("int", 30, 36)}
_FLEX = {"young": ("log", 1e3, 1e6), "poisson": ("u", 0.0, 0.49), "density": ("u", 100.0, 1200.0),
         "damping_ratio": ("u", 0.02, 0.1), "friction": ("u", 0.4, 1.0), "force_factor": ("u", 0.3, 1.0),
         "tilt_gravity": ("u", 0.25, 0.6)}

FAMILIES: tuple[Family, ...] = (
    Family("door-hinge-z-limit", "door", 2, dict(_DOOR, tilt=("u", 0.25, 0.5), limit=("u", 0.4, 0.9)), _door("z", True),
           ("mesh", "points"), novel=LIMITED_NOVEL, description="door on a vertical hinge in a frame leaning forward; gravity swings it "
           "open until the joint limit stops it"),
    Family("door-hinge-z-free", "door", 1, dict(_DOOR, tilt=("u", 0.25, 0.5)), _door("z", False), ("gaussians",),
           description="door on a vertical hinge in a frame leaning forward, no limit: it swings open and back"),
    Family("door-hinge-x-limit", "door", 2, dict(_DOOR, **{"raise": ("u", 0.6, 1.2)}), _door("x", True),
           ("points", "mesh"), novel=LIMITED_NOVEL, description="flap on a horizontal hinge at its top edge, released raised outward; "
           "it swings down and the frame (a joint limit) stops it hanging"),
    Family("door-hinge-x-free", "door", 1, dict(_DOOR, **{"raise": ("u", 0.6, 1.2)}), _door("x", False), ("mesh",),
           description="flap on a horizontal top hinge, released raised outward, no limit: it swings through"),
    Family("drawer-slide-limit", "slide", 2,
           {"width": ("u", 0.25, 0.45), "depth": ("u", 0.25, 0.4), "height": ("u", 0.1, 0.2),
            "thickness": ("u", 0.012, 0.02), "tilt": ("u", 0.15, 0.35), "travel": ("u", 0.4, 0.7),
            "damping": ("log", 0.05, 0.5), "density": ("u", 300.0, 900.0), "force_factor": ("u", 0.3, 1.0),
            "tilt_gravity": ("u", 0.25, 0.6)}, _drawer, ("mesh", "points"), novel=LIMITED_NOVEL,
           description="drawer in a carcass tilted forward; it slides out along its prismatic joint to the end stop"),
    Family("slider-spring", "slide", 2,
           {"rail": ("u", 0.6, 0.9), "block": ("u", 0.06, 0.12), "incline": ("u", 0.3, 0.7), "omega": ("u", 5.5, 10.0),
            "zeta": ("u", 0.05, 0.3), "density": ("u", 300.0, 900.0), "force_factor": ("u", 0.3, 1.0),
            "tilt_gravity": ("u", 0.25, 0.6)}, _spring, ("points", "gaussians"),
           description="block on an inclined rail held by a damped spring; released at the spring's rest length it "
           "oscillates about its sag"),
    Family("chain-hinge", "chain", 4,
           {"links": ("int", 2, 7), "length": ("u", 0.4, 0.8), "radius": ("u", 0.015, 0.03), "limit_prob": ("u", 0.2, 0.7),
            "damping": ("log", 0.002, 0.05), "stiffness": ("choice", (0.0, 0.0, 0.05, 0.2)),
            "density": ("u", 300.0, 1000.0), "force_factor": ("u", 0.3, 1.0), "tilt_gravity": ("u", 0.25, 0.6)},
           _chain, ("points", "mesh", "points", "gaussians"),
           description="fixed base and a 2-7 link capsule arm on hinges (skewed axes, some joint limits), released "
           "from a random pose; it swings down under gravity"),
    Family("pendulum-ball", "chain", 3,
           {"links": ("int", 1, 3), "length": ("u", 0.15, 0.3), "radius": ("u", 0.008, 0.015), "bob": ("u", 0.03, 0.06),
            "angle": ("u", 0.5, 1.3), "limit_prob": ("u", 0.0, 0.6), "damping": ("log", 1e-4, 1e-2),
            "density": ("u", 500.0, 2000.0), "force_factor": ("u", 0.3, 1.0), "tilt_gravity": ("u", 0.25, 0.6)},
           _pendulum, ("mesh", "gaussians", "points"),
           description="1-3 link ball-joint pendulum with a spherical bob, released off vertical at a random azimuth"),
    Family("rope", "rope", 3,
           {"segments": ("int", 8, 20), "length": ("u", 0.4, 0.8), "radius": ("u", 0.008, 0.02), "angle": ("u", 0.2, 1.0),
            "damping": ("log", 1e-3, 3e-2), "stiffness": ("log", 1e-4, 0.3), "density": ("u", 300.0, 1000.0),
            "force_factor": ("u", 0.3, 1.0), "tilt_gravity": ("u", 0.25, 0.6)},
           _rope, ("points",), substeps=64,
           description="rope of cylinder segments on ball joints with joint stiffness and damping (floppy to stiff), "
           "first segment fixed, released straight below the horizontal"),
    Family("soft-solid", "soft_solid", 4,
           dict(_FLEX, shape=("cycle", ("box", "duck.obj", "sphere", "torus/torus_textured.obj", "cylinder", "bunny.obj")),
                size=("u", 0.12, 0.25), drop=("u", 0.02, 0.08)),
           _soft, ("gaussians", "points"), sizes=_SOFT_SIZES,
           description="soft elastic solid (MuJoCo flex, E 1e3-1e6 Pa, nu 0-0.49) of a random shape and pose dropped "
                       "onto a floor"),
    Family("soft-on-rigid", "soft_on_rigid", 2,
           dict(_FLEX, young=("log", 1e3, 1e5), shape=("cycle", ("box", "sphere", "cylinder")), size=("u", 0.1, 0.16),
                drop=("u", 0.02, 0.05),
                base_x=("u", 0.2, 0.32), base_y=("u", 0.2, 0.32), base_z=("u", 0.04, 0.1), base_density=("u", 200.0, 800.0)),
           _soft_rigid, ("gaussians", "points"), sizes=_SOFT_SIZES,
           description="soft block (MuJoCo flex, E 1e3-1e5 Pa: the flex-rigid contacts make stiffer ones slow to "
                       "integrate) dropped onto a free rigid box lying on a floor"),
    Family("pile-bullet", "pile", 3,
           {"bodies": ("int", 3, 6), "density": ("u", 300.0, 1000.0), "friction": ("u", 0.3, 0.9),
            "rolling": ("log", 1e-4, 3e-3), "restitution": ("u", 0.0, 0.3), "gravity_tilt": ("u", 0.05, 0.2),
            "force_factor": ("u", 0.3, 1.0), "tilt_gravity": ("u", 0.25, 0.6)},
           _pile, ("points", "gaussians", "points"), engine="pybullet", substeps=8,
           description="3-6 convex bodies (boxes, spheres, cylinders, capsules, hulls of pybullet_data meshes) "
           "dropped in a loose column under slightly tilted gravity (PyBullet): they collide, slide, roll and settle"),
    Family("rest-hang", "chain", 2,
           {"links": ("int", 1, 4), "length": ("u", 0.3, 0.6), "radius": ("u", 0.01, 0.02),
            "bob": ("choice", (0.0, 0.03, 0.05)),
            "damping": ("log", 1e-3, 3e-2), "density": ("u", 300.0, 1000.0), "force_factor": ("u", 0.3, 1.0),
            "tilt_gravity": ("u", 0.25, 0.6)},
           _hang, ("mesh", "points"), novel=("push", "tilt"), static=True,
           description="1-4 link chain (hinge and ball joints) hanging straight down: it starts at static equilibrium"),
    Family("settle-chain", "chain", 2,
           {"links": ("int", 1, 2), "length": ("u", 0.3, 0.5), "radius": ("u", 0.015, 0.03), "zeta": ("u", 0.8, 1.2),
            "stiffness": ("choice", (0.0,)), "density": ("u", 300.0, 1000.0), "force_factor": ("u", 0.3, 1.0),
            "tilt_gravity": ("u", 0.25, 0.6)},
           _settle, ("points", "mesh"), settles=True,
           sizes=dict(DEFAULT_SIZES, n_observed=("int", 60, 60)),
           description="1-2 link hinge chain with about critical joint damping released from a tilted pose: it settles "
           "into its hanging equilibrium within the observed window"),
)

FAMILY = {f.name: f for f in FAMILIES}
