"""MuJoCo builders of the zoo families: one function per builder kind, ``(params, n_points,
rng, gravity) -> Build`` like :data:`scenes.generate.builders.BUILDERS`, so the project's one
generic runner (:func:`scenes.generate.generate`) simulates them.

Every length is in metres, z is up, angles in radians, densities in kg/m^3. Each Build marks
``novel_mask`` (the one part a novel force acts on) and records ground truth in ``attrs``
(``gt_*``: hinge axes, limits, Young's modulus, ...) for analysis; no method may use it.
"""
from __future__ import annotations

import numpy as np

from scenes.generate import geometry as geo
from scenes.generate.builders import Build, Part, _box, _f, _header, _quat, _rigid_build, _rot_x
from scenes.generate.mjrun import FlexEmbedding, RigidAttachment


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _frame_to(d) -> np.ndarray:
    """A rotation whose third column is the unit vector ``d`` (maps local z onto d)."""
    z = np.asarray(d, float) / np.linalg.norm(d)
    t = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(t, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def _capsule(p0, p1, radius):
    """Watertight capsule mesh (world coordinates) from p0 to p1 (m) with ``radius``."""
    import trimesh

    d = np.asarray(p1, float) - np.asarray(p0, float)
    m = trimesh.creation.capsule(height=float(np.linalg.norm(d)), radius=radius, count=[12, 12])
    T = np.eye(4)
    T[:3, :3] = _frame_to(d)
    T[:3, 3] = (np.asarray(p0, float) + np.asarray(p1, float)) / 2
    m.apply_transform(T)
    return m


def _sphere(centre, radius):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=2, radius=radius)
    m.apply_translation(centre)
    return m


def _range(r) -> str:
    return "" if r is None else f' range="{float(r[0]):.9g} {float(r[1]):.9g}"'


# ----------------------------------------------------------------------------- hinge door
def door(params: dict, n_points: int, rng, gravity) -> Build:
    """A door panel on a hinge in front of a fixed back plate.

    Hinge frame: the hinge line is local z through the origin; the door spans local x in
    [0, width], y in [-thickness, 0], z in [0, height] when closed, the plate lies behind it
    (y in [gap, gap + thickness]). ``axis='z'``: the hinge is vertical and the assembly leans
    forward by ``tilt`` about world x, so gravity swings the door open (toward -y); a limit
    stops it at ``-limit``. ``axis='x'``: the hinge is horizontal at the top edge, the door
    starts raised outward by ``raise`` and swings down; a limit (the frame) stops it at the
    hanging position. ``limit=None``: no joint limit.
    """
    W, H, t = params["width"], params["height"], params["thickness"]
    if params["axis"] == "z":
        R = _rot_x(params["tilt"])                    # top leans forward (toward -y)
        q0 = 0.0
        rng_ = None if params["limit"] is None else (-params["limit"], 0.0)
    else:
        R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # local x -> -z, z -> x
        q0 = -params["raise"]
        rng_ = None if params["limit"] is None else (-0.05, params["raise"])
    origin = np.array([-H / 2, 0.0, params["mount"]]) if params["axis"] == "x" else np.array([0.0, 0.0, params["mount"]])
    Rd = R @ _rot_z(q0)                               # door at rest (raised for axis x)
    gap = 0.004
    plate_c = np.array([W / 2, gap + t / 2, H / 2])
    door_c = np.array([W / 2, -t / 2, H / 2])
    parts = [Part("frame", _box([W * 1.1, t, H * 1.05], origin + R @ plate_c, R), fixed=True),
             Part("door", _box([W, t, H], origin + Rd @ door_c, Rd))]
    rho = params["density"]
    xml = (_header(params["timestep"], gravity) +
           f'<worldbody><body name="frame" pos="{_f(origin)}" quat="{_f(_quat(R))}">'
           f'<geom type="box" size="{_f(np.array([W * 1.1, t, H * 1.05]) / 2)}" pos="{_f(plate_c)}" density="{rho}" '
           f'contype="0" conaffinity="0"/>'
           f'<body name="door" quat="{_f(_quat(_rot_z(q0)))}"><joint name="hinge" type="hinge" axis="0 0 1" '
           f'damping="{params["damping"]}"{_range(rng_)}/>'
           f'<geom type="box" size="{_f([W / 2, t / 2, H / 2])}" pos="{_f(door_c)}" density="{rho}" contype="0" '
           f'conaffinity="0"/></body></body></worldbody></mujoco>')
    b = _rigid_build(parts, n_points, rng, xml, with_mesh=params.get("mesh", False), subdivide=8)
    local = (b.rest_points - origin) @ Rd           # door-frame coordinates of every point
    b.novel_mask = (b.part == 1) & (local[:, 0] > 0.75 * W)  # the free edge of the door
    b.attrs = {"gt_hinge_point": origin, "gt_hinge_axis": R @ np.array([0.0, 0.0, 1.0]),
               "gt_limit": np.asarray([np.nan, np.nan] if rng_ is None else rng_, float), "gt_q0": q0}
    return b


