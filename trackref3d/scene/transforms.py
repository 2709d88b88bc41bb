"""``transforms.json`` captures (instant-ngp and nerfstudio variants).

Source convention: each frame's ``transform_matrix`` is **camera-to-world** with OpenGL /
NeRF camera axes (x right, y up, z backward: the camera looks along -z). It becomes an
OpenCV world-to-camera matrix by ``w2c = inverse(c2w @ diag(1, -1, -1, 1))``. The world
frame is kept as it is: instant-ngp's own load-time scale/offset (``scale``, ``offset``,
``aabb_scale``) and nerfstudio's ``applied_transform`` are not applied, so poses stay in the
frame the file states (for a COLMAP-derived capture that is ``colmap2nerf``'s frame).

Intrinsics: ``fl_x, fl_y, cx, cy, w, h`` globally or per frame (per-frame values win);
``camera_angle_x/_y`` stand in for missing focal lengths; ``cx, cy`` default to the image
centre; ``w, h`` default to the image's own size. Distortion keys ``k1 k2 k3 k4 p1 p2``:
with ``camera_model: OPENCV_FISHEYE`` they are fisheye ``k1..k4``; otherwise ``k1 k2 p1 p2``
(and ``k3`` as OpenCV's third radial term, giving FULL_OPENCV). Masks: nerfstudio's
per-frame ``mask_path``.
"""

from __future__ import annotations

import functools
import json
import math
import posixpath
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, SceneFormatError
from trackref3d.scene.camera import OPENGL_TO_OPENCV, Camera, check_rigid, rigid_inverse

_INTRINSIC_KEYS = (
    "fl_x",
    "fl_y",
    "cx",
    "cy",
    "w",
    "h",
    "camera_angle_x",
    "camera_angle_y",
    "k1",
    "k2",
    "k3",
    "k4",
    "p1",
    "p2",
    "camera_model",
)
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


@dataclass
class FrameRecord:
    """One view as a reader found it, before images are checked.

    ``camera`` is None when the source gives no image size; then ``camera_for_size(w, h)``
    builds it once the image header has been read.
    """

    view_id: str
    camera: Camera | None
    image_uri: str
    mask_uri: str | None = None
    metadata: dict = field(default_factory=dict)
    camera_for_size: Callable[[int, int], Camera] | None = None


def opengl_c2w_to_opencv_w2c(c2w: np.ndarray) -> np.ndarray:
    """World-to-camera (OpenCV axes) from a camera-to-world matrix with OpenGL axes."""
    return rigid_inverse(c2w @ OPENGL_TO_OPENCV)


def opencv_w2c_to_opengl_c2w(w2c: np.ndarray) -> np.ndarray:
    return rigid_inverse(w2c) @ OPENGL_TO_OPENCV


def _resolve_image(root: str, rel: str) -> str:
    uri = storage.join(root, *posixpath.normpath(rel).split("/"))
    if posixpath.splitext(rel)[1] == "" and not storage.exists(uri):
        # NeRF-synthetic style paths omit the extension ("./train/r_0").
        for ext in _IMAGE_EXTENSIONS:
            if storage.exists(uri + ext):
                return uri + ext
    return uri


