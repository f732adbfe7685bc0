"""3D Gaussian splats: the INRIA/3DGS PLY reader/writer and splat transforms.

File layout (one ``vertex`` element, one row per splat, usually ``binary_little_endian``
float32; every property is a scalar)::

    x y z                     centre (m)
    nx ny nz                  unused (written as 0)
    f_dc_0 f_dc_1 f_dc_2      DC spherical-harmonic coefficient per RGB channel
    f_rest_0 .. f_rest_{K-1}  higher-order SH coefficients (K = 45 for degree 3; any K read)
    opacity                   logit of the opacity
    scale_0 scale_1 scale_2   log of the per-axis standard deviation (m)
    rot_0 rot_1 rot_2 rot_3   rotation quaternion w x y z (not necessarily normalised)

Activation (what :class:`scenes.scene.Gaussians` stores): opacity = sigmoid(logit),
scale = exp(log scale), rotation = q / |q|, colour = clip(0.5 + C0 f_dc, 0, 1) with
C0 = 0.28209479177387814 (the degree-0 SH basis constant 1 / (2 sqrt(pi))), covariance
Sigma = R S S^T R^T with S = diag(scale) and R the rotation matrix of q.

The PLY parser here is plain NumPy (no plyfile): trimesh/open3d drop the 3DGS attributes.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gdcore.geometry import median_spacing
from gdcore.io import atomic_path
from scenes.errors import SceneError
from scenes.scene import Gaussians

#: degree-0 real spherical-harmonic basis constant 1 / (2 sqrt(pi))
SH_C0 = 0.28209479177387814

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_GS_REQUIRED = ["x", "y", "z", "opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]


# ---------------------------------------------------------------------------- PLY header
@dataclass
class PlyElement:
    """One ``element`` of a PLY header: name, row count and properties.

    ``properties`` is a list of (name, numpy dtype code) for scalars or
    (name, ("list", count dtype, item dtype)) for list properties.
    """

    name: str
    count: int
    properties: list

    @property
    def scalar_only(self) -> bool:
        return all(isinstance(t, str) for _, t in self.properties)

    @property
    def names(self) -> list[str]:
        return [n for n, _ in self.properties]


@dataclass
class PlyHeader:
    format: str  # 'ascii' | 'binary_little_endian' | 'binary_big_endian'
    elements: list[PlyElement]
    data_offset: int  # bytes from the file start to the first data byte

    def element(self, name: str) -> PlyElement | None:
        return next((e for e in self.elements if e.name == name), None)


def read_ply_header(path: str | os.PathLike) -> PlyHeader:
    """Parse a PLY header; raises :class:`SceneError` (field ``header``) if it is not one."""
    path = str(path)
    if not os.path.isfile(path):
        raise SceneError(path, "file", "an existing PLY file", "no such file")
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    if not head.startswith(b"ply"):
        raise SceneError(path, "header", "a PLY file starting with 'ply'", repr(head[:8]))
    m = re.search(rb"end_header\r?\n", head)
    if m is None:
        raise SceneError(path, "header", "a PLY header terminated by 'end_header'")
    lines = head[: m.start()].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[PlyElement] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise SceneError(path, "header.format", "ascii|binary_little_endian|binary_big_endian", line)
            fmt = tok[1]
        elif tok[0] == "element":
            try:
                elements.append(PlyElement(tok[1], int(tok[2]), []))
            except (IndexError, ValueError):
                raise SceneError(path, "header.element", "'element NAME COUNT'", line) from None
        elif tok[0] == "property":
            if not elements:
                raise SceneError(path, "header.property", "a property after an 'element' line", line)
            try:
                if tok[1] == "list":
                    elements[-1].properties.append((tok[4], ("list", _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]])))
                else:
                    elements[-1].properties.append((tok[2], _PLY_TYPES[tok[1]]))
            except (IndexError, KeyError):
                raise SceneError(path, "header.property", "'property TYPE NAME' with a PLY scalar type", line) from None
    if fmt is None:
        raise SceneError(path, "header.format", "a 'format' line")
    return PlyHeader(fmt, elements, m.end())


def is_gs_ply(header: PlyHeader) -> bool:
    """True when the vertex element carries the 3DGS splat attributes (opacity, scale_*, rot_*)."""
    v = header.element("vertex")
    return v is not None and all(n in v.names for n in _GS_REQUIRED)


def read_ply_vertices(path: str | os.PathLike, header: PlyHeader | None = None) -> dict[str, np.ndarray]:
    """Scalar properties of the ``vertex`` element as {name: (N,) array}.

    Supports binary (either endianness) when every element before ``vertex`` has only
    scalar properties, and ascii. Raises :class:`SceneError` for a truncated file.
    """
    path = str(path)
    h = header or read_ply_header(path)
    vi = next((i for i, e in enumerate(h.elements) if e.name == "vertex"), None)
    if vi is None:
        raise SceneError(path, "header.element", "an 'element vertex N' line")
    v = h.elements[vi]
    if not v.scalar_only:
        raise SceneError(path, "vertex", "only scalar vertex properties", "a list property")
    if h.format == "ascii":
        with open(path, "rb") as f:
            f.seek(h.data_offset)
            text = f.read().decode("ascii", errors="replace").splitlines()
        skip = 0
        for e in h.elements[:vi]:
            skip += e.count
        rows = [ln.split() for ln in text[skip: skip + v.count]]
        if len(rows) < v.count or any(len(r) < len(v.properties) for r in rows):
            raise SceneError(path, "vertex", f"{v.count} rows of {len(v.properties)} values", "a truncated file")
        try:
            table = np.array([r[: len(v.properties)] for r in rows], dtype=np.float64).reshape(v.count, -1)
        except ValueError:
            raise SceneError(path, "vertex", "numeric ascii values") from None
        return {n: table[:, i].astype(t) if t[0] in "iu" else table[:, i] for i, (n, t) in enumerate(v.properties)}
    bo = "<" if h.format == "binary_little_endian" else ">"
    offset = h.data_offset
    for e in h.elements[:vi]:
        if not e.scalar_only:
            raise SceneError(path, "header", "the vertex element before any element with list properties")
        offset += e.count * np.dtype([(n, bo + t) for n, t in e.properties]).itemsize
    dt = np.dtype([(n, bo + t) for n, t in v.properties])
    need = offset + v.count * dt.itemsize
    size = os.path.getsize(path)
    if size < need:
        raise SceneError(path, "vertex", f"{v.count} vertices x {dt.itemsize} bytes ({need} bytes in all)",
                         f"a truncated file of {size} bytes")
    data = np.fromfile(path, dtype=dt, count=v.count, offset=offset)
    return {n: data[n].astype(data[n].dtype.newbyteorder("=")) for n in v.names}


# ---------------------------------------------------------------------------- rotations
def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(G,4) quaternions wxyz (normalised here) -> (G,3,3) rotation matrices."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """(G,3,3) proper rotations -> (G,4) unit quaternions wxyz with w >= 0.

    Shepperd's method: pick the largest of (w, x, y, z)^2 from the trace/diagonal so the
    division is by a number >= 1/2 (numerically stable for every rotation).
    """
    R = np.asarray(R, float)
    shp = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], 1)
    k = np.argmax(cand, 1)
    q = np.empty((len(R), 4))
    s = 2 * np.sqrt(np.maximum(cand[np.arange(len(R)), k], 1e-300))  # s = 4 * |largest component|
    r = R
    i = k == 0
    q[i] = np.stack([s[i] / 4, (r[i, 2, 1] - r[i, 1, 2]) / s[i], (r[i, 0, 2] - r[i, 2, 0]) / s[i],
                     (r[i, 1, 0] - r[i, 0, 1]) / s[i]], 1)
    i = k == 1
    q[i] = np.stack([(r[i, 2, 1] - r[i, 1, 2]) / s[i], s[i] / 4, (r[i, 0, 1] + r[i, 1, 0]) / s[i],
                     (r[i, 0, 2] + r[i, 2, 0]) / s[i]], 1)
    i = k == 2
    q[i] = np.stack([(r[i, 0, 2] - r[i, 2, 0]) / s[i], (r[i, 0, 1] + r[i, 1, 0]) / s[i], s[i] / 4,
                     (r[i, 1, 2] + r[i, 2, 1]) / s[i]], 1)
    i = k == 3
    q[i] = np.stack([(r[i, 1, 0] - r[i, 0, 1]) / s[i], (r[i, 0, 2] + r[i, 2, 0]) / s[i],
                     (r[i, 1, 2] + r[i, 2, 1]) / s[i], s[i] / 4], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(shp + (4,))


def covariance(scales: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """Sigma = R S S^T R^T, (G,3,3) m^2, from scales (G,3) m and quaternions (G,4) wxyz."""
    M = quat_to_rotmat(rotations) * np.asarray(scales, float)[:, None, :]  # R S: column j scaled by s_j
    return M @ np.swapaxes(M, -1, -2)


def _factor_covariance(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Given M (G,3,3) with Sigma = M M^T, return scales (G,3) and quaternions (G,4) with
    Sigma = R S S^T R^T: SVD M = U diag(s) V^T gives Sigma = U diag(s)^2 U^T; a column of U is
    negated where det U < 0 (that leaves U diag(s)^2 U^T unchanged) to make R proper."""
    U, s, _ = np.linalg.svd(M)
    neg = np.linalg.det(U) < 0
    U[neg, :, 2] *= -1
    return s, rotmat_to_quat(U)