# ----------------------------------------------------------------------------- slides
def slide(params: dict, n_points: int, rng, gravity) -> Build:
    """A block on a prismatic joint along a fixed rail.

    ``mode='drawer'``: a drawer (tray) in a fixed carcass tilted forward by ``tilt`` about
    x slides out along -y until its end stop (travel ``travel`` m). ``mode='spring'``: a
    block on a rail inclined by ``incline`` rad, held by a spring of natural frequency
    ``omega`` rad/s (stiffness k = m omega^2) and damping ratio ``zeta``: released at the
    spring's rest length it oscillates about the sag m g sin(incline) / k.
    """
    rho = params["density"]
    if params["mode"] == "drawer":
        W, D, Hh, t = params["width"], params["depth"], params["height"], params["thickness"]
        R = _rot_x(params["tilt"])                  # front (-y) goes down
        carcass = {"bottom": ([W + 2 * t, D, t], [0, 0, -t / 2]),
                   "back": ([W + 2 * t, t, Hh + 2 * t], [0, D / 2 + t / 2, Hh / 2]),
                   "left": ([t, D, Hh + t], [-W / 2 - t / 2, 0, Hh / 2 - t / 2]),
                   "right": ([t, D, Hh + t], [W / 2 + t / 2, 0, Hh / 2 - t / 2]),
                   "top": ([W + 2 * t, D, t], [0, 0, Hh + t / 2])}
        g = 0.004
        tray = {"tbottom": ([W - 2 * g, D - g, t], [0, -g / 2, t / 2 + g]),
                "tfront": ([W - 2 * g, t, Hh - 2 * g], [0, -D / 2 + t / 2, Hh / 2]),
                "tback": ([W - 2 * g, t, 0.5 * Hh], [0, D / 2 - t / 2 - g, 0.25 * Hh + g])}
        axis = np.array([0.0, -1.0, 0.0])
        rng_ = (0.0, params["travel"])
        stiff, damp = 0.0, params["damping"]
    else:
        L, w = params["rail"], params["block"]
        R = np.array([[np.cos(params["incline"]), 0, -np.sin(params["incline"])], [0, 1, 0],
                      [np.sin(params["incline"]), 0, np.cos(params["incline"])]])  # local +x rises
        carcass = {"rail": ([L, w / 3, w / 6], [0, 0, -w / 12])}
        tray = {"block": ([w, w * 0.8, w * 0.6], [L / 4, 0, w * 0.3 + 0.003])}
        axis = np.array([-1.0, 0.0, 0.0])           # down the slope
        rng_ = None
        m = rho * w * (w * 0.8) * (w * 0.6)
        stiff = m * params["omega"] ** 2
        damp = 2 * params["zeta"] * m * params["omega"]
    origin = np.array([0.0, 0.0, params["mount"]])
    world = lambda c: origin + R @ np.asarray(c, float)  # noqa: E731
    parts = [Part("carcass", _box(e, world(c), R), fixed=True) for e, c in carcass.values()]
    parts += [Part("slider", _box(e, world(c), R)) for e, c in tray.values()]
    geoms = lambda d: "".join(f'<geom type="box" size="{_f(np.array(e) / 2)}" pos="{_f(c)}" density="{rho}" '  # noqa: E731
                              f'contype="0" conaffinity="0"/>' for e, c in d.values())
    xml = (_header(params["timestep"], gravity) +
           f'<worldbody><body name="carcass" pos="{_f(origin)}" quat="{_f(_quat(R))}">{geoms(carcass)}'
           f'<body name="slider"><joint name="slide" type="slide" axis="{_f(axis)}" damping="{damp:.9g}" '
           f'stiffness="{stiff:.9g}"{_range(rng_)}/>{geoms(tray)}</body></body></worldbody></mujoco>')
    b = _rigid_build(parts, n_points, rng, xml, with_mesh=params.get("mesh", False), subdivide=8)
    b.novel_mask = b.part == 1
    b.attrs = {"gt_slide_axis": R @ axis, "gt_limit": np.asarray([np.nan, np.nan] if rng_ is None else rng_, float),
               "gt_stiffness": stiff}
    return b


