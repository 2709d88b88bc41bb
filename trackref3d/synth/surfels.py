"""Surface samplers that turn shape primitives into flat Gaussians ("surfels").

Every sampler returns a :class:`Surfels` record: points on the surface, unit normals and the
sampling spacing. :func:`to_gaussians` turns surfels into 3DGS parameters: each Gaussian is
a disc in the surface's tangent plane (standard deviation ``0.6 * spacing`` along the
surface, so neighbours overlap and the surface renders closed, and a thin ``normal_scale``
across it), nearly opaque, with its colour in the SH DC term.

Primitives, all in an object's local frame (metres, +z up, resting on z = 0):

- :func:`revolve`: a surface of revolution about +z from a profile polyline of ``(r, z)``
  points (discs, cylinders, cones, bowls, spheres, vases);
- :func:`tube`: a tube of varying radius along a 3D centre line (handles, bananas, stems);
- :func:`box`: the faces of an axis-aligned cuboid (boxes, books, table legs);
- :func:`plane`: a rectangle in a coordinate plane (table top, floor, walls).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from trackref3d.scene.camera import rotmats_to_quats
from trackref3d.scene.gaussians import SH_C0

#: Gaussian standard deviation along the surface, as a fraction of the sampling spacing.
TANGENT_SIGMA = 0.6


@dataclass(frozen=True)
class Surfels:
    """Points sampled on a surface.

    Attributes:
        points: (M, 3) positions, metres.
        normals: (M, 3) unit normals (the sign does not matter: Gaussians are two-sided).
        spacing: (M,) distance to the neighbouring samples, metres.
        part: (M,) int8 part index, for parts coloured differently (0 = the main body).
    """

    points: np.ndarray
    normals: np.ndarray
    spacing: np.ndarray
    part: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @staticmethod
    def concat(items: list[Surfels]) -> Surfels:
        items = [s for s in items if len(s)]
        if not items:
            return Surfels(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int8))
        return Surfels(*(np.concatenate([getattr(s, f) for s in items]) for f in ("points", "normals", "spacing", "part")))

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> Surfels:
        """Rotated by the (3, 3) ``rotation`` then moved by ``translation`` (3,)."""
        return Surfels(self.points @ rotation.T + translation, self.normals @ rotation.T, self.spacing, self.part)


def _surfels(points, normals, spacing, part: int = 0) -> Surfels:
    points = np.asarray(points, np.float64).reshape(-1, 3)
    normals = np.asarray(normals, np.float64).reshape(-1, 3)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    spacing = np.broadcast_to(np.asarray(spacing, np.float64), (len(points),)).copy()
    return Surfels(points, normals, spacing, np.full(len(points), part, np.int8))


def _resample(polyline: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``spacing`` along a polyline (K, D), centred in each step, and unit tangents."""
    seg = np.diff(polyline, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    total = float(lengths.sum())
    n = max(1, int(round(total / spacing)))
    s = (np.arange(n) + 0.5) * total / n
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[idx]) / np.maximum(lengths[idx], 1e-12)
    points = polyline[idx] + t[:, None] * seg[idx]
    tangents = seg[idx] / np.maximum(lengths[idx], 1e-12)[:, None]
    return points, tangents


def revolve(profile, spacing: float, rng: np.random.Generator, *, part: int = 0) -> Surfels:
    """Surface of revolution about +z of a polyline of ``(r, z)`` points (r >= 0), metres."""
    profile = np.asarray(profile, np.float64)
    rz, tangents = _resample(profile, spacing)
    pts, nrm = [], []
    for (r, z), (dr, dz) in zip(rz, tangents):
        count = max(1, int(round(2 * math.pi * r / spacing)))
        phi = (np.arange(count) + rng.random()) * (2 * math.pi / count)
        c, s = np.cos(phi), np.sin(phi)
        pts.append(np.stack([r * c, r * s, np.full(count, z)], axis=1))
        # The profile's normal in the (r, z) plane is (dz, -dr), swept around the axis.
        nrm.append(np.stack([dz * c, dz * s, np.full(count, -dr)], axis=1))
    return _surfels(np.concatenate(pts), np.concatenate(nrm), spacing, part)