def view_ids(paths: list[str]) -> list[str]:
    """File stems, or the relative paths without extension where stems collide."""
    stems = [posixpath.splitext(posixpath.basename(p))[0] for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [posixpath.splitext(posixpath.normpath(p))[0] for p in paths]


def _intrinsics(params: dict, width: int, height: int, where: str, frame_no: int) -> tuple[float, float, float, float]:
    def num(key):
        v = params.get(key)
        if v is None:
            return None
        try:
            v = float(v)
        except (TypeError, ValueError):
            raise SceneFormatError(where, f"frame {frame_no}: '{key}' is not a number ({v!r})") from None
        if not math.isfinite(v):
            raise SceneFormatError(where, f"frame {frame_no}: '{key}' is not finite")
        return v

    fx, fy = num("fl_x"), num("fl_y")
    ax, ay = num("camera_angle_x"), num("camera_angle_y")
    if fx is None and ax is not None:
        fx = 0.5 * width / math.tan(0.5 * ax)
    if fy is None and ay is not None:
        fy = 0.5 * height / math.tan(0.5 * ay)
    if fx is None and fy is None:
        raise SceneFormatError(where, f"frame {frame_no}: no focal length (need fl_x/fl_y or camera_angle_x)")
    fx = fy if fx is None else fx
    fy = fx if fy is None else fy
    if fx <= 0 or fy <= 0:
        raise SceneFormatError(where, f"frame {frame_no}: focal length must be positive, got {fx}, {fy}")
    cx = num("cx")
    cy = num("cy")
    return fx, fy, width / 2 if cx is None else cx, height / 2 if cy is None else cy


def _distortion(params: dict) -> tuple[str, tuple[float, ...]]:
    k = {key: float(params.get(key, 0.0) or 0.0) for key in ("k1", "k2", "k3", "k4", "p1", "p2")}
    if str(params.get("camera_model", "")).upper() == "OPENCV_FISHEYE":
        return "OPENCV_FISHEYE", (k["k1"], k["k2"], k["k3"], k["k4"])
    if k["k3"] != 0.0:
        return "FULL_OPENCV", (k["k1"], k["k2"], k["p1"], k["p2"], k["k3"], 0.0, 0.0, 0.0)
    if any(k[n] != 0.0 for n in ("k1", "k2", "p1", "p2")):
        return "OPENCV", (k["k1"], k["k2"], k["p1"], k["p2"])
    return "PINHOLE", ()


def read_transforms(uri: str) -> tuple[list[FrameRecord], list[str]]:
    """Parse a ``transforms.json``; returns the frames (in file order) and warnings."""
    try:
        meta = json.loads(storage.read_text(uri))
    except json.JSONDecodeError as exc:
        raise SceneFormatError(uri, f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc
    except FormatError as exc:
        raise SceneFormatError(uri, exc.problem) from exc
    if not isinstance(meta, dict):
        raise SceneFormatError(uri, "top level must be a JSON object")
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise SceneFormatError(uri, "no frames: 'frames' is missing or empty")
    camera_model = str(meta.get("camera_model", "OPENCV")).upper()
    if camera_model not in ("OPENCV", "OPENCV_FISHEYE", "PINHOLE", "PERSPECTIVE"):
        raise SceneFormatError(uri, f"unsupported camera_model {camera_model!r} (supported: OPENCV, OPENCV_FISHEYE)")
    root = storage.parent(uri)
    global_params = {k: meta[k] for k in _INTRINSIC_KEYS if k in meta}
    warnings: list[str] = []

    rels = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise SceneFormatError(uri, f"frame {i}: needs 'file_path' and 'transform_matrix'")
        if not isinstance(fr["file_path"], str) or not fr["file_path"]:
            raise SceneFormatError(uri, f"frame {i}: 'file_path' must be a non-empty string")
        rels.append(fr["file_path"])
    ids = view_ids(rels)
    if len(set(ids)) != len(ids):
        raise SceneFormatError(uri, "two frames name the same image file")

    records = []
    for i, (fr, rel, view_id) in enumerate(zip(frames, rels, ids)):
        params = {**global_params, **{k: fr[k] for k in _INTRINSIC_KEYS if k in fr}}
        try:
            c2w = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise SceneFormatError(uri, f"frame {i} ({rel}): transform_matrix is not a numeric matrix") from exc
        c2w = check_rigid(c2w, uri, f"frame {i} ({rel}) transform_matrix")
        w2c = opengl_c2w_to_opencv_w2c(c2w)
        image_uri = _resolve_image(root, rel)
        mask_rel = fr.get("mask_path")
        mask_uri = storage.join(root, *posixpath.normpath(mask_rel).split("/")) if isinstance(mask_rel, str) else None
        extra = {k: v for k, v in fr.items() if k not in ("file_path", "transform_matrix", "mask_path", *_INTRINSIC_KEYS)}
        build = functools.partial(_camera, params, w2c, uri, i)
        if "w" in params and "h" in params:
            records.append(FrameRecord(view_id, build(None, None), image_uri, mask_uri, extra))
        else:
            records.append(FrameRecord(view_id, None, image_uri, mask_uri, extra, camera_for_size=build))
    return records, warnings


def _camera(params: dict, w2c: np.ndarray, where: str, frame_no: int, width: int | None, height: int | None) -> Camera:
    w = params.get("w", width)
    h = params.get("h", height)
    if w is None or h is None:
        raise SceneFormatError(where, f"frame {frame_no}: invalid image size w={w!r}, h={h!r}")
    try:
        w_i, h_i = int(round(float(w))), int(round(float(h)))
    except (TypeError, ValueError):
        raise SceneFormatError(where, f"frame {frame_no}: invalid image size w={w!r}, h={h!r}") from None
    if w_i <= 0 or h_i <= 0:
        raise SceneFormatError(where, f"frame {frame_no}: invalid image size {w_i}x{h_i}")
    fx, fy, cx, cy = _intrinsics(params, w_i, h_i, where, frame_no)
    model, dist = _distortion(params)
    return Camera(fx, fy, cx, cy, w_i, h_i, w2c, model, dist)


def transforms_dict(views: list[tuple[str, Camera]]) -> dict:
    """A nerfstudio-style ``transforms.json`` (per-frame intrinsics) for ``(file_path, Camera)``."""
    frames = []
    for path, cam in views:
        d = cam.distortion_dict
        frame = {
            "file_path": path,
            "fl_x": cam.fx,
            "fl_y": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "w": cam.width,
            "h": cam.height,
            "transform_matrix": opencv_w2c_to_opengl_c2w(cam.world_to_camera).tolist(),
        }
        if cam.model == "OPENCV_FISHEYE":
            frame["camera_model"] = "OPENCV_FISHEYE"
        if cam.model == "FULL_OPENCV":
            if any(d[k] != 0.0 for k in ("k4", "k5", "k6")):
                raise ValueError("transforms.json cannot express FULL_OPENCV's rational terms k4-k6")
            d = {k: d[k] for k in ("k1", "k2", "p1", "p2", "k3")}
        elif cam.model not in ("PINHOLE", "OPENCV", "OPENCV_FISHEYE"):
            raise ValueError(f"transforms.json cannot express camera model {cam.model}")
        frame.update(d)
        frames.append(frame)
    return {"camera_model": "OPENCV", "frames": frames}


def write_transforms(uri: str, views: list[tuple[str, Camera]]) -> None:
    storage.write_json(uri, transforms_dict(views))