# ----------------------------------------------------------------------------- serial chains
def chain(params: dict, n_points: int, rng, gravity) -> Build:
    """A fixed base and a serial chain of capsule links (``lengths``, ``radii``) along the
    rest-pose unit ``directions``; ``joints`` per link: ``{"type": "hinge"|"ball", "axis":
    (3,), "range": (lo, hi) | None}`` (ball range: (0, max cone angle)). An optional sphere
    ``bob`` radius (m) ends the last link. All joints get ``damping`` (N m s/rad) and
    ``stiffness`` (N m/rad, spring about the rest pose)."""
    anchor = np.asarray(params["anchor"], float)
    rho = params["density"]
    base_c = anchor + [0, 0, 0.015 + params["radii"][0]]   # a 6 x 6 x 3 cm block just above the first joint
    parts = [Part("base", _box([0.06, 0.06, 0.03], base_c), fixed=True)]
    xml = (_header(params["timestep"], gravity) + "<worldbody>" +
           f'<body name="base"><geom type="box" size="0.03 0.03 0.015" pos="{_f(base_c)}" '
           f'density="{rho}" contype="0" conaffinity="0"/>')
    close = "</body>"
    p, prev = anchor.copy(), np.zeros(3)
    n = len(params["lengths"])
    for i, (L, r, d, jt) in enumerate(zip(params["lengths"], params["radii"], params["directions"], params["joints"])):
        d = np.asarray(d, float) / np.linalg.norm(d)
        q = p + d * L
        ax = "" if jt["type"] == "ball" else f' axis="{_f(jt["axis"])}"'
        xml += (f'<body name="link{i}" pos="{_f(p - prev)}"><joint name="j{i}" type="{jt["type"]}"{ax} '
                f'damping="{params["damping"]:.9g}" stiffness="{params.get("stiffness", 0.0):.9g}"'
                f'{_range(jt.get("range"))}/>'
                f'<geom type="capsule" fromto="0 0 0 {_f(d * L)}" size="{r:.9g}" density="{rho}" contype="0" '
                f'conaffinity="0"/>')
        mesh = _capsule(p, q, r)
        if i == n - 1 and params.get("bob"):
            rb = params["bob"]
            xml += (f'<geom type="sphere" pos="{_f(d * (L + rb))}" size="{rb:.9g}" density="{rho}" contype="0" '
                    f'conaffinity="0"/>')
            parts.append(Part(f"link{i}", _sphere(q + d * rb, rb)))
        close += "</body>"
        parts.append(Part(f"link{i}", mesh))
        prev, p = p, q
    xml += close + "</worldbody></mujoco>"
    b = _rigid_build(parts, n_points, rng, xml, with_mesh=params.get("mesh", False), subdivide=6)
    b.novel_mask = b.part == b.part.max()
    b.attrs = {"gt_anchor": anchor, "gt_links": n}
    return b


