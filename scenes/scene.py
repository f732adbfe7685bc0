"""The one scene type every method consumes.

Units are SI throughout (metres, seconds, kilograms, newtons) and z is up.

A :class:`Scene` is static data: rest geometry and its representation, the simulation
sample points with per-point volume and mass, boundary conditions (fixed mask, gravity,
optional floor) and zero or more observed segments. Methods never mutate a scene.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, fields
from typing import Literal

import numpy as np

from gdcore.geometry import median_spacing
from scenes.errors import SceneError

Representation = Literal["points", "mesh", "gaussians"]
SegmentName = Literal["observed", "future", "novel"]

#: density assumed when a file gives no per-point mass (water, kg/m^3)
DEFAULT_DENSITY = 1000.0


@dataclass
class Floor:
    """Ground plane z = ``z`` (m) with normal +z; never part of the point set."""

    z: float = 0.0
    friction: float = 0.5


@dataclass
class Segment:
    """One trajectory segment.

    Exactly one of ``points`` (tracked, (T,N,3) m, same order as the rest points) or
    ``frames`` (untracked: a list of T arrays (M_t,3) m, no correspondence) is set.

    ``time`` (T,) s is the time of each frame. ``observed`` and ``novel`` start at the rest
    state (frame 0 = rest for ``observed``); ``future`` is the observed run continued, its
    frame 0 is the frame right after the last observed frame.

    ``gravity`` (3,) m/s^2 acts during the segment. ``force`` (3,) N is a total constant
    force split equally over the points where ``force_mask`` (N,) is true (None: no force).
    """

    time: np.ndarray
    gravity: np.ndarray
    points: np.ndarray | None = None
    frames: list[np.ndarray] | None = None
    force: np.ndarray | None = None
    force_mask: np.ndarray | None = None
    description: str = ""

    @property
    def tracked(self) -> bool:
        return self.points is not None

    @property
    def n_frames(self) -> int:
        return len(self.time)

    def frame(self, t: int) -> np.ndarray:
        """Points of frame t, (N,3) if tracked else (M_t,3)."""
        return self.points[t] if self.points is not None else self.frames[t]

    def external_force(self, n_points: int) -> np.ndarray:
        """Per-point external force (N,3) N (excluding gravity)."""
        f = np.zeros((n_points, 3))
        if self.force is not None and self.force_mask is not None and self.force_mask.any():
            f[self.force_mask] = np.asarray(self.force, float) / int(self.force_mask.sum())
        return f


@dataclass
class MeshData:
    """Triangle mesh kept so outputs can deform its vertices.

    vertices (V,3) m, faces (F,3) int, optional observed_vertices (T,V,3) m, part (V,) int.
    """

    vertices: np.ndarray
    faces: np.ndarray
    observed_vertices: np.ndarray | None = None
    part: np.ndarray | None = None


@dataclass
class Gaussians:
    """3D Gaussian splats (the INRIA 3DGS attributes, activated).

    centres (G,3) m, covariances (G,3,3) m^2 = R S S^T R^T, opacities (G,) in (0,1),
    colours (G,3) in [0,1] (from the DC spherical-harmonic term), scales (G,3) m (not log),
    rotations (G,4) unit quaternions wxyz, sh_rest (G,K) the raw f_rest_* coefficients,
    sh_dc (G,3) the raw f_dc_* coefficients as read (a colour outside [0,1] is clipped in
    ``colours``; writing uses these where they still give ``colours``).
    """

    centres: np.ndarray
    covariances: np.ndarray
    opacities: np.ndarray
    colours: np.ndarray
    scales: np.ndarray
    rotations: np.ndarray
    sh_rest: np.ndarray | None = None
    sh_dc: np.ndarray | None = None

    def select(self, index) -> "Gaussians":
        """The splats ``index`` (an index array or boolean mask), every attribute copied."""
        return Gaussians(**{f.name: None if (v := getattr(self, f.name)) is None else np.asarray(v)[index].copy()
                            for f in fields(self)})


@dataclass
class Scene:
    """A scannable object, its boundary conditions and its observations.

    rest_points (N,3) m: the simulation sample points. volume (N,) m^3 and mass (N,) kg per
    point. fixed (N,) bool: points attached to the world. gravity (3,) m/s^2 of the observed
    run. dt (s) between frames. For ``gaussians`` scenes the sample points are the splat
    centres (same order as ``gaussians``).
    """

    name: str
    representation: Representation
    rest_points: np.ndarray
    volume: np.ndarray
    mass: np.ndarray
    fixed: np.ndarray
    gravity: np.ndarray
    dt: float
    floor: Floor | None = None
    observed: Segment | None = None
    future: Segment | None = None
    novel: Segment | None = None
    normals: np.ndarray | None = None
    part: np.ndarray | None = None
    mesh: MeshData | None = None
    gaussians: Gaussians | None = None
    kind: str = ""
    description: str = ""
    attrs: dict = field(default_factory=dict)
    source: str = ""

    # ------------------------------------------------------------------ derived
    @property
    def n_points(self) -> int:
        return int(self.rest_points.shape[0])

    @property
    def bbox_diag(self) -> float:
        """Rest bounding-box diagonal (m): the metric's length scale."""
        return float(np.linalg.norm(self.rest_points.max(0) - self.rest_points.min(0)))

    @property
    def total_mass(self) -> float:
        return float(self.mass.sum())

    def segment(self, name: SegmentName) -> Segment | None:
        return {"observed": self.observed, "future": self.future, "novel": self.novel}[name]

    def segments(self) -> dict[str, Segment]:
        return {k: s for k in ("observed", "future", "novel") if (s := self.segment(k)) is not None}

    def fingerprint(self) -> str:
        """Hash of rest geometry, mass and fixed mask: a model refuses other scenes."""
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.rest_points, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(self.mass, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(self.fixed, dtype=bool).tobytes())
        return h.hexdigest()[:16]