# ---------------------------------------------------------------------------- read / write
def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _sorted_props(names: list[str], prefix: str) -> list[str]:
    pat = re.compile(re.escape(prefix) + r"(\d+)$")
    found = [(int(m.group(1)), n) for n in names if (m := pat.match(n))]
    return [n for _, n in sorted(found)]


def read_gs_ply(path: str | os.PathLike, min_opacity: float | None = None) -> Gaussians:
    """Read an INRIA/3DGS PLY into activated :class:`Gaussians` (see module docstring).

    ``min_opacity``: drop splats whose activated opacity is below it (floaters, nearly
    transparent splats). Raises :class:`SceneError` naming the field for missing attributes,
    non-finite values, zero quaternions, a truncated file or no splat left.
    """
    path = str(path)
    h = read_ply_header(path)
    if not is_gs_ply(h):
        v = h.element("vertex")
        have = v.names if v is not None else []
        missing = [n for n in _GS_REQUIRED if n not in have]
        raise SceneError(path, "vertex", f"3DGS splat attributes {_GS_REQUIRED}", f"missing {missing}")
    d = read_ply_vertices(path, h)
    names = list(d)
    G = len(d["x"])
    if G == 0:
        raise SceneError(path, "vertex", "at least 1 splat", "0")

    def stack(cols, field, what):
        a = np.stack([np.asarray(d[c], np.float64) for c in cols], 1)
        bad = ~np.isfinite(a).all(1)
        if bad.any():
            raise SceneError(path, field, f"finite {what}", f"{int(bad.sum())} splats with NaN/inf")
        return a

    centres = stack(["x", "y", "z"], "x,y,z", "centres (m)")
    log_s = stack(["scale_0", "scale_1", "scale_2"], "scale_0..2", "log scales (log m)")
    with np.errstate(over="ignore"):  # an overflow is reported below as a SceneError, not a warning
        scales = np.exp(log_s)
    if not (np.isfinite(scales).all() and (scales > 0).all()):
        raise SceneError(path, "scale_0..2", "log scales whose exp is a positive finite length (m)",
                         f"max {log_s.max():.3g}")
    q = stack(["rot_0", "rot_1", "rot_2", "rot_3"], "rot_0..3", "quaternions wxyz")
    qn = np.linalg.norm(q, axis=1)
    if (qn <= 1e-12).any():
        raise SceneError(path, "rot_0..3", "non-zero quaternions wxyz", f"{int((qn <= 1e-12).sum())} zero")
    rotations = q / qn[:, None]
    logit = stack(["opacity"], "opacity", "opacity logits")[:, 0]
    opacities = _sigmoid(logit)
    dc = _sorted_props(names, "f_dc_")
    if len(dc) >= 3:
        f_dc = stack(dc[:3], "f_dc_0..2", "SH DC coefficients")
        colours = np.clip(0.5 + SH_C0 * f_dc, 0.0, 1.0)
    elif all(c in d for c in ("red", "green", "blue")):
        colours = stack(["red", "green", "blue"], "red,green,blue", "colours") / 255.0
    else:
        colours = np.full((G, 3), 0.5)
    rest = _sorted_props(names, "f_rest_")
    sh_rest = stack(rest, "f_rest_*", "SH coefficients") if rest else None

    keep = slice(None)
    if min_opacity is not None:
        keep = opacities >= float(min_opacity)
        if not keep.any():
            raise SceneError(path, "opacity", f"at least one splat with opacity >= {min_opacity}",
                             f"max opacity {opacities.max():.3g}")
    scales, rotations = scales[keep], rotations[keep]
    return Gaussians(
        centres=centres[keep],
        covariances=covariance(scales, rotations),
        opacities=opacities[keep],
        colours=colours[keep],
        scales=scales,
        rotations=rotations,
        sh_rest=None if sh_rest is None else sh_rest[keep],
        sh_dc=f_dc[keep] if len(dc) >= 3 else None,
    )


