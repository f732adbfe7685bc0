"""Scene builders: one function per scene *kind*, parameterised by a spec's ``params``.

Each builder returns a :class:`Build`: an MJCF model string, the rest sample points bound
to MuJoCo bodies or flex vertices, per-point mass/volume/fixed/part, optional mesh and
splat data, and the novel influence. :func:`scenes.generate.generate` runs any Build.
Masses come from MuJoCo's own body masses (geom density), split equally over each body's
points; volumes are each part's true volume split over its points.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenes.generate import geometry as geo
from scenes.generate.mjrun import FlexEmbedding, RigidAttachment


@dataclass
class Part:
    """A watertight trimesh (world coordinates at rest) rigidly attached to ``body``."""

    body: str
    mesh: object
    fixed: bool = False


@dataclass
class Build:
    xml: str
    rest_points: np.ndarray
    volume: np.ndarray
    fixed: np.ndarray
    part: np.ndarray
    attachment: object
    normals: np.ndarray | None = None
    mass: np.ndarray | None = None         # None: MuJoCo body mass split over its points
    point_body: list[str] | None = None     # body name per point (rigid builds)
    mesh_vertices: np.ndarray | None = None
    mesh_faces: np.ndarray | None = None
    mesh_part: np.ndarray | None = None
    mesh_attachment: object = None
    novel_mask: np.ndarray | None = None
    floor: tuple | None = None             # (z, friction) or None
    attrs: dict = field(default_factory=dict)
    flex_mass: float | None = None
    gaussian_colour: tuple | None = None


def _f(v) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(v))


def _header(timestep: float, gravity, integrator: str = "implicitfast") -> str:
    # MuJoCo 4 integrates flex elasticity only with integrator="discrete" (or Euler)
    return (f'<mujoco><compiler angle="radian" autolimits="true"/>'
            f'<option timestep="{timestep:.12g}" gravity="{_f(gravity)}" integrator="{integrator}"/>')


def _rigid_build(parts: list[Part], n_points: int, rng, xml: str, *, surface_frac=0.35, with_mesh=False,
                 subdivide=0) -> Build:
    """Sample points on/in each part proportional to its volume and bind them to its body."""
    import trimesh

    vols = [p.mesh.volume for p in parts]
    # proportional to volume, but every part (e.g. a small handle) gets >= ~2% of the points
    counts = geo.split_counts(n_points, np.maximum(vols, 0.02 * np.sum(vols)))
    pts, nrm, vol, fixed, part, bodies = [], [], [], [], [], []
    body_names = sorted({p.body for p in parts}, key=[p.body for p in parts].index)
    for k, (p, c) in enumerate(zip(parts, counts)):
        ns = max(1, int(round(c * surface_frac)))
        x, n = geo.sample_watertight(p.mesh, ns, c - ns, rng)
        pts.append(x)
        nrm.append(n)
        vol.append(np.full(c, p.mesh.volume / c))
        fixed.append(np.full(c, p.fixed))
        part.append(np.full(c, body_names.index(p.body)))
        bodies += [p.body] * c
    pts = np.concatenate(pts)
    b = Build(xml=xml, rest_points=pts, volume=np.concatenate(vol), fixed=np.concatenate(fixed),
              part=np.concatenate(part), normals=np.concatenate(nrm), point_body=bodies,
              attachment=RigidAttachment(body_names, np.concatenate(part)))
    if with_mesh:
        vs, fs, mp, off = [], [], [], 0
        for p in parts:
            m = p.mesh
            if subdivide:
                m = m.subdivide_to_size(max_edge=float(m.extents.max()) / subdivide)
            vs.append(m.vertices)
            fs.append(m.faces + off)
            off += len(m.vertices)
            mp.append(np.full(len(m.vertices), body_names.index(p.body)))
        b.mesh_vertices = np.concatenate(vs)
        b.mesh_faces = np.concatenate(fs)
        b.mesh_part = np.concatenate(mp)
        b.mesh_attachment = RigidAttachment(body_names, b.mesh_part)
    del trimesh
    return b


def _box(extents, centre, rot=None):
    import trimesh

    T = np.eye(4)
    if rot is not None:
        T[:3, :3] = rot
    T[:3, 3] = centre
    return trimesh.creation.box(extents=extents, transform=T)


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _quat(R) -> np.ndarray:
    """Rotation matrix -> unit quaternion wxyz (MuJoCo convention)."""
    import trimesh

    T = np.eye(4)
    T[:3, :3] = R
    return trimesh.transformations.quaternion_from_matrix(T)


# ----------------------------------------------------------------------------- soft (flex)
def soft(params: dict, n_points: int, rng, gravity) -> Build:
    """A pybullet_data mesh as a MuJoCo flex (dim 3) dropped onto a floor.

    The flex is a lattice of cubes (edge ``pitch`` m) covering the sample points, each cube
    split into 6 tetrahedra; the points are splat centres embedded trilinearly in their cube.
    """
    mesh = geo.pybullet_mesh(params["mesh"], size=params["size"], up=params.get("up", "y"))
    ns = int(round(n_points * params.get("surface_frac", 0.5)))
    pts, nrm, solid_volume = geo.sample_solid(mesh, ns, n_points - ns, rng)
    pts = pts + np.array([0.0, 0.0, params["drop"]])
    verts, tets, vid, w = geo.lattice_tets(pts, params["pitch"])
    # pybullet's duck is not watertight: its volume comes from the filled voxelisation
    mass = params["density"] * (float(mesh.volume) if mesh.is_volume else solid_volume)
    xml = (_header(params["timestep"], gravity, params.get("integrator", "discrete")) +
           f'<worldbody><geom name="floor" type="plane" size="5 5 0.1" friction="{params["friction"]}"/>'
           f'<flexcomp name="soft" type="direct" dim="3" point="{_f(verts)}" element="{" ".join(map(str, tets.ravel()))}" '
           f'mass="{mass:.9g}" radius="{params["radius"]}">'
           f'<elasticity young="{params["young"]}" poisson="{params["poisson"]}" damping="{params["damping"]}"/>'
           f'<contact condim="3" selfcollide="none" solref="{params.get("solref", "0.01 1")}"/>'
           f'</flexcomp></worldbody></mujoco>')
    b = Build(xml=xml, rest_points=pts, volume=np.full(n_points, mass / params["density"] / n_points),
              fixed=np.zeros(n_points, bool), part=np.zeros(n_points, int), normals=nrm,
              mass=np.full(n_points, mass / n_points), attachment=FlexEmbedding("soft", vid, w),
              floor=(0.0, params["friction"]), flex_mass=mass, gaussian_colour=tuple(params["colour"]))
    z = pts[:, 2]
    b.novel_mask = z > z.min() + params.get("force_top_frac", 0.7) * (z.max() - z.min())
    b.attrs = {"gt_flex_vertices": len(verts), "gt_flex_tets": len(tets), "gt_young": params["young"],
               "gt_poisson": params["poisson"]}
    return b


# ----------------------------------------------------------------------------- rope
def rope(params: dict, n_points: int, rng, gravity) -> Build:
    """Cylinder segments joined by ball joints (MuJoCo 4: no cable plugin), first one welded.

    Released straight, ``angle`` rad below the horizontal (in the x-z plane), from rest.
    """
    import trimesh

    ns, L, r, h = params["segments"], params["length"] / params["segments"], params["radius"], params["height"]
    a = float(params.get("angle", 0.0))
    R = _rot_y(a)  # maps +x to (cos a, 0, -sin a)
    anchor = np.array([-params["length"] / 2, 0.0, h])
    direction = R @ np.array([1.0, 0.0, 0.0])
    parts = []
    xml = _header(params["timestep"], gravity) + "<worldbody>"
    close = ""
    for i in range(ns):
        name = f"seg{i}"
        pos = f'pos="{_f(anchor)}" quat="{_f(_quat(R))}"' if i == 0 else f'pos="{L:.9g} 0 0"'
        joint = "" if i == 0 else (f'<joint name="j{i}" type="ball" damping="{params["damping"]}" '
                                   f'stiffness="{params.get("stiffness", 0)}" armature="{params.get("armature", 0)}"/>')
        xml += (f'<body name="{name}" {pos}>{joint}<geom type="cylinder" fromto="0 0 0 {L:.9g} 0 0" '
                f'size="{r:.9g}" density="{params["density"]}" contype="0" conaffinity="0"/>')
        close += "</body>"
        T = np.eye(4)
        T[:3, :3] = R @ _rot_y(np.pi / 2)  # trimesh cylinders run along z
        T[:3, 3] = anchor + (i + 0.5) * L * direction
        parts.append(Part(name, trimesh.creation.cylinder(radius=r, height=L, transform=T, sections=16), fixed=(i == 0)))
    xml += close + "</worldbody></mujoco>"
    b = _rigid_build(parts, n_points, rng, xml)
    b.novel_mask = b.part == ns - 1
    b.attrs = {"gt_anchor": anchor}
    return b


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


# ----------------------------------------------------------------------------- robot arm
def robot_arm(params: dict, n_points: int, rng, gravity, *, with_mesh: bool) -> Build:
    """Fixed base + a chain of box links on hinge joints (axes from params), released from a
    stretched pose; the links swing and droop under gravity (joint damping)."""
    w = params["width"]
    hb = params["base_height"]
    parts = [Part("base", _box([2.5 * w, 2.5 * w, hb], [0, 0, hb / 2]), fixed=True)]
    xml = _header(params["timestep"], gravity) + "<worldbody>" + \
        f'<body name="base"><geom type="box" size="{_f([1.25 * w, 1.25 * w, hb / 2])}" pos="0 0 {hb / 2:.9g}" ' \
        f'density="{params["density"]}" contype="0" conaffinity="0"/>'
    close = "</body>"
    joint_pos = np.array([0.0, 0.0, hb])
    for i, (length, axis, direction) in enumerate(zip(params["links"], params["axes"], params["directions"])):
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        ww = w * (0.85 ** i)
        ext = np.abs(d) * length + (1 - np.abs(d)) * ww
        centre = joint_pos + d * length / 2
        rel = joint_pos - (np.zeros(3) if i == 0 else prev_joint)
        xml += (f'<body name="link{i}" pos="{_f(rel)}"><joint name="j{i}" type="hinge" axis="{_f(axis)}" '
                f'damping="{params["damping"]}" armature="{params.get("armature", 0.0)}"/>'
                f'<geom type="box" size="{_f(ext / 2)}" pos="{_f(d * length / 2)}" density="{params["density"]}" '
                f'contype="0" conaffinity="0"/>')
        close += "</body>"
        parts.append(Part(f"link{i}", _box(ext, centre)))
        prev_joint = joint_pos
        joint_pos = joint_pos + d * length
    xml += close + "</worldbody></mujoco>"
    b = _rigid_build(parts, n_points, rng, xml, with_mesh=with_mesh, subdivide=params.get("subdivide", 8))
    b.novel_mask = b.part == len(parts) - 1
    return b


# ----------------------------------------------------------------------------- cabinet
def cabinet(params: dict, n_points: int, rng, gravity, *, with_mesh: bool) -> Build:
    """A cabinet (welded carcass) leaning back by ``tilt`` rad about x, its door on a hinge
    along the door's left edge; tilted, the closed door swings open under gravity."""
    W, D, H, t = params["width"], params["depth"], params["height"], params["thickness"]
    R = _rot_x(-params["tilt"])  # top leans toward -y: then the door opens outward (-y) under gravity
    panels = {  # carcass boards in the cabinet frame (origin at bottom centre, front face at y=-D/2)
        "back": ([W, t, H], [0, D / 2 - t / 2, H / 2]),
        "left": ([t, D - t, H], [-W / 2 + t / 2, -t / 2, H / 2]),
        "right": ([t, D - t, H], [W / 2 - t / 2, -t / 2, H / 2]),
        "bottom": ([W - 2 * t, D - t, t], [0, -t / 2, t / 2]),
        "top": ([W - 2 * t, D - t, t], [0, -t / 2, H - t / 2]),
    }
    hinge = np.array([-W / 2, -D / 2 - t / 2, 0.0])  # door's left edge, in the cabinet frame
    hw = params["handle"]
    door = {"door": ([W, t, H], [0, -D / 2 - t / 2, H / 2]),
            "handle": ([hw[0], hw[1], hw[2]], [W / 2 - 0.12 * W, -D / 2 - t - hw[1] / 2, H / 2])}
    lift = np.array([0.0, 0.0, params["lift"]])
    world = lambda c: R @ np.asarray(c, float) + lift  # noqa: E731
    parts = [Part("carcass", _box(e, world(c), R), fixed=True) for e, c in panels.values()]
    parts += [Part("door", _box(e, world(c), R)) for e, c in door.values()]
    q = _quat(R)
    rho = params["density"]
    geoms = "".join(f'<geom type="box" size="{_f(np.array(e) / 2)}" pos="{_f(c)}" density="{rho}" contype="0" '
                    f'conaffinity="0"/>' for e, c in panels.values())
    dgeoms = "".join(f'<geom type="box" size="{_f(np.array(e) / 2)}" pos="{_f(np.array(c) - hinge)}" density="{rho}" '
                     f'contype="0" conaffinity="0"/>' for e, c in door.values())
    xml = (_header(params["timestep"], gravity) +
           f'<worldbody><body name="carcass" pos="{_f(lift)}" quat="{_f(q)}">{geoms}'
           f'<body name="door" pos="{_f(hinge)}"><joint name="hinge" type="hinge" axis="0 0 1" '
           f'damping="{params["damping"]}"/>{dgeoms}</body></body></worldbody></mujoco>')
    b = _rigid_build(parts, n_points, rng, xml, with_mesh=with_mesh, subdivide=params.get("subdivide", 10))
    b.novel_mask = np.zeros(len(b.rest_points), bool)
    # handle points: the door-body points inside the handle box
    hc = world(door["handle"][1])
    loc = (b.rest_points - hc) @ R  # into cabinet-frame axes
    b.novel_mask = (b.part == 1) & np.all(np.abs(loc) <= np.array(hw) / 2 + 1e-9, axis=1)
    b.attrs = {"gt_hinge_point": world(hinge), "gt_hinge_axis": R @ np.array([0.0, 0.0, 1.0])}
    return b