# ----------------------------------------------------------------------------- flex solids
_SHAPES = ("box", "sphere", "cylinder", "duck.obj", "torus/torus_textured.obj", "bunny.obj")


def solid_mesh(shape: str, size: float, aspect=(1.0, 1.0, 1.0)):
    """A watertight-or-not trimesh of ``shape`` (a primitive or a pybullet_data mesh), its
    largest extent ``size`` m, centred in x,y, min z = 0."""
    import trimesh

    if shape == "box":
        m = trimesh.creation.box(extents=np.asarray(aspect, float) / max(aspect) * size)
    elif shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=size / 2)
    elif shape == "cylinder":
        m = trimesh.creation.cylinder(radius=size / 2, height=size * aspect[2] / max(aspect), sections=32)
    else:
        return geo.pybullet_mesh(shape, size=size, up="y")
    lo = m.bounds[0]
    m.apply_translation([0.0, 0.0, -lo[2]])
    return m


#: time constant (s) of the flex contacts (MuJoCo solref): an impact at speed v may press a
#: vertex about v x this into what it hits before the soft contact pushes back
_FLEX_CONTACT_TIME = 0.004


def _flex(name, pts, pitch, mass, params) -> tuple[str, FlexEmbedding, int, int]:
    verts, tets, vid, w = geo.lattice_tets(pts, pitch)
    xml = (f'<flexcomp name="{name}" type="direct" dim="3" point="{_f(verts)}" element="{" ".join(map(str, tets.ravel()))}" '
           f'mass="{mass:.9g}" radius="{params["radius"]}">'
           f'<elasticity young="{params["young"]:.9g}" poisson="{params["poisson"]:.9g}" damping="{params["damping"]:.9g}"/>'
           f'<contact condim="3" selfcollide="none" solref="{_FLEX_CONTACT_TIME:.9g} 1"/></flexcomp>')
    return xml, FlexEmbedding(name, vid, w), len(verts), len(tets)


def soft_solid(params: dict, n_points: int, rng, gravity) -> Build:
    """A soft solid (MuJoCo flex: a lattice of cubes of edge ``pitch`` m, 6 tetrahedra each,
    the sample points embedded trilinearly) of ``shape``, rotated by ``euler`` and dropped
    ``drop`` m onto a floor; linear elasticity ``young`` (Pa), ``poisson``."""
    import trimesh

    mesh = solid_mesh(params["shape"], params["size"], params.get("aspect", (1, 1, 1)))
    Rm = trimesh.transformations.euler_matrix(*params.get("euler", (0, 0, 0)))
    mesh.apply_transform(Rm)
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0][2] + params["drop"]])
    ns = int(round(n_points * 0.5))
    pts, nrm, solid_volume = geo.sample_solid(mesh, ns, n_points - ns, rng)
    volume = float(mesh.volume) if mesh.is_volume else solid_volume
    mass = params["density"] * volume
    fx, attachment, nv, ne = _flex("soft", pts, params["pitch"], mass, params)
    xml = (_header(params["timestep"], gravity, "Euler") +
           f'<worldbody><geom name="floor" type="plane" size="5 5 0.1" friction="{params["friction"]}"/>{fx}'
           f'</worldbody></mujoco>')
    b = Build(xml=xml, rest_points=pts, volume=np.full(n_points, volume / n_points), fixed=np.zeros(n_points, bool),
              part=np.zeros(n_points, int), normals=nrm, mass=np.full(n_points, mass / n_points), attachment=attachment,
              floor=(0.0, params["friction"]), flex_mass=mass, gaussian_colour=tuple(params.get("colour", (0.8, 0.4, 0.3))))
    z = pts[:, 2]
    b.novel_mask = z > z.min() + 0.6 * (z.max() - z.min())   # the top 40 % of the body
    b.attrs = {"gt_young": params["young"], "gt_poisson": params["poisson"], "gt_flex_vertices": nv, "gt_flex_tets": ne,
               "contact_time": _FLEX_CONTACT_TIME}
    return b


