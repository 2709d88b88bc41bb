"""COLMAP sparse models (``cameras``, ``images``, ``points3D``), text and binary.

Source convention: COLMAP stores, per image, the **world-to-camera** rotation as a unit
quaternion ``(qw, qx, qy, qz)`` and translation ``t`` with camera axes x right, y down,
z forward: already this project's OpenCV convention, so poses are used as they are.
Intrinsics are per camera model (``src/colmap/sensor/models.h``); those converted to a
:class:`~trackref3d.scene.camera.Camera` are SIMPLE_PINHOLE (as PINHOLE with fx = fy),
PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV and OPENCV_FISHEYE. Other models are
parsed but rejected with a clear error when a camera is built from them.

The binary layout (little-endian) follows ``src/colmap/scene/reconstruction_io.cc``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from trackref3d import storage
from trackref3d.errors import SceneFormatError
from trackref3d.scene.camera import Camera, check_rigid, quat_to_rotmat, rotmat_to_quat

#: model id -> (name, number of parameters)
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
MODEL_IDS = {name: mid for mid, (name, _) in CAMERA_MODELS.items()}
SUPPORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE")


@dataclass
class ColmapCamera:
    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def to_camera(self, world_to_camera: np.ndarray | None = None, where: str = "cameras") -> Camera:
        """Convert to a :class:`Camera` (identity pose unless given)."""
        p = self.params
        w2c = np.eye(4) if world_to_camera is None else world_to_camera
        if self.model == "SIMPLE_PINHOLE":
            f, cx, cy = p
            return Camera(f, f, cx, cy, self.width, self.height, w2c, "PINHOLE")
        if self.model in ("SIMPLE_RADIAL", "RADIAL"):
            f, cx, cy, *k = p
            return Camera(f, f, cx, cy, self.width, self.height, w2c, self.model, tuple(k))
        if self.model in ("PINHOLE", "OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"):
            fx, fy, cx, cy, *k = p
            return Camera(fx, fy, cx, cy, self.width, self.height, w2c, self.model, tuple(k))
        raise SceneFormatError(
            where,
            f"camera {self.camera_id} uses the camera model {self.model}, which is not supported "
            f"(supported: {', '.join(SUPPORTED_MODELS)})",
        )


@dataclass
class ColmapImage:
    image_id: int
    qvec: np.ndarray  # (4,) w, x, y, z: world-to-camera rotation
    tvec: np.ndarray  # (3,) world-to-camera translation
    camera_id: int
    name: str

    def world_to_camera(self, where: str) -> np.ndarray:
        q = np.asarray(self.qvec, dtype=np.float64)
        if not np.all(np.isfinite(q)) or not np.all(np.isfinite(self.tvec)):
            raise SceneFormatError(where, f"image {self.image_id} ({self.name}) has a NaN/infinite pose")
        n = np.linalg.norm(q)
        if n < 1e-12:
            raise SceneFormatError(where, f"image {self.image_id} ({self.name}) has a zero quaternion")
        m = np.eye(4)
        m[:3, :3] = quat_to_rotmat(q / n)
        m[:3, 3] = self.tvec
        return check_rigid(m, where, f"pose of image {self.image_id} ({self.name})")


@dataclass
class ColmapPoints:
    """Sparse points. ``track_lengths[i]`` observations per point; tracks are not kept."""

    ids: np.ndarray  # (P,) int64
    xyz: np.ndarray  # (P, 3) float64
    rgb: np.ndarray  # (P, 3) uint8
    errors: np.ndarray  # (P,) float64 mean reprojection error, pixels
    track_lengths: np.ndarray  # (P,) int64


class _Binary:
    """Sequential little-endian reader that reports truncation with the file name."""

    def __init__(self, data: bytes, where: str):
        self.data = data
        self.pos = 0
        self.where = where

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise SceneFormatError(
                self.where, f"truncated COLMAP binary: needed {size} bytes at offset {self.pos}, file has {len(self.data)}"
            )
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def read_cstring(self) -> str:
        end = self.data.find(b"\x00", self.pos)
        if end < 0:
            raise SceneFormatError(self.where, f"truncated COLMAP binary: unterminated image name at offset {self.pos}")
        raw = self.data[self.pos : end]
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise SceneFormatError(self.where, f"image name at offset {self.pos} is not UTF-8") from exc

    def skip(self, n: int) -> None:
        if self.pos + n > len(self.data):
            raise SceneFormatError(self.where, f"truncated COLMAP binary: needed {n} bytes at offset {self.pos}")
        self.pos += n

    def finish(self) -> None:
        if self.pos != len(self.data):
            raise SceneFormatError(self.where, f"{len(self.data) - self.pos} unexpected trailing bytes after the last record")


def _check_count(n: int, min_record: int, reader: _Binary, what: str) -> None:
    if n * min_record > len(reader.data) - reader.pos:
        raise SceneFormatError(reader.where, f"truncated COLMAP binary: header says {n} {what}, the file is too short for them")


def _camera(camera_id: int, model: str, width: int, height: int, params: tuple[float, ...], where: str) -> ColmapCamera:
    if width <= 0 or height <= 0:
        raise SceneFormatError(where, f"camera {camera_id} has invalid size {width}x{height}")
    if not all(np.isfinite(params)):
        raise SceneFormatError(where, f"camera {camera_id} has NaN/infinite parameters")
    return ColmapCamera(camera_id, model, width, height, tuple(float(v) for v in params))


# --------------------------------------------------------------------------- binary


def parse_cameras_bin(data: bytes, where: str) -> dict[int, ColmapCamera]:
    r = _Binary(data, where)
    (n,) = r.read("Q")
    _check_count(n, 24, r, "cameras")
    cams = {}
    for _ in range(n):
        cam_id, model_id, width, height = r.read("iiQQ")
        if model_id not in CAMERA_MODELS:
            raise SceneFormatError(where, f"camera {cam_id} has unknown camera model id {model_id}")
        name, n_params = CAMERA_MODELS[model_id]
        cams[cam_id] = _camera(cam_id, name, width, height, r.read("d" * n_params), where)
    r.finish()
    return cams


def parse_images_bin(data: bytes, where: str) -> dict[int, ColmapImage]:
    r = _Binary(data, where)
    (n,) = r.read("Q")
    _check_count(n, 64 + 8 + 1, r, "images")
    images = {}
    for _ in range(n):
        image_id, qw, qx, qy, qz, tx, ty, tz, cam_id = r.read("idddddddi")
        name = r.read_cstring()
        (n_points,) = r.read("Q")
        r.skip(24 * n_points)  # (x: double, y: double, point3D_id: int64) each; not needed here
        images[image_id] = ColmapImage(image_id, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cam_id, name)
    r.finish()
    return images


def parse_points3d_bin(data: bytes, where: str) -> ColmapPoints:
    r = _Binary(data, where)
    (n,) = r.read("Q")
    _check_count(n, 43 + 8, r, "points")
    ids = np.empty(n, np.int64)
    xyz = np.empty((n, 3))
    rgb = np.empty((n, 3), np.uint8)
    err = np.empty(n)
    tracks = np.empty(n, np.int64)
    for i in range(n):
        pid, x, y, z, cr, cg, cb, e = r.read("QdddBBBd")
        (length,) = r.read("Q")
        r.skip(8 * length)  # (image_id: int32, point2D_idx: int32) each
        ids[i], xyz[i], rgb[i], err[i], tracks[i] = pid, (x, y, z), (cr, cg, cb), e, length
    r.finish()
    return ColmapPoints(ids, xyz, rgb, err, tracks)


# --------------------------------------------------------------------------- text


def _text_lines(data: bytes, where: str) -> list[tuple[int, str]]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise SceneFormatError(where, "not UTF-8 text (is this a binary model named .txt?)") from exc
    return [(i + 1, line.strip()) for i, line in enumerate(text.splitlines())]


def _numbers(parts: list[str], where: str, lineno: int, conv=float) -> list:
    try:
        return [conv(p) for p in parts]
    except ValueError as exc:
        raise SceneFormatError(where, f"line {lineno}: {exc}") from exc


def parse_cameras_txt(data: bytes, where: str) -> dict[int, ColmapCamera]:
    cams = {}
    for lineno, line in _text_lines(data, where):
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 4:
            raise SceneFormatError(where, f"line {lineno}: expected 'CAMERA_ID MODEL WIDTH HEIGHT PARAMS...'")
        model = parts[1]
        if model not in MODEL_IDS:
            raise SceneFormatError(where, f"line {lineno}: unknown camera model {model!r}")
        n_params = CAMERA_MODELS[MODEL_IDS[model]][1]
        if len(parts) != 4 + n_params:
            raise SceneFormatError(
                where, f"line {lineno}: camera model {model} takes {n_params} parameters, found {len(parts) - 4}"
            )
        cam_id, width, height = _numbers([parts[0], parts[2], parts[3]], where, lineno, int)
        cams[cam_id] = _camera(cam_id, model, width, height, tuple(_numbers(parts[4:], where, lineno)), where)
    return cams


def parse_images_txt(data: bytes, where: str) -> dict[int, ColmapImage]:
    lines = _text_lines(data, where)
    images = {}
    i = 0
    while i < len(lines):
        lineno, line = lines[i]
        i += 1
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 10:
            raise SceneFormatError(where, f"line {lineno}: expected 'IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME'")
        image_id, cam_id = _numbers([parts[0], parts[8]], where, lineno, int)
        q = _numbers(parts[1:5], where, lineno)
        t = _numbers(parts[5:8], where, lineno)
        name = " ".join(parts[9:])
        images[image_id] = ColmapImage(image_id, np.array(q), np.array(t), cam_id, name)
        i += 1  # the POINTS2D line that follows every image line (may be empty)
    return images


def parse_points3d_txt(data: bytes, where: str) -> ColmapPoints:
    rows = []
    for lineno, line in _text_lines(data, where):
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) < 8 or (len(parts) - 8) % 2:
            raise SceneFormatError(where, f"line {lineno}: expected 'POINT3D_ID X Y Z R G B ERROR TRACK...'")
        pid = _numbers(parts[:1], where, lineno, int)[0]
        x, y, z = _numbers(parts[1:4], where, lineno)
        cr, cg, cb = _numbers(parts[4:7], where, lineno, int)
        e = _numbers(parts[7:8], where, lineno)[0]
        rows.append((pid, x, y, z, cr, cg, cb, e, (len(parts) - 8) // 2))
    arr = np.array(rows, dtype=np.float64).reshape(-1, 9)
    return ColmapPoints(
        arr[:, 0].astype(np.int64), arr[:, 1:4], arr[:, 4:7].astype(np.uint8), arr[:, 7], arr[:, 8].astype(np.int64)
    )


# --------------------------------------------------------------------------- model


@dataclass
class ColmapModel:
    """Cameras and registered images, with the files they were read from (named in errors)."""

    cameras: dict[int, ColmapCamera]
    images: dict[int, ColmapImage]
    directory: str
    cameras_uri: str
    images_uri: str | None = None  # None: the model has no images file (cameras without poses)

    def views(self) -> list[tuple[str, Camera]]:
        """``(image name, posed Camera)`` per registered image, sorted by name (capture order
        for the usual numbered file names)."""
        if not self.images:
            return []
        if self.images_uri is None:
            raise ValueError("ColmapModel has images but no images_uri (the file they were read from)")
        out = []
        for img in sorted(self.images.values(), key=lambda im: im.name):
            if img.camera_id not in self.cameras:
                raise SceneFormatError(
                    self.images_uri,
                    f"image {img.image_id} ({img.name}) refers to camera {img.camera_id}, which cameras does not define",
                )
            cam = self.cameras[img.camera_id].to_camera(img.world_to_camera(self.images_uri), where=self.cameras_uri)
            out.append((img.name, cam))
        return out

    def unposed_cameras(self) -> list[Camera]:
        """The cameras' intrinsics with identity poses (for a model without images)."""
        return [c.to_camera(where=self.cameras_uri) for c in self.cameras.values()]