def _consistent_scales_rotations(g: Gaussians) -> tuple[np.ndarray, np.ndarray]:
    """Scales/rotations to write: ``g.scales``/``g.rotations`` if they reproduce
    ``g.covariances``, else a factorisation of the covariances (eigen-decomposition)."""
    cov = np.asarray(g.covariances, float)
    s = np.asarray(g.scales, float)
    q = np.asarray(g.rotations, float)
    if s.shape == (len(cov), 3) and q.shape == (len(cov), 4) and np.all(np.linalg.norm(q, axis=1) > 0):
        ref = covariance(s, q)
        tol = 1e-6 * np.abs(cov).max(axis=(1, 2)) + 1e-30
        if np.all(np.abs(ref - cov).max(axis=(1, 2)) <= tol):
            return s, q / np.linalg.norm(q, axis=1, keepdims=True)
    lam, V = np.linalg.eigh(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    lam = np.maximum(lam, 0.0)
    # Sigma = V diag(lam) V^T = M M^T with M = V diag(sqrt lam)
    return _factor_covariance(V * np.sqrt(lam)[:, None, :])


def _check_gaussians(path, g: Gaussians) -> int:
    G = len(np.asarray(g.centres))
    for name, arr, shape in [("centres", g.centres, (G, 3)), ("covariances", g.covariances, (G, 3, 3)),
                             ("opacities", g.opacities, (G,)), ("colours", g.colours, (G, 3))]:
        a = np.asarray(arr, float)
        if a.shape != shape:
            raise SceneError(path, f"gaussians.{name}", f"shape {shape}", f"shape {a.shape}")
        if not np.isfinite(a).all():
            raise SceneError(path, f"gaussians.{name}", "finite values")
    return G


def _sh_dc(g: Gaussians) -> np.ndarray:
    """f_dc (G,3) to write: ``g.sh_dc`` (the values read) where they still give ``g.colours``
    (an edited colour wins), else (colour - 0.5) / C0."""
    col = np.asarray(g.colours, float)
    f_dc = (col - 0.5) / SH_C0
    if g.sh_dc is not None and np.shape(g.sh_dc) == col.shape:
        raw = np.asarray(g.sh_dc, float)
        same = (np.abs(np.clip(0.5 + SH_C0 * raw, 0.0, 1.0) - col) <= 1e-6).all(1)
        f_dc[same] = raw[same]
    return f_dc


def write_gs_ply(path: str | os.PathLike, g: Gaussians) -> None:
    """Write ``g`` as a binary little-endian INRIA/3DGS PLY, atomically (inverse of
    :func:`read_gs_ply`). Scales/rotations are re-derived from the covariances when they
    disagree (e.g. a hand-edited covariance). Without ``sh_rest`` 45 zero f_rest columns
    are written (degree 3, what the INRIA viewer expects)."""
    path = str(path)
    G = _check_gaussians(path, g)
    scales, rot = _consistent_scales_rotations(g)
    sh = np.zeros((G, 45)) if g.sh_rest is None else np.asarray(g.sh_rest, float).reshape(G, -1)
    K = sh.shape[1]
    p = np.clip(np.asarray(g.opacities, float), 1e-7, 1 - 1e-7)
    cols = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(K)]
            + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"])
    arr = np.empty(G, dtype=np.dtype([(c, "<f4") for c in cols]))
    c = np.asarray(g.centres, float)
    for i, n in enumerate("xyz"):
        arr[n] = c[:, i]
    for n in ("nx", "ny", "nz"):
        arr[n] = 0.0
    f_dc = _sh_dc(g)
    for i in range(3):
        arr[f"f_dc_{i}"] = f_dc[:, i]
    for i in range(K):
        arr[f"f_rest_{i}"] = sh[:, i]
    arr["opacity"] = np.log(p / (1 - p))
    ls = np.log(np.maximum(scales, 1e-30))
    for i in range(3):
        arr[f"scale_{i}"] = ls[:, i]
    for i in range(4):
        arr[f"rot_{i}"] = rot[:, i]
    header = "ply\nformat binary_little_endian 1.0\ncomment gdgen 3DGS export (SI units, z up)\n"
    header += f"element vertex {G}\n" + "".join(f"property float {c}\n" for c in cols) + "end_header\n"
    tmp, commit = atomic_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(arr.tobytes())
        commit()
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ---------------------------------------------------------------------------- construction
def gaussians_from_points(points: np.ndarray, colours: np.ndarray | None = None, scale=None,
                          opacity: float = 0.95) -> Gaussians:
    """Isotropic splats centred on ``points`` (G,3) m (for generated scenes).

    colours (G,3) or (3,) in [0,1] (default light grey); scale: std-dev (m), a float or (G,)
    (default half the median nearest-neighbour spacing, so neighbouring splats overlap a bit);
    opacity in (0,1).
    """
    pts = np.asarray(points, float).reshape(-1, 3)
    G = len(pts)
    if scale is None:
        h = median_spacing(pts)
        scale = 0.5 * h if np.isfinite(h) else 1e-3
    s = np.broadcast_to(np.asarray(scale, float).reshape(-1, 1) if np.ndim(scale) else float(scale), (G, 3)).copy()
    if colours is None:
        colours = (0.7, 0.7, 0.7)
    col = np.broadcast_to(np.asarray(colours, float), (G, 3)).copy()
    rot = np.tile([1.0, 0.0, 0.0, 0.0], (G, 1))
    return Gaussians(centres=pts.copy(), covariances=covariance(s, rot), opacities=np.full(G, float(opacity)),
                     colours=np.clip(col, 0, 1), scales=s, rotations=rot, sh_rest=None)


