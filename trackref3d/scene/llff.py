"""LLFF captures: ``poses_bounds.npy`` beside an ``images/`` folder.

Source convention (Fyusion/LLFF, "Using your own poses without running COLMAP"): an
``(N, 17)`` array, one row per image in **sorted file-name order**. ``row[:15]`` reshaped
to ``(3, 5)`` holds a camera-to-world ``[R | c]`` whose rotation columns are the camera's
**[down, right, backwards]** axes in world coordinates, then ``[height, width, focal]``;
``row[15:17]`` are the near/far depth bounds. LLFF assumes ``fx = fy = focal`` and a
centred principal point.

Conversion: OpenCV camera axes [right, down, forward] = ``[R[:, 1], R[:, 0], -R[:, 2]]``;
when the images on disk are a resized copy (``images_4/`` style, or any size differing from
``hwf``), the intrinsics are scaled to the image size. Masks: ``masks/`` paired by file stem.
"""

from __future__ import annotations

import io
import posixpath

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, SceneFormatError
from trackref3d.scene.camera import Camera, check_rigid, rigid_inverse
from trackref3d.scene.transforms import FrameRecord

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


def list_images(directory: str) -> list[str]:
    """Image file names in ``directory``, sorted (hidden files skipped)."""
    return [n for n in storage.list_dir(directory) if n.lower().endswith(IMAGE_SUFFIXES) and not n.startswith(".")]


def _pick_images_dir(root: str, n_poses: int) -> str:
    """``images`` if present, else the highest-resolution ``images_<factor>`` folder holding
    one image per pose (LLFF ships downsampled copies as images_4, images_8, ...)."""
    names = storage.list_dir(root)
    if "images" in names:
        return "images"
    factors = sorted(int(n[7:]) for n in names if n.startswith("images_") and n[7:].isdigit())
    for f in factors:
        if len(list_images(storage.join(root, f"images_{f}"))) == n_poses:
            return f"images_{f}"
    return "images"


def read_llff(root: str, *, images_dir: str | None = None) -> tuple[list[FrameRecord], list[str]]:
    """Parse ``root/poses_bounds.npy`` and pair it with ``root/images_dir`` (default:
    ``images/``, else an ``images_<factor>/`` folder with one image per pose)."""
    uri = storage.join(root, "poses_bounds.npy")
    try:
        arr = np.load(io.BytesIO(storage.read_bytes(uri)), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise SceneFormatError(uri, f"not a readable .npy array ({exc})") from exc
    if arr.ndim != 2 or arr.shape[1] != 17:
        raise SceneFormatError(uri, f"expected shape (N, 17), got {arr.shape}")
    if arr.shape[0] == 0:
        raise SceneFormatError(uri, "holds no poses")
    if not np.all(np.isfinite(arr)):
        raise SceneFormatError(uri, "contains NaN or infinite values")
    images_dir = images_dir or _pick_images_dir(root, arr.shape[0])
    image_root = storage.join(root, images_dir)
    if not storage.is_dir(image_root):
        raise SceneFormatError(uri, f"no '{images_dir}/' folder beside it")
    names = list_images(image_root)
    if len(names) != arr.shape[0]:
        raise SceneFormatError(
            uri, f"{arr.shape[0]} poses but {len(names)} images in {images_dir}/: LLFF pairs them one to one in sorted order"
        )
    mask_root = storage.join(root, "masks")
    masks = {}
    if storage.is_dir(mask_root):
        masks = {posixpath.splitext(n)[0]: n for n in list_images(mask_root)}

    # Image size from the first image: LLFF folders hold one resolution.
    first = storage.join(image_root, names[0])
    try:
        img_w, img_h = storage.read_image_size(first)
    except FormatError as exc:
        raise SceneFormatError(first, exc.problem) from exc

    warnings: list[str] = []
    records = []
    for i, (row, name) in enumerate(zip(arr, names)):
        pose = row[:15].reshape(3, 5)
        h, w, f = pose[:, 4]
        if h <= 0 or w <= 0 or f <= 0:
            raise SceneFormatError(uri, f"row {i} ({name}): invalid [height, width, focal] = {[h, w, f]}")
        sx, sy = img_w / w, img_h / h
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise SceneFormatError(
                first,
                f"image is {img_w}x{img_h} but row {i} says {w:g}x{h:g}: aspect ratios differ, so it is no resize of the posed image",
            )
        down, right, back, centre = pose[:, 0], pose[:, 1], pose[:, 2], pose[:, 3]
        c2w = np.eye(4)
        c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, down, -back, centre
        c2w = check_rigid(c2w, uri, f"row {i} ({name}) pose")
        cam = Camera(f * sx, f * sy, img_w / 2, img_h / 2, img_w, img_h, rigid_inverse(c2w))
        stem = posixpath.splitext(name)[0]
        mask = storage.join(mask_root, masks[stem]) if stem in masks else None
        records.append(
            FrameRecord(stem, cam, storage.join(image_root, name), mask, {"near": float(row[15]), "far": float(row[16])})
        )
    if masks and len(masks) != len(names):
        missing = [r.view_id for r in records if r.mask_uri is None]
        warnings.append(
            f"masks/ has {len(masks)} masks for {len(names)} images (no mask for {', '.join(missing[:5])}{'...' if len(missing) > 5 else ''})"
        )
    return records, warnings