def _read(directory: str, stem: str, parse_bin, parse_txt):
    """Parse ``stem.bin`` (preferred) or ``stem.txt`` in ``directory``: (result, uri), or
    (None, None) when neither exists."""
    for ext, parse in ((".bin", parse_bin), (".txt", parse_txt)):
        uri = storage.join(directory, stem + ext)
        if storage.is_file(uri):
            return parse(storage.read_bytes(uri), uri), uri
    return None, None


def read_colmap_points3d(directory: str) -> ColmapPoints | None:
    """The sparse points, or None when the model has no points3D file."""
    return _read(directory, "points3D", parse_points3d_bin, parse_points3d_txt)[0]


def read_colmap_model(directory: str) -> ColmapModel:
    """Read cameras and images (an absent images file gives an empty ``images`` and
    ``images_uri = None``)."""
    cameras, cameras_uri = _read(directory, "cameras", parse_cameras_bin, parse_cameras_txt)
    if cameras is None:
        storage.list_dir(directory)  # StorageError if the directory is missing or is a file
        raise SceneFormatError(directory, "COLMAP model has no cameras.bin or cameras.txt")
    images, images_uri = _read(directory, "images", parse_images_bin, parse_images_txt)
    return ColmapModel(cameras, images or {}, directory, cameras_uri, images_uri)