def _frames(centre: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangent, normal and binormal (each (K, 3)) along a 3D polyline, without twisting."""
    t = np.gradient(centre, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    normals, binormals = np.zeros_like(t), np.zeros_like(t)
    n = np.cross(ref, t[0])
    for i in range(len(t)):  # parallel transport of the normal
        n = n - np.dot(n, t[i]) * t[i]
        n /= max(np.linalg.norm(n), 1e-12)
        normals[i], binormals[i] = n, np.cross(t[i], n)
    return t, normals, binormals


def tube(centre, radius, spacing: float, rng: np.random.Generator, *, part: int = 0, caps: bool = True) -> Surfels:
    """A tube along the (K, 3) centre line with (K,) radii (or one radius), metres."""
    centre = np.asarray(centre, np.float64)
    radius = np.broadcast_to(np.asarray(radius, np.float64), (len(centre),))
    seg = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n_steps = max(2, int(round(s[-1] / spacing)) + 1)
    s_new = np.linspace(0.0, s[-1], n_steps)
    line = np.stack([np.interp(s_new, s, centre[:, k]) for k in range(3)], axis=1)
    rad = np.interp(s_new, s, radius)
    _, normals, binormals = _frames(line)
    pts, nrm = [], []
    for p, r, n, b in zip(line, rad, normals, binormals):
        count = max(3, int(round(2 * math.pi * r / spacing)))
        phi = (np.arange(count) + rng.random()) * (2 * math.pi / count)
        d = np.cos(phi)[:, None] * n + np.sin(phi)[:, None] * b
        pts.append(p + r * d)
        nrm.append(d)
    out = [_surfels(np.concatenate(pts), np.concatenate(nrm), spacing, part)]
    if caps:
        t = np.gradient(line, axis=0)
        for end, sign in ((0, -1.0), (-1, 1.0)):
            out.append(_disc(line[end], sign * t[end], rad[end], spacing, rng, part))
    return Surfels.concat(out)


def _disc(centre: np.ndarray, normal: np.ndarray, radius: float, spacing: float, rng, part: int) -> Surfels:
    normal = normal / max(np.linalg.norm(normal), 1e-12)
    ref = np.array([1.0, 0.0, 0.0]) if abs(normal[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(normal, ref)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    pts = [centre[None]]
    for r in np.arange(spacing, radius + 1e-9, spacing):
        count = max(3, int(round(2 * math.pi * r / spacing)))
        phi = (np.arange(count) + rng.random()) * (2 * math.pi / count)
        pts.append(centre + r * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
    p = np.concatenate(pts)
    return _surfels(p, np.broadcast_to(normal, p.shape), spacing, part)


def plane(origin, u_axis, v_axis, spacing: float, rng: np.random.Generator, *, part: int = 0, jitter: float = 0.3) -> Surfels:
    """A rectangle ``origin + a * u_axis + b * v_axis`` for a, b in [0, 1], sampled on a jittered grid."""
    origin, u_axis, v_axis = (np.asarray(x, np.float64) for x in (origin, u_axis, v_axis))
    nu = max(1, int(round(np.linalg.norm(u_axis) / spacing)))
    nv = max(1, int(round(np.linalg.norm(v_axis) / spacing)))
    a, b = np.meshgrid((np.arange(nu) + 0.5) / nu, (np.arange(nv) + 0.5) / nv, indexing="ij")
    a = a.ravel() + rng.uniform(-jitter, jitter, a.size) / nu
    b = b.ravel() + rng.uniform(-jitter, jitter, b.size) / nv
    pts = origin + a[:, None] * u_axis + b[:, None] * v_axis
    normal = np.cross(u_axis, v_axis)
    return _surfels(pts, np.broadcast_to(normal, pts.shape), spacing, part)


def box(size, spacing: float, rng: np.random.Generator, *, bottom: bool = False, parts: dict[str, int] | None = None) -> Surfels:
    """The faces of a cuboid of ``size`` (sx, sy, sz) centred on the z axis and resting on z = 0.

    ``parts`` maps face names (``top``, ``bottom``, ``+x``, ``-x``, ``+y``, ``-y``) to part
    indices (default 0); the bottom face is left out unless ``bottom``.
    """
    sx, sy, sz = (float(v) for v in size)
    parts = parts or {}
    x0, y0 = -sx / 2, -sy / 2
    faces = {
        "top": ((x0, y0, sz), (sx, 0, 0), (0, sy, 0)),
        "bottom": ((x0, y0, 0.0), (sx, 0, 0), (0, sy, 0)),
        "-x": ((x0, y0, 0.0), (0, sy, 0), (0, 0, sz)),
        "+x": ((-x0, y0, 0.0), (0, sy, 0), (0, 0, sz)),
        "-y": ((x0, y0, 0.0), (sx, 0, 0), (0, 0, sz)),
        "+y": ((x0, -y0, 0.0), (sx, 0, 0), (0, 0, sz)),
    }
    if not bottom:
        del faces["bottom"]
    return Surfels.concat([plane(o, u, v, spacing, rng, part=parts.get(k, 0)) for k, (o, u, v) in faces.items()])


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def normals_to_quats(normals: np.ndarray) -> np.ndarray:
    """(M, 4) unit quaternions ``(w, x, y, z)`` of rotations taking +z to each (M, 3) normal."""
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    ref = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    t1 = np.cross(ref, n)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    r = np.stack([t1, t2, n], axis=2)  # columns: the local x, y, z axes
    return rotmats_to_quats(r)


def shade(rgb: np.ndarray, normals: np.ndarray, *, ambient: float = 0.62) -> np.ndarray:
    """Colours with baked two-sided Lambertian shading from a fixed light (above, front-left)."""
    light = np.array([-0.35, -0.5, 0.8])
    light /= np.linalg.norm(light)
    lam = np.abs(normals @ light)
    return np.clip(rgb * (ambient + (1.0 - ambient) * lam)[:, None], 0.0, 1.0)


def to_gaussians(
    surfels: Surfels, rgb: np.ndarray, *, opacity: float = 0.95, normal_scale: float = 0.0015
) -> dict[str, np.ndarray]:
    """3DGS parameters (float32 numpy) of surfels with per-surfel ``rgb`` (M, 3) in [0, 1].

    Returns ``means`` (M, 3), ``quats`` (M, 4), ``log_scales`` (M, 3), ``opacity_logits`` (M,)
    and ``sh`` (M, 1, 3) (SH degree 0).
    """
    m = len(surfels)
    tangent = TANGENT_SIGMA * surfels.spacing
    log_scales = np.log(np.stack([tangent, tangent, np.minimum(np.full(m, normal_scale), tangent)], axis=1))
    logit = math.log(opacity / (1.0 - opacity))
    return {
        "means": surfels.points.astype(np.float32),
        "quats": normals_to_quats(surfels.normals).astype(np.float32),
        "log_scales": log_scales.astype(np.float32),
        "opacity_logits": np.full(m, logit, np.float32),
        "sh": ((np.asarray(rgb, np.float64) - 0.5) / SH_C0).astype(np.float32)[:, None, :],
    }