# ----------------------------------------------------------------------------- multi object
def multi_object(params: dict, n_points: int, rng, gravity) -> Build:
    """Five separate rigid bodies (free joints) released above a floor; they fall, collide and
    settle."""
    import trimesh

    parts, bodies = [], ""
    rho, mu = params["density"], params["friction"]
    for i, o in enumerate(params["objects"]):
        R = trimesh.transformations.euler_matrix(*o["euler"])[:3, :3]
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = o["pos"]
        s = o["size"]
        if o["type"] == "box":
            m = trimesh.creation.box(extents=2 * np.asarray(s), transform=T)
            g = f'type="box" size="{_f(s)}"'
        elif o["type"] == "sphere":
            m = trimesh.creation.icosphere(subdivisions=3, radius=s[0])
            m.apply_transform(T)
            g = f'type="sphere" size="{s[0]}"'
        elif o["type"] == "ellipsoid":
            m = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
            m.apply_scale(s)
            m.apply_transform(T)
            g = f'type="ellipsoid" size="{_f(s)}"'
        elif o["type"] == "cylinder":
            m = trimesh.creation.cylinder(radius=s[0], height=2 * s[1], transform=T, sections=32)
            g = f'type="cylinder" size="{s[0]} {s[1]}"'
        elif o["type"] == "capsule":
            m = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[16, 16])
            m.apply_transform(T)
            g = f'type="capsule" size="{s[0]} {s[1]}"'
        else:
            raise ValueError(o["type"])
        parts.append(Part(f"obj{i}", m))
        bodies += (f'<body name="obj{i}" pos="{_f(o["pos"])}" quat="{_f(_quat(R))}"><freejoint/>'
                   f'<geom {g} density="{rho}" friction="{mu} 0.005 0.001" condim="6" solref="{params.get("solref", "0.005 1")}"/></body>')
    xml = (_header(params["timestep"], gravity) +
           f'<worldbody><geom name="floor" type="plane" size="5 5 0.1" friction="{mu} 0.005 0.001" condim="6"/>'
           f'{bodies}</worldbody></mujoco>')
    b = _rigid_build(parts, n_points, rng, xml)
    b.floor = (0.0, mu)
    b.novel_mask = b.part == params.get("force_body", 0)
    return b


