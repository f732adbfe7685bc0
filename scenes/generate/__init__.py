"""Deterministic generators of the built-in scenes; reference motion from MuJoCo.

:func:`generate` turns a :class:`scenes.registry.SceneSpec` into a :class:`scenes.scene.Scene`
with ``observed`` (frame 0 = rest, zero velocity), ``future`` (the same run continued) and
``novel`` (from rest under the spec's novel gravity and force) segments. One generic runner
serves every scene; the per-kind builders in :mod:`scenes.generate.builders` only describe
geometry, the MJCF model and how points bind to MuJoCo bodies / flex vertices.
"""
from __future__ import annotations

import numpy as np

from gdcore.geometry import nn_distances
from scenes.gaussians import covariance
from scenes.generate.builders import BUILDERS
from scenes.generate.mjrun import run_segment
from scenes.scene import Floor, Gaussians, MeshData, Segment, make_scene

#: bump when a generator's output changes: it is part of every cache file name
GENERATOR_VERSION = "2"


def _point_masses(model, build) -> np.ndarray:
    """MuJoCo body mass (kg) split equally over the body's points."""
    if build.mass is not None:
        return np.asarray(build.mass, float)
    bid = build.attachment.bid
    mass = np.empty(len(bid))
    for b in np.unique(bid):
        sel = bid == b
        mass[sel] = float(model.body_mass[b]) / int(sel.sum())
    return mass


def make_gaussians(points: np.ndarray, colour, rng: np.random.Generator, sh_degree: int = 3):
    """Rest splats centred on the sample points: anisotropic scales about half the point
    spacing (m), random rotations (wxyz), opacities in [0.6, 0.95], colours around ``colour``."""
    g = len(points)
    h = np.median(nn_distances(points))
    scales = h * 0.5 * np.exp(rng.normal(0.0, 0.25, (g, 3)))
    q = rng.normal(size=(g, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1] + 1e-300)
    cov = covariance(scales, q)  # R S S^T R^T
    colours = np.clip(np.asarray(colour, float) + rng.normal(0, 0.04, (g, 3)), 0.0, 1.0)
    opac = rng.uniform(0.6, 0.95, g)
    k = 3 * ((sh_degree + 1) ** 2 - 1)
    return Gaussians(centres=np.asarray(points, float), covariances=cov, opacities=opac, colours=colours,
                     scales=scales, rotations=q, sh_rest=np.zeros((g, k)))


def generate(spec, progress=None, builders=None):
    """Build ``spec`` (a :class:`scenes.registry.SceneSpec`) and simulate it with MuJoCo.

    ``builders`` maps ``spec.kind`` to its builder (default
    :data:`scenes.generate.builders.BUILDERS`; the scene zoo passes its own).

    Returns a :class:`Scene`; for ``representation == 'gaussians'`` its ``gaussians`` field
    holds the rest splats (centres = sample points, rounded to float32 like every file).
    ``progress`` is called once per recorded frame.
    """
    import mujoco

    rng = np.random.default_rng(spec.seed)
    params = dict(spec.params)
    substeps = int(params.pop("substeps"))  # MuJoCo steps per recorded frame
    params["timestep"] = spec.dt / substeps
    build = (BUILDERS if builders is None else builders)[spec.kind](params, spec.n_points, rng, np.asarray(spec.gravity, float))
    # every file stores float32: round now so rest == file contents and the splats match
    rest = np.asarray(build.rest_points, np.float32).astype(np.float64)
    model = mujoco.MjModel.from_xml_string(build.xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    attachments = [build.attachment.resolve(model, data, rest)]
    if build.mesh_attachment is not None:
        mrest = np.asarray(build.mesh_vertices, np.float32).astype(np.float64)
        attachments.append(build.mesh_attachment.resolve(model, data, mrest))
    err = np.abs(attachments[0].positions(data) - rest).max()
    if err > 1e-5:
        raise AssertionError(f"{spec.name}: the point attachment does not reproduce the rest points (max error {err:.3g} m)")
    mass = _point_masses(model, build)

    segs = {}
    mesh_obs = None
    n_run = spec.n_observed + spec.n_future
    if n_run:
        out = run_segment(model, data, attachments, n_run, substeps, gravity=spec.gravity, progress=progress)
        pts = out[0]
        pts[0] = rest  # frame 0 IS the rest state (bit-exact)
        t = spec.dt * np.arange(n_run)
        segs["observed"] = Segment(time=t[:spec.n_observed], gravity=np.asarray(spec.gravity, float),
                                   points=pts[:spec.n_observed], description="released from rest")
        if spec.n_future:
            segs["future"] = Segment(time=t[spec.n_observed:], gravity=np.asarray(spec.gravity, float),
                                     points=pts[spec.n_observed:], description="observed run continued")
        if len(out) > 1:
            mesh_obs = out[1][:spec.n_observed]
            mesh_obs[0] = mrest
    if spec.n_novel:
        force = None if spec.novel_force is None else np.asarray(spec.novel_force, float)
        mask = None if force is None else np.asarray(build.novel_mask, bool)
        out = run_segment(model, data, attachments[:1], spec.n_novel, substeps, gravity=spec.novel_gravity,
                          force=force, mask=mask, progress=progress)
        out[0][0] = rest
        segs["novel"] = Segment(time=spec.dt * np.arange(spec.n_novel), gravity=np.asarray(spec.novel_gravity, float),
                                points=out[0], force=force, force_mask=mask, description=spec.novel_desc)

    mesh = None
    if build.mesh_vertices is not None and spec.representation == "mesh":
        mesh = MeshData(vertices=mrest, faces=np.asarray(build.mesh_faces), observed_vertices=mesh_obs,
                        part=np.asarray(build.mesh_part))
    attrs = {"generator": f"scenes.generate v{GENERATOR_VERSION} (MuJoCo {mujoco.__version__})",
             "mujoco_timestep": float(model.opt.timestep), "seed": int(spec.seed)}
    attrs.update({k: np.asarray(v) if not isinstance(v, (int, float, str)) else v for k, v in build.attrs.items()})
    scene = make_scene(
        spec.name, spec.representation, rest, mass=mass, volume=np.asarray(build.volume, float),
        fixed=np.asarray(build.fixed, bool), gravity=spec.gravity, dt=spec.dt,
        floor=None if build.floor is None else Floor(z=float(build.floor[0]), friction=float(build.floor[1])),
        observed=segs.get("observed"), future=segs.get("future"), novel=segs.get("novel"),
        normals=None if build.normals is None else np.asarray(build.normals, float),
        part=np.asarray(build.part, int), mesh=mesh, kind=spec.kind, description=spec.description, attrs=attrs,
    )
    if spec.representation == "gaussians":
        scene.gaussians = make_gaussians(rest, build.gaussian_colour or (0.7, 0.7, 0.7),
                                         np.random.default_rng([spec.seed, 1]))
    return scene