class CompositeAttachment:
    """Several attachments side by side: ``parts`` is a list of (attachment, point indices (n_k,))
    that together cover the N points once. Builds using it give per-point masses explicitly."""

    def __init__(self, parts):
        self.parts = parts

    def resolve(self, model, data, rest):
        for bnd, idx in self.parts:
            bnd.resolve(model, data, rest[idx])
        self.n = sum(len(idx) for _, idx in self.parts)
        return self

    def positions(self, data):
        out = np.empty((self.n, 3))
        for bnd, idx in self.parts:
            out[idx] = bnd.positions(data)
        return out

    def force_targets(self, model, mask):
        out = []
        for bnd, idx in self.parts:
            if mask[idx].any():
                out += bnd.force_targets(model, mask[idx])
        return out


def soft_on_rigid(params: dict, n_points: int, rng, gravity) -> Build:
    """A soft block (flex, as :func:`soft_solid`) dropped onto a free rigid box lying on a
    floor: the block squashes and slides on the box, the box (``base`` extents m, density
    ``base_density``) is pushed and tilts on the floor."""
    import trimesh

    bx = np.asarray(params["base"], float)
    base = trimesh.creation.box(extents=bx)
    base.apply_translation([0.0, 0.0, bx[2] / 2])
    mesh = solid_mesh(params["shape"], params["size"], params.get("aspect", (1, 1, 1)))
    mesh.apply_transform(trimesh.transformations.euler_matrix(*params.get("euler", (0, 0, 0))))
    off = np.asarray(params.get("offset", (0.0, 0.0)), float)
    mesh.apply_translation([off[0], off[1], -mesh.bounds[0][2] + bx[2] + params["drop"]])
    n_soft = int(round(n_points * params.get("soft_frac", 0.6)))
    n_base = n_points - n_soft
    ns = n_soft // 2
    ps, ns_, solid_volume = geo.sample_solid(mesh, ns, n_soft - ns, rng)
    nb = int(round(n_base * 0.4))
    pb, nbn = geo.sample_watertight(base, nb, n_base - nb, rng)
    pts = np.concatenate([pb, ps])
    volume = float(mesh.volume) if mesh.is_volume else solid_volume
    mass_soft = params["density"] * volume
    mass_base = params["base_density"] * float(np.prod(bx))
    fx, fb, nv, ne = _flex("soft", ps, params["pitch"], mass_soft, params)
    mu = params["friction"]
    xml = (_header(params["timestep"], gravity, "Euler") +
           f'<worldbody><geom name="floor" type="plane" size="5 5 0.1" friction="{mu}"/>'
           f'<body name="base" pos="0 0 {bx[2] / 2:.9g}"><freejoint/><geom type="box" size="{_f(bx / 2)}" '
           f'density="{params["base_density"]}" friction="{mu}"/></body>{fx}</worldbody></mujoco>')
    ib, isoft = np.arange(n_base), np.arange(n_base, n_points)
    attachment = CompositeAttachment([(RigidAttachment(["base"], np.zeros(n_base, int)), ib), (fb, isoft)])
    part = np.r_[np.zeros(n_base, int), np.ones(n_soft, int)]
    mass = np.r_[np.full(n_base, mass_base / n_base), np.full(n_soft, mass_soft / n_soft)]
    vol = np.r_[np.full(n_base, float(np.prod(bx)) / n_base), np.full(n_soft, volume / n_soft)]
    b = Build(xml=xml, rest_points=pts, volume=vol, fixed=np.zeros(n_points, bool), part=part,
              normals=np.concatenate([nbn, ns_]), mass=mass, attachment=attachment, floor=(0.0, mu),
              gaussian_colour=tuple(params.get("colour", (0.3, 0.7, 0.4))))
    b.novel_mask = part == 1
    b.attrs = {"gt_young": params["young"], "gt_poisson": params["poisson"], "gt_flex_vertices": nv,
               "gt_flex_tets": ne, "gt_base_extents": bx, "contact_time": _FLEX_CONTACT_TIME}
    return b


BUILDERS = {"door": door, "slide": slide, "chain": chain, "soft_solid": soft_solid, "soft_on_rigid": soft_on_rigid}