# ----------------------------------------------------------------------------- two cubes
def two_cube(params: dict, n_points: int, rng, gravity) -> Build:
    """Two cubes of edge s touching at one corner (the origin): bottom [-s,0]^3 fixed, top
    [0,s]^3. mode 'articulated': top on a hinge about the vertical axis through the corner;
    'discontinuum': top is a separate free body; 'soft': both one MuJoCo flex, the bottom
    cube's lattice vertices pinned."""
    s, mode = params["edge"], params["mode"]
    bottom = _box([s, s, s], [-s / 2, -s / 2, -s / 2])
    top = _box([s, s, s], [s / 2, s / 2, s / 2])
    rho = params["density"]
    if mode == "soft":
        n_b = n_points // 2
        pb, nb = geo.sample_watertight(bottom, int(n_b * 0.4), n_b - int(n_b * 0.4), rng)
        pt, nt = geo.sample_watertight(top, int((n_points - n_b) * 0.4), n_points - n_b - int((n_points - n_b) * 0.4), rng)
        pts = np.concatenate([pb, pt])
        # lattice aligned with the cubes (corner (-s,-s,-s)) so the shared corner is a lattice
        # vertex; points on a cube face are nudged 1e-7 s inward so they land in their own cube's cells
        pitch = s / params["cells"]
        centre = np.where((np.arange(n_points) < n_b)[:, None], -s / 2, s / 2)
        pts = centre + (pts - centre) * (1 - 1e-7)
        verts, tets, vid, w = geo.lattice_tets(pts, pitch, origin=[-s, -s, -s])
        pts = np.einsum("nk,nkj->nj", w, verts[vid])
        # keep only tets of occupied cells (lattice_tets already does); pin bottom-cube vertices
        pin = np.nonzero(np.all(verts <= 1e-9, axis=1))[0]
        mass = rho * 2 * s**3
        xml = (_header(params["timestep"], gravity, params.get("integrator", "discrete")) +
               f'<worldbody><flexcomp name="soft" type="direct" dim="3" point="{_f(verts)}" '
               f'element="{" ".join(map(str, tets.ravel()))}" mass="{mass:.9g}" radius="{0.01 * s:.9g}">'
               f'<elasticity young="{params["young"]}" poisson="{params["poisson"]}" damping="{params["damping"]}"/>'
               f'<contact contype="0" conaffinity="0" selfcollide="none"/>'
               f'<pin id="{" ".join(map(str, pin))}"/></flexcomp></worldbody></mujoco>')
        part = np.r_[np.zeros(n_b, int), np.ones(n_points - n_b, int)]
        b = Build(xml=xml, rest_points=pts, volume=np.full(n_points, 2 * s**3 / n_points), fixed=part == 0,
                  part=part, normals=np.concatenate([nb, nt]), mass=np.full(n_points, mass / n_points),
                  attachment=FlexEmbedding("soft", vid, w), flex_mass=mass)
        b.novel_mask = part == 1
        b.attrs = {"gt_young": params["young"], "gt_poisson": params["poisson"], "gt_corner": np.zeros(3),
                   "gt_edge": s}
        return b
    joint = {"articulated": '<joint name="hinge" type="hinge" axis="0 0 1" pos="0 0 0" '
                            f'damping="{params["damping"]}"/>',
             "discontinuum": "<freejoint/>"}[mode]
    xml = (_header(params["timestep"], gravity) +
           f'<worldbody><body name="bottom"><geom type="box" size="{_f([s / 2] * 3)}" pos="{_f([-s / 2] * 3)}" '
           f'density="{rho}" contype="0" conaffinity="0"/></body>'
           f'<body name="top" pos="0 0 0">{joint}<geom type="box" size="{_f([s / 2] * 3)}" pos="{_f([s / 2] * 3)}" '
           f'density="{rho}" contype="0" conaffinity="0"/></body></worldbody></mujoco>')
    b = _rigid_build([Part("bottom", bottom, fixed=True), Part("top", top)], n_points, rng, xml, surface_frac=0.4)
    b.novel_mask = b.part == 1
    b.attrs = {"gt_corner": np.zeros(3), "gt_edge": s}
    if mode == "articulated":
        b.attrs.update(gt_hinge_point=np.zeros(3), gt_hinge_axis=np.array([0.0, 0.0, 1.0]))
    return b


BUILDERS = {
    "soft": soft,
    "rope": rope,
    "robot_arm": lambda p, n, r, g: robot_arm(p, n, r, g, with_mesh=p.get("mesh", False)),
    "cabinet": lambda p, n, r, g: cabinet(p, n, r, g, with_mesh=p.get("mesh", False)),
    "multi_object": multi_object,
    "two_cube": two_cube,
}