# --------------------------------------------------------------------------- writer


def _colmap_params(cam: Camera) -> tuple[str, tuple[float, ...]]:
    if cam.model in ("SIMPLE_RADIAL", "RADIAL"):
        if abs(cam.fx - cam.fy) > 1e-9 * max(1.0, abs(cam.fx)):
            raise ValueError(f"COLMAP {cam.model} needs fx == fy, got {cam.fx} and {cam.fy}")
        return cam.model, (cam.fx, cam.cx, cam.cy, *cam.distortion)
    return cam.model, (cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion)


def write_colmap_model(directory: str, views: list[tuple[str, Camera]], *, binary: bool = True) -> None:
    """Write ``cameras`` and ``images`` (no points) for ``(image name, Camera)`` pairs.

    Views with identical intrinsics share one COLMAP camera.
    """
    cam_ids: dict[tuple, int] = {}
    cameras: list[tuple[int, str, int, int, tuple[float, ...]]] = []
    images: list[tuple[int, np.ndarray, np.ndarray, int, str]] = []
    for idx, (name, cam) in enumerate(views, start=1):
        model, params = _colmap_params(cam)
        key = (model, cam.width, cam.height, params)
        if key not in cam_ids:
            cam_ids[key] = len(cam_ids) + 1
            cameras.append((cam_ids[key], model, cam.width, cam.height, params))
        q = rotmat_to_quat(cam.world_to_camera[:3, :3])
        images.append((idx, q, cam.world_to_camera[:3, 3], cam_ids[key], name))
    if binary:
        cb = [struct.pack("<Q", len(cameras))]
        for cid, model, w, h, params in cameras:
            cb.append(struct.pack("<iiQQ", cid, MODEL_IDS[model], w, h) + struct.pack("<" + "d" * len(params), *params))
        ib = [struct.pack("<Q", len(images))]
        for iid, q, t, cid, name in images:
            ib.append(struct.pack("<idddddddi", iid, *q, *t, cid) + name.encode() + b"\x00" + struct.pack("<Q", 0))
        storage.write_bytes(storage.join(directory, "cameras.bin"), b"".join(cb))
        storage.write_bytes(storage.join(directory, "images.bin"), b"".join(ib))
    else:
        ct = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
        ct += [f"{cid} {model} {w} {h} " + " ".join(repr(p) for p in params) for cid, model, w, h, params in cameras]
        it = [
            "# Image list with two lines of data per image:",
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "#   POINTS2D[] as (X, Y, POINT3D_ID)",
        ]
        for iid, q, t, cid, name in images:
            it.append(f"{iid} " + " ".join(repr(float(v)) for v in (*q, *t)) + f" {cid} {name}")
            it.append("")
        storage.write_bytes(storage.join(directory, "cameras.txt"), ("\n".join(ct) + "\n").encode())
        storage.write_bytes(storage.join(directory, "images.txt"), ("\n".join(it) + "\n").encode())