def transform_gaussians(g: Gaussians, centres_new: np.ndarray, F: np.ndarray | None = None) -> Gaussians:
    """Deformed splats: centres -> ``centres_new`` (G,3) m and Sigma' = F Sigma F^T with the
    local deformation gradient F (G,3,3) or (3,3) (None: identity, a pure translation).

    Scales/rotations are updated consistently: with M = F R S, Sigma' = M M^T and the SVD
    M = U diag(s) V^T gives R' = U (made proper), S' = diag(s). View-dependent SH (``sh_rest``)
    is copied, not rotated; opacities, colours and the raw SH DC terms are copied.
    """
    c = np.asarray(centres_new, float)
    G = len(np.asarray(g.centres))
    if c.shape != (G, 3):
        raise ValueError(f"transform_gaussians: centres_new shape {c.shape}, expected {(G, 3)}")
    if F is None:
        return Gaussians(c.copy(), np.array(g.covariances, float), np.array(g.opacities), np.array(g.colours),
                         np.array(g.scales, float), np.array(g.rotations, float),
                         None if g.sh_rest is None else np.array(g.sh_rest),
                         None if g.sh_dc is None else np.array(g.sh_dc))
    F = np.broadcast_to(np.asarray(F, float), (G, 3, 3))
    M = F @ (quat_to_rotmat(g.rotations) * np.asarray(g.scales, float)[:, None, :])
    s, q = _factor_covariance(M)
    return Gaussians(centres=c.copy(), covariances=M @ np.swapaxes(M, 1, 2), opacities=np.array(g.opacities),
                     colours=np.array(g.colours), scales=s, rotations=q,
                     sh_rest=None if g.sh_rest is None else np.array(g.sh_rest),
                     sh_dc=None if g.sh_dc is None else np.array(g.sh_dc))


