"""A JSON-serialisable summary of a scene (what ``trackref3d scene info`` prints)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, SceneFormatError
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud
from trackref3d.scene.scene import Scene, View


def look_at_point(centers: np.ndarray, forwards: np.ndarray) -> np.ndarray | None:
    """(3,) least-squares point nearest to all optical axes, or None if they are (near) parallel.

    Minimises sum_i |(I - d_i d_i^T)(p - c_i)|^2 over p for centres c_i (N, 3) and unit
    viewing directions d_i (N, 3).
    """
    if len(centers) < 2:
        return None
    eye = np.eye(3)
    projectors = eye[None] - forwards[:, :, None] * forwards[:, None, :]
    a = projectors.sum(axis=0)
    b = np.einsum("nij,nj->i", projectors, centers)
    if np.linalg.cond(a) > 1e8:
        return None
    return np.linalg.solve(a, b)


def summarize(scene: Scene, *, check_images: bool = True, progress: Callable[[int, int], None] | None = None) -> dict:
    """Views, resolutions, camera models, masks, capture geometry, Gaussians and warnings.

    With ``check_images`` every image header is read: an unreadable image raises
    SceneFormatError, a size that disagrees with its camera becomes a warning.
    ``progress(done, total)`` is called after each image header.
    """
    warnings = list(scene.warnings)
    views = scene.views
    out: dict = {
        "scene_id": scene.scene_id,
        "uri": scene.uri,
        "format": scene.source_format,
        "views": len(views),
        "views_with_images": sum(v.image_uri is not None for v in views),
        "views_with_masks": sum(v.mask_uri is not None for v in views),
    }
    out.update(_camera_summary([v.camera for v in views] or scene.unposed_cameras))
    if scene.unposed_cameras:
        out["unposed_cameras"] = len(scene.unposed_cameras)
    if views:
        out["capture"] = _capture_geometry(scene.cameras)
    if check_images:
        warnings += _image_size_warnings(views, progress)
    g = scene.gaussians
    if g is not None:
        out["gaussians"] = _gaussians_summary(g, scene.gaussians_uri)
        if views:
            visible = _visible_share(g, scene.cameras)
            out["gaussians"]["visible_in_some_view"] = visible
            if visible < 0.5:
                warnings.append(
                    f"only {visible:.0%} of the Gaussians project into any view: "
                    "the model and the cameras may not share a coordinate frame"
                )
    elif scene.gaussians_uri:
        out["gaussians"] = {"uri": scene.gaussians_uri, "loaded": False}
    out["warnings"] = warnings
    return out


def _camera_summary(cams: Sequence[Camera]) -> dict:
    """``resolutions`` (each ``width x height`` with its number of cameras, sorted), ``camera_models``
    (model -> count, sorted) and, when there are cameras, ``focal_px``: the [min, max] of fx and of
    fy in pixels."""
    out: dict = {
        "resolutions": [
            {"width": w, "height": h, "views": n} for (w, h), n in sorted(Counter((c.width, c.height) for c in cams).items())
        ],
        "camera_models": dict(sorted(Counter(c.model for c in cams).items())),
    }
    if cams:
        fx = np.array([c.fx for c in cams])
        fy = np.array([c.fy for c in cams])
        out["focal_px"] = {"fx": [float(fx.min()), float(fx.max())], "fy": [float(fy.min()), float(fy.max())]}
    return out


def _capture_geometry(cameras: Sequence[Camera]) -> dict:
    """The bounding box of the (at least one) camera centres, world units, and, when the optical axes
    meet (:func:`look_at_point`), that point, the [min, max] distance to it and the smallest cosine
    between a camera's axis and its direction to the point."""
    centers = np.stack([c.center for c in cameras])
    forwards = np.stack([c.forward for c in cameras])
    target = look_at_point(centers, forwards)
    geo: dict = {
        "camera_centers_min": centers.min(axis=0).tolist(),
        "camera_centers_max": centers.max(axis=0).tolist(),
    }
    if target is not None:
        to_target = target[None] - centers
        dist = np.linalg.norm(to_target, axis=1)
        cos = np.einsum("ij,ij->i", forwards, to_target) / np.maximum(dist, 1e-12)
        geo["look_at_point"] = target.tolist()
        geo["distance_to_look_at"] = [float(dist.min()), float(dist.max())]
        geo["min_cos_axis_to_look_at"] = float(cos.min())
    return geo


def _image_size_warnings(views: Sequence[View], progress: Callable[[int, int], None] | None) -> list[str]:
    """Reads every view's image header: a warning per image whose size is not its camera's.

    Raises SceneFormatError naming an unreadable image; calls ``progress(done, total)`` per view.
    """
    warnings = []
    for done, v in enumerate(views, start=1):
        if progress is not None:
            progress(done, len(views))
        if v.image_uri is None:
            continue
        try:
            w, h = storage.read_image_size(v.image_uri)
        except FormatError as exc:
            raise SceneFormatError(v.image_uri, exc.problem) from exc
        if (w, h) != (v.camera.width, v.camera.height):
            warnings.append(f"view {v.view_id}: image is {w}x{h} but its camera says {v.camera.width}x{v.camera.height}")
    return warnings


def _gaussians_summary(g: GaussianCloud, uri: str | None) -> dict:
    """The model's location, count, SH degree, bounds of the centres (world units), mean opacity and
    median scale."""
    lo, hi = g.bounds()
    return {
        "uri": uri,
        "count": len(g),
        "sh_degree": g.sh_degree,
        "bounds_min": lo.tolist(),
        "bounds_max": hi.tolist(),
        "opacity_mean": float(g.opacities.mean()),
        "scale_median": float(g.scales.median()),
    }


def _visible_share(g: GaussianCloud, cameras: Sequence[Camera]) -> float:
    """Share of the Gaussian centres that project into at least one of ``cameras`` (in front of it,
    inside its image): a check that the model and the cameras share a coordinate frame."""
    visible = np.zeros(len(g), dtype=bool)
    means = g.means.double().numpy()
    for c in cameras:
        uv, z = c.project(means)
        visible |= c.in_image(uv, z)
    return float(visible.mean())
