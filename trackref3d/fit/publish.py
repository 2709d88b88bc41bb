"""A fitted scene published as a complete capture that every command reads as it is.

Layout of ``--out`` (written to a staging folder beside it, then moved into place, ``_SUCCESS`` last:
:func:`trackref3d.storage.publish`)::

    <out>/transforms.json     every view of the input that has an image, its camera at the capture's
                              resolution (nerfstudio convention), ``mask_path`` where it has a mask,
                              its frame metadata, and ``fit_split`` (``train`` or ``held_out``)
    <out>/images/<view><ext>  the input's image files, byte for byte
    <out>/masks/<view><ext>   the input's mask files, byte for byte
    <out>/gaussians.ply       the fitted model (INRIA 3DGS layout)
    <out>/fit.json            the fit report (:func:`trackref3d.fit.api.fit_scene`)
    <out>/_SUCCESS            {"format": "trackref3d.fit", "version", "psnr", "gaussians"}

The views keep their ids (the image file stems), so labels, tracks and fields of the fitted scene
name the same views as the capture's.
"""

from __future__ import annotations

import dataclasses
import json
import posixpath

from trackref3d import storage
from trackref3d.errors import ConfigError, SceneFormatError, StorageError
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud
from trackref3d.scene.ply import ply_bytes
from trackref3d.scene.scene import Scene
from trackref3d.scene.transforms import transforms_dict

FORMAT = "trackref3d.fit"
VERSION = 1
REPORT = "fit.json"
#: Frame key of the published transforms.json naming each view's role in the fit.
SPLIT_KEY = "fit_split"


def check_destination(out_uri: str, scene: Scene, *, overwrite: bool) -> str:
    """The normalised ``out_uri``, after checking that a fit may be published there.

    Raises:
        ConfigError: ``out_uri`` is the input scene's folder, is inside it (the capture would then
            hold a second scene), or holds it.
        StorageError: something that is not a published fit is there (it would be replaced), or a
            published fit is there and ``overwrite`` is not set.
    """
    out = storage.normalize(out_uri).rstrip("/")
    root = storage.normalize(scene.uri).rstrip("/")
    if storage.is_file(root):
        root = storage.parent(root)
    if out == root or root.startswith(out + "/") or out.startswith(root + "/"):
        raise ConfigError(
            out_uri, "--out is the input scene's folder, inside it, or holds it: choose a folder outside the capture"
        )
    if storage.exists(out):
        if not storage.is_published(out) or _marker_format(out) != FORMAT:
            raise StorageError(out_uri, "already exists and is not a published fit: choose a new --out (nothing is replaced)")
        if not overwrite:
            raise StorageError(out_uri, "already holds a published fit (pass --overwrite to replace it)")
    return out


def _marker_format(out: str) -> str | None:
    try:
        marker = storage.read_json(storage.join(out, storage.SUCCESS_MARKER))
    except Exception:  # noqa: BLE001 - an unreadable marker is not ours
        return None
    return marker.get("format") if isinstance(marker, dict) else None


def _transforms_camera(camera: Camera, where: str) -> Camera:
    """``camera`` in a model transforms.json expresses: COLMAP's radial models as OPENCV."""
    if camera.model == "SIMPLE_RADIAL":
        return dataclasses.replace(camera, model="OPENCV", distortion=(camera.distortion[0], 0.0, 0.0, 0.0))
    if camera.model == "RADIAL":
        return dataclasses.replace(camera, model="OPENCV", distortion=(*camera.distortion[:2], 0.0, 0.0))
    if camera.model == "FULL_OPENCV" and any(camera.distortion[5:]):
        raise SceneFormatError(where, "camera model FULL_OPENCV with k4-k6 cannot be written as transforms.json")
    return camera


def _json_safe(metadata: dict) -> dict:
    out = {}
    for k, v in metadata.items():
        try:
            json.dumps(v)
        except (TypeError, ValueError):
            continue
        out[k] = v
    return out


def publish_fit(
    scene: Scene,
    gaussians: GaussianCloud,
    report: dict,
    out: str,
    *,
    held_out: set[str],
    overwrite: bool = False,
) -> None:
    """Publish ``scene``'s views with ``gaussians`` and ``report`` at ``out`` (see the module docstring);
    ``held_out`` names the views the fit did not train on."""
    views = [v for v in scene.views if v.image_uri is not None]
    marker = {"format": FORMAT, "version": VERSION, "psnr": report.get("psnr"), "gaussians": len(gaussians)}
    with storage.publish(out, overwrite=overwrite, marker=marker) as stage:
        entries = []
        for v in views:
            assert v.image_uri is not None
            ext = posixpath.splitext(v.image_uri)[1] or ".png"
            name = f"images/{v.view_id}{ext}"
            storage.write_bytes(stage.path(*name.split("/")), storage.read_bytes(v.image_uri))
            entries.append((name, _transforms_camera(v.camera, v.image_uri)))
        try:
            tf = transforms_dict(entries)
        except ValueError as exc:
            raise SceneFormatError(scene.uri, f"cannot write its cameras as transforms.json: {exc}") from None
        for frame, v in zip(tf["frames"], views):
            extra = {k: val for k, val in _json_safe(v.metadata).items() if k not in frame}
            frame.update(extra)
            frame[SPLIT_KEY] = "held_out" if v.view_id in held_out else "train"
            if v.mask_uri is not None:
                mask = f"masks/{v.view_id}{posixpath.splitext(v.mask_uri)[1] or '.png'}"
                storage.write_bytes(stage.path(*mask.split("/")), storage.read_bytes(v.mask_uri))
                frame["mask_path"] = mask
        storage.write_json(stage.path("transforms.json"), tf)
        storage.write_bytes(stage.path("gaussians.ply"), ply_bytes(gaussians))
        storage.write_json(stage.path(REPORT), report)


def read_report(uri: str) -> dict:
    """The fit report of the published fit at ``uri``; StorageError when none is published there."""
    uri = storage.normalize(uri)
    if not storage.is_published(uri):
        raise StorageError(uri, "no published fit here (no _SUCCESS marker)")
    return storage.read_json(storage.join(uri, REPORT))