def write_gs_ply_sequence(directory: str | os.PathLike, g: Gaussians, centres: np.ndarray,
                          F: np.ndarray | None = None, *, prefix: str = "frame_") -> list[str]:
    """Write T deformed splat PLYs ``directory/{prefix}{t:05d}.ply``.

    centres (T,G,3) m; F (T,G,3,3) deformation gradients w.r.t. the rest splats ``g``
    (None: translation only). Returns the written paths.
    """
    c = np.asarray(centres, float)
    if c.ndim != 3 or c.shape[1:] != (len(g.centres), 3):
        raise ValueError(f"write_gs_ply_sequence: centres shape {c.shape}, expected (T,{len(g.centres)},3)")
    if F is not None and np.shape(F)[:2] != c.shape[:2]:
        raise ValueError(f"write_gs_ply_sequence: F shape {np.shape(F)}, expected (T,G,3,3)")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    out = []
    for t in range(len(c)):
        p = str(d / f"{prefix}{t:05d}.ply")
        write_gs_ply(p, transform_gaussians(g, c[t], None if F is None else F[t]))
        out.append(p)
    return out


def attach_splats(scene, ply_path) -> None:
    """Set ``scene.gaussians`` from the 3DGS PLY at ``ply_path``; its splat centres must equal
    the scene's rest points (to 1e-6 m), else a :class:`SceneError` naming the PLY."""
    g = read_gs_ply(ply_path)
    if g.centres.shape != scene.rest_points.shape or np.abs(g.centres - scene.rest_points).max() > 1e-6:
        raise SceneError(str(ply_path), "x/y/z", f"splat centres equal to the rest points ({scene.n_points} points)",
                         f"{len(g.centres)} splats")
    scene.gaussians = g
