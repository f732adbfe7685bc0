"""PyBullet runner for the zoo's multi-body drops and piles: a second, independent simulator
(Bullet's rigid-body contact model: hard contacts, rolling and spinning friction) next to
MuJoCo's soft contacts.

Bodies are convex (box, sphere, cylinder, capsule, or the convex hull of a pybullet_data mesh),
each a free rigid body above the floor z = 0. Points are bound rigidly to their body like
:class:`scenes.generate.mjrun.RigidAttachment`: p = x_b + R_b @ l_i with l_i from rest. A novel
force (total F split equally over the masked points, each share acting at its point) is
applied as the summed share at the masked points' centroid, which gives the same net force
and torque.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.generate import geometry as geo
from scenes.generate.builders import Part, _rigid_build


@dataclass
class Body:
    """One convex rigid body: ``shape`` in box/sphere/cylinder/capsule/hull, ``size`` (box:
    half extents; sphere: (r,); cylinder/capsule: (r, half length)), world ``pos`` (3,) m of
    its centre, ``euler`` (3,) rad (sxyz), ``mesh`` (hull only: the pybullet_data file)."""

    shape: str
    size: tuple
    pos: tuple
    euler: tuple
    mesh: str = ""


def body_mesh(b: Body):
    """Watertight trimesh of ``b`` at its rest pose (world coordinates)."""
    import trimesh

    s = np.asarray(b.size, float)
    if b.shape == "box":
        m = trimesh.creation.box(extents=2 * s)
    elif b.shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=s[0])
    elif b.shape == "cylinder":
        m = trimesh.creation.cylinder(radius=s[0], height=2 * s[1], sections=32)
    elif b.shape == "capsule":
        m = trimesh.creation.capsule(height=2 * s[1], radius=s[0], count=[16, 16])
    elif b.shape == "hull":
        m = geo.pybullet_mesh(b.mesh, size=2 * s[0], up="y").convex_hull
        m.apply_translation(-m.center_mass)
    else:
        raise ValueError(f"unknown body shape {b.shape!r}")
    T = trimesh.transformations.euler_matrix(*b.euler)
    T[:3, 3] = b.pos
    m.apply_transform(T)
    return m


def _collision_shape(pb, b: Body, mesh, cid):
    s = np.asarray(b.size, float)
    if b.shape == "box":
        return pb.createCollisionShape(pb.GEOM_BOX, halfExtents=s.tolist(), physicsClientId=cid)
    if b.shape == "sphere":
        return pb.createCollisionShape(pb.GEOM_SPHERE, radius=float(s[0]), physicsClientId=cid)
    if b.shape == "cylinder":
        return pb.createCollisionShape(pb.GEOM_CYLINDER, radius=float(s[0]), height=float(2 * s[1]), physicsClientId=cid)
    if b.shape == "capsule":
        return pb.createCollisionShape(pb.GEOM_CAPSULE, radius=float(s[0]), height=float(2 * s[1]), physicsClientId=cid)
    # hull: vertices in the body frame (centre of mass at the origin, rest orientation undone)
    import trimesh

    R = trimesh.transformations.euler_matrix(*b.euler)[:3, :3]
    local = (np.asarray(mesh.vertices) - np.asarray(b.pos)) @ R
    return pb.createCollisionShape(pb.GEOM_MESH, vertices=local.tolist(), physicsClientId=cid)


def pile_build(params: dict, n_points: int, rng):
    """Sample points on/in each body (proportional to volume) and bind them to it.

    Returns (Build without an MJCF model, list of Body, per-body trimesh)."""
    bodies = [Body(**o) for o in params["bodies"]]
    meshes = [body_mesh(b) for b in bodies]
    parts = [Part(f"obj{i}", m) for i, m in enumerate(meshes)]
    build = _rigid_build(parts, n_points, rng, xml="", surface_frac=0.4)
    return build, bodies, meshes


class PileSim:
    """A PyBullet world (DIRECT, no GUI) holding the floor and ``bodies``; one per run."""

    def __init__(self, params: dict, bodies: list[Body], meshes, gravity, timestep: float):
        import pybullet as pb
        import trimesh

        self.pb = pb
        self.cid = cid = pb.connect(pb.DIRECT)
        pb.setPhysicsEngineParameter(fixedTimeStep=timestep, numSubSteps=0, deterministicOverlappingPairs=1,
                                     numSolverIterations=params.get("solver_iterations", 50), physicsClientId=cid)
        pb.setGravity(*map(float, gravity), physicsClientId=cid)
        plane = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid)
        floor = pb.createMultiBody(0, plane, physicsClientId=cid)
        pb.changeDynamics(floor, -1, lateralFriction=1.0, rollingFriction=1.0, spinningFriction=1.0,
                          restitution=1.0, physicsClientId=cid)
        self.ids = []
        for b, m in zip(bodies, meshes):
            cs = _collision_shape(pb, b, m, cid)
            R = trimesh.transformations.euler_matrix(*b.euler)
            qw = trimesh.transformations.quaternion_from_matrix(R)  # wxyz
            mass = params["density"] * float(m.volume)
            bid = pb.createMultiBody(baseMass=mass, baseCollisionShapeIndex=cs, basePosition=list(map(float, b.pos)),
                                     baseOrientation=[qw[1], qw[2], qw[3], qw[0]], physicsClientId=cid)
            # friction / rolling friction combine by product with the floor's 1.0
            pb.changeDynamics(bid, -1, lateralFriction=params["friction"], rollingFriction=params["rolling"],
                              spinningFriction=params["rolling"], restitution=params["restitution"],
                              linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)
            self.ids.append(bid)
        self.masses = np.array([pb.getDynamicsInfo(i, -1, physicsClientId=cid)[0] for i in self.ids])

    def poses(self):
        pb, cid = self.pb, self.cid
        x = np.empty((len(self.ids), 3))
        R = np.empty((len(self.ids), 3, 3))
        for k, i in enumerate(self.ids):
            p, q = pb.getBasePositionAndOrientation(i, physicsClientId=cid)
            x[k] = p
            R[k] = np.asarray(pb.getMatrixFromQuaternion(q), float).reshape(3, 3)
        return x, R

    def close(self):
        self.pb.disconnect(self.cid)


def run_pile(params: dict, bodies, meshes, build, n_frames: int, substeps: int, dt: float, gravity,
             force=None, mask=None, progress=None) -> np.ndarray:
    """Simulate from rest and return the points (n_frames, N, 3) m, frame 0 = rest."""
    sim = PileSim(params, bodies, meshes, gravity, dt / substeps)
    try:
        rest = np.asarray(build.rest_points, float)
        body = build.part
        x0, R0 = sim.poses()
        local = np.einsum("nji,nj->ni", R0[body], rest - x0[body])  # R^T (p - x)
        targets = []
        if force is not None and mask is not None and mask.any() and np.any(force):
            share = np.asarray(force, float) / int(mask.sum())
            for b in np.unique(body[mask]):
                sel = mask & (body == b)
                targets.append((int(b), share * int(sel.sum()), local[sel].mean(0)))
        out = np.empty((n_frames, len(rest), 3))
        out[0] = rest
        pb, cid = sim.pb, sim.cid
        if progress is not None:
            progress()
        for t in range(1, n_frames):
            for _ in range(substeps):
                if targets:
                    x, R = sim.poses()
                    for b, f, loc in targets:
                        pb.applyExternalForce(sim.ids[b], -1, f.tolist(), (x[b] + R[b] @ loc).tolist(), pb.WORLD_FRAME,
                                              physicsClientId=cid)
                pb.stepSimulation(physicsClientId=cid)
            x, R = sim.poses()
            out[t] = x[body] + np.einsum("nij,nj->ni", R[body], local)
            if progress is not None:
                progress()
        if not np.isfinite(out).all():
            raise FloatingPointError("PyBullet run produced non-finite positions")
        return out, sim.masses
    finally:
        sim.close()
