"""A JSON-serialisable summary of a scene (what ``trackref3d scene info`` prints)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, SceneFormatError
from trackref3d.scene.scene import Scene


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
    cams = [v.camera for v in views] or scene.unposed_cameras
    out["resolutions"] = [
        {"width": w, "height": h, "views": n} for (w, h), n in sorted(Counter((c.width, c.height) for c in cams).items())
    ]
    out["camera_models"] = dict(sorted(Counter(c.model for c in cams).items()))
    if cams:
        fx = np.array([c.fx for c in cams])
        fy = np.array([c.fy for c in cams])
        out["focal_px"] = {"fx": [float(fx.min()), float(fx.max())], "fy": [float(fy.min()), float(fy.max())]}
    if scene.unposed_cameras:
        out["unposed_cameras"] = len(scene.unposed_cameras)

    if views:
        centers = np.stack([c.center for c in scene.cameras])
        forwards = np.stack([c.forward for c in scene.cameras])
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
        out["capture"] = geo

    if check_images:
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

    g = scene.gaussians
    if g is not None:
        lo, hi = g.bounds()
        op = g.opacities
        out["gaussians"] = {
            "uri": scene.gaussians_uri,
            "count": len(g),
            "sh_degree": g.sh_degree,
            "bounds_min": lo.tolist(),
            "bounds_max": hi.tolist(),
            "opacity_mean": float(op.mean()),
            "scale_median": float(g.scales.median()),
        }
        if views:
            # Share of Gaussian centres visible in at least one view: a frame-mismatch check.
            visible = np.zeros(len(g), dtype=bool)
            means = g.means.double().numpy()
            for c in scene.cameras:
                uv, z = c.project(means)
                visible |= c.in_image(uv, z)
            out["gaussians"]["visible_in_some_view"] = float(visible.mean())
            if visible.mean() < 0.5:
                warnings.append(
                    f"only {visible.mean():.0%} of the Gaussians project into any view: "
                    "the model and the cameras may not share a coordinate frame"
                )
    elif scene.gaussians_uri:
        out["gaussians"] = {"uri": scene.gaussians_uri, "loaded": False}
    out["warnings"] = warnings
    return out