def estimate_point_volume(points: np.ndarray) -> np.ndarray:
    """Per-point volume (N,) m^3 = h^3 with h the median nearest-neighbour spacing
    (:func:`gdcore.geometry.median_spacing`).

    Robust for solids, thin shells and ropes alike (a convex hull is not).
    """
    pts = np.asarray(points, float)
    if len(pts) < 2:
        raise SceneError("<points>", "rest/points", "at least 2 points to estimate a volume")
    h = median_spacing(pts)
    if not np.isfinite(h):
        raise SceneError("<points>", "rest/points", "points that are not all identical")
    return np.full(len(pts), h**3)


def validate_points(path, pts: np.ndarray, field: str = "points") -> None:
    """Reject sample sets no method can simulate (geometry loaders and observation files alike).

    >= 2 points, not all identical, no exact duplicates (a zero spacing breaks volume
    estimates and neighbour stencils) and not collinear (an affine/3D fit is singular for a
    line; a planar set, e.g. a cloth, is accepted).
    """
    n = len(pts)
    if n < 2:
        raise SceneError(path, field, "at least 2 points", f"{n}")
    ext = pts.max(0) - pts.min(0)
    if not (ext > 0).any():
        raise SceneError(path, field, "points that are not all identical")
    u = np.unique(pts, axis=0)
    if len(u) < n:
        raise SceneError(path, field, "distinct points (remove duplicates)", f"{n - len(u)} duplicates")
    c = pts - pts.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    # rms distance from the best line vs the coordinate magnitude: 1e-6 is above float32
    # round-off (6e-8 |x|) so a line stored as float32 still counts as a line
    scale = max(float(np.abs(pts).max()), float(ext.max()))
    if n >= 3 and sv[1] / np.sqrt(n) <= 1e-6 * scale:
        raise SceneError(path, field, "points spanning at least a plane", "collinear points")


def make_scene(
    name: str,
    representation: Representation,
    rest_points: np.ndarray,
    *,
    mass: np.ndarray | None = None,
    volume: np.ndarray | None = None,
    density: float = DEFAULT_DENSITY,
    fixed: np.ndarray | None = None,
    gravity=(0.0, 0.0, -9.81),
    dt: float = 1.0 / 30.0,
    **kwargs,
) -> Scene:
    """Build a Scene filling volume/mass defaults: volume from point spacing
    (:func:`estimate_point_volume`), mass = density * volume with ``density`` kg/m^3."""
    pts = np.asarray(rest_points, dtype=np.float64)
    n = len(pts)
    if volume is None:
        volume = estimate_point_volume(pts)
    if mass is None:
        mass = density * np.asarray(volume, float)
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    return Scene(
        name=name,
        representation=representation,
        rest_points=pts,
        volume=np.asarray(volume, float),
        mass=np.asarray(mass, float),
        fixed=fixed,
        gravity=np.asarray(gravity, float),
        dt=float(dt),
        **kwargs,
    )
