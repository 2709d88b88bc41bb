"""The :class:`Scene` record and :func:`load_scene`, which detects a capture's format."""

from __future__ import annotations

import hashlib
import json
import posixpath
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError, SceneFormatError, StorageError
from trackref3d.scene.camera import Camera
from trackref3d.scene.colmap import read_colmap_model
from trackref3d.scene.gaussians import GaussianCloud
from trackref3d.scene.llff import read_llff
from trackref3d.scene.ply import is_gaussian_ply, read_ply
from trackref3d.scene.transforms import FrameRecord, read_transforms, view_ids

SceneFormat = Literal["transforms", "colmap", "llff", "ply"]
FORMATS: tuple[str, ...] = ("transforms", "colmap", "llff", "ply")
MissingImages = Literal["warn", "drop", "error"]

#: Where a 3DGS model is looked for inside a scene directory, in order.
GAUSSIAN_PLY_NAMES = ("gaussians.ply", "point_cloud.ply", "splat.ply", "scene.ply")
COLMAP_DIRS = ("sparse/0", "sparse", "colmap/sparse/0", ".")


@dataclass
class View:
    """One posed image. ``image_uri`` is None when the listed image file does not exist."""

    view_id: str
    camera: Camera
    image_uri: str | None
    mask_uri: str | None = None
    metadata: dict = field(default_factory=dict)


def read_view_image(v: View, scene_uri: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of view ``v`` of the scene at ``scene_uri``; SceneFormatError naming the
    image if it is missing, corrupt or not the size its camera says."""
    if v.image_uri is None:
        raise SceneFormatError(f"{scene_uri} (view {v.view_id})", "the view's image file does not exist")
    try:
        img = storage.read_image(v.image_uri, mode="RGB")
    except (FormatError, StorageError) as exc:
        raise SceneFormatError(v.image_uri, exc.problem) from exc
    if img.shape[:2] != (v.camera.height, v.camera.width):
        raise SceneFormatError(
            v.image_uri,
            f"image is {img.shape[1]}x{img.shape[0]} but its camera says {v.camera.width}x{v.camera.height}",
        )
    return img


@dataclass
class Scene:
    """A capture: posed views (images loaded lazily), an optional frozen 3DGS model, optional
    per-view masks.

    Attributes:
        scene_id: a name for the scene (the directory name unless given).
        uri: where it was loaded from.
        source_format: which reader produced the views (``transforms``, ``colmap``, ``llff``, ``ply``).
        views: in capture order (file order for ``transforms.json``, sorted names otherwise).
        gaussians: the 3DGS model, if the capture has one.
        unposed_cameras: intrinsics declared without any pose (a COLMAP model lacking images).
        warnings: what is odd but not fatal (missing images, unpaired masks, ...).
    """

    scene_id: str
    uri: str
    source_format: str
    views: list[View] = field(default_factory=list)
    gaussians: GaussianCloud | None = None
    gaussians_uri: str | None = None
    unposed_cameras: list[Camera] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    _hash: str | None = field(default=None, repr=False, compare=False)

    @property
    def cameras(self) -> list[Camera]:
        return [v.camera for v in self.views]

    @property
    def has_masks(self) -> bool:
        return any(v.mask_uri for v in self.views)

    def view(self, view_id: str) -> View:
        for v in self.views:
            if v.view_id == view_id:
                return v
        raise KeyError(f"scene {self.scene_id!r} has no view {view_id!r}")

    def _resolve(self, view: View | str | int) -> View:
        if isinstance(view, View):
            return view
        if isinstance(view, int):
            return self.views[view]
        return self.view(view)

    def load_image(self, view: View | str | int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a view; SceneFormatError if missing, corrupt or of the wrong size."""
        return read_view_image(self._resolve(view), self.uri)

    def load_mask(self, view: View | str | int) -> np.ndarray | None:
        """(H, W) bool foreground mask of a view, or None if the view has none.

        0/1 masks (and palette masks with index 1) are foreground where non-zero; 8-bit masks
        where > 127, which also absorbs JPEG noise around 0 and 255."""
        v = self._resolve(view)
        if v.mask_uri is None:
            return None
        try:
            m = storage.read_image(v.mask_uri)
        except (FormatError, StorageError) as exc:
            raise SceneFormatError(v.mask_uri, exc.problem) from exc
        if m.ndim == 3:
            m = m[:, :, 0]
        if m.shape != (v.camera.height, v.camera.width):
            raise SceneFormatError(
                v.mask_uri, f"mask is {m.shape[1]}x{m.shape[0]} but its camera says {v.camera.width}x{v.camera.height}"
            )
        if m.dtype == np.uint8 and m.max() > 1:
            return m > 127
        return m > 0

    def content_hash(self) -> str:
        """SHA-256 over cameras, image and mask bytes, and the Gaussians: equal content, equal
        hash, wherever the scene is stored. Reads every image once; cached on the object."""
        if self._hash is None:
            h = hashlib.sha256(b"trackref3d-scene-v1")
            for v in self.views:
                h.update(json.dumps({"id": v.view_id, "camera": v.camera.to_dict()}, sort_keys=True).encode())
                for uri in (v.image_uri, v.mask_uri):
                    h.update(hashlib.sha256(storage.read_bytes(uri)).digest() if uri else b"-")
            h.update(self.gaussians.content_hash().encode() if self.gaussians is not None else b"no-gaussians")
            self._hash = h.hexdigest()
        return self._hash


# --------------------------------------------------------------------------- detection


@dataclass
class _Found:
    cameras: str | None  # format of the camera source
    colmap_dir: str | None
    ply: str | None
    root: str  # the scene folder: the URI itself, or the folder of a single-file URI
    is_file: bool = False  # the URI names a single file (transforms.json, poses_bounds.npy, .ply)
    others: tuple[str, ...] = ()  # camera sources also present but not chosen


def _find_ply(root: str, names: list[str]) -> str | None:
    for n in GAUSSIAN_PLY_NAMES:
        if n in names:
            return storage.join(root, n)
    # INRIA training output: point_cloud/iteration_<n>/point_cloud.ply, latest iteration
    pc = storage.join(root, "point_cloud")
    if "point_cloud" in names and storage.is_dir(pc):
        iters = [d for d in storage.list_dir(pc) if d.startswith("iteration_") and d[10:].isdigit()]
        for d in sorted(iters, key=lambda d: int(d[10:]), reverse=True):
            candidate = storage.join(pc, d, "point_cloud.ply")
            if storage.is_file(candidate):
                return candidate
    # Any other single .ply counts only if it is a 3DGS model, not a plain point cloud
    # (nerfstudio captures carry sparse_pc.ply beside transforms.json).
    plys = [n for n in names if n.lower().endswith(".ply")]
    if len(plys) == 1 and is_gaussian_ply(storage.join(root, plys[0])):
        return storage.join(root, plys[0])
    return None


def _find_colmap(root: str) -> str | None:
    for d in COLMAP_DIRS:
        directory = root if d == "." else storage.join(root, *d.split("/"))
        if not storage.is_dir(directory):
            continue
        entries = storage.list_dir(directory)
        if "cameras.bin" in entries or "cameras.txt" in entries:
            return directory
    return None


def detect(uri: str) -> _Found:
    """What a scene URI holds: a camera source and/or a Gaussian model."""
    if storage.is_file(uri):
        name = posixpath.basename(str(uri)).lower()
        root = storage.parent(uri)
        if name.endswith(".ply"):
            return _Found(None, None, uri, root, is_file=True)
        if name.endswith(".json"):
            return _Found("transforms", None, None, root, is_file=True)
        if name == "poses_bounds.npy":
            return _Found("llff", None, None, root, is_file=True)
        raise SceneFormatError(uri, "not a scene file (expected a directory, transforms.json, poses_bounds.npy or a .ply)")
    if not storage.exists(uri):
        raise StorageError(uri, "does not exist")
    names = storage.list_dir(uri)
    colmap_dir = _find_colmap(uri)
    # Priority when several are present: transforms.json, then LLFF, then COLMAP.
    sources = [
        f
        for f, present in (
            ("transforms", "transforms.json" in names),
            ("llff", "poses_bounds.npy" in names),
            ("colmap", colmap_dir is not None),
        )
        if present
    ]
    cams = sources[0] if sources else None
    return _Found(cams, colmap_dir, _find_ply(uri, names), uri, others=tuple(sources[1:]))


def load_scene(
    uri: str,
    *,
    format: SceneFormat | None = None,
    scene_id: str | None = None,
    load_gaussians: bool = True,
    missing_images: MissingImages = "warn",
) -> Scene:
    """Load a capture from a directory (or a single file) at any storage URI.

    The format is detected from the contents (``transforms.json``; ``poses_bounds.npy``;
    a COLMAP model in ``sparse/0``, ``sparse`` or the root; a 3DGS ``.ply`` such as
    ``gaussians.ply`` or ``point_cloud/iteration_N/point_cloud.ply``); ``format`` overrides
    which camera source is used. A Gaussian model found beside the cameras is attached.

    ``missing_images``: listed images that do not exist are kept as views without an image
    and reported in ``warnings`` (``"warn"``), dropped with a warning (``"drop"``), or make
    the load fail (``"error"``). A capture none of whose images exist always fails.

    Raises:
        ConfigError: ``format`` is not one of FORMATS.
        SceneFormatError: the content is malformed, or no scene is recognised.
        StorageError: the URI cannot be read.
    """
    uri = storage.normalize(uri)
    if format is not None and format not in FORMATS:
        raise ConfigError(uri, f"unknown format {format!r} (choose from {', '.join(FORMATS)})")
    found = detect(uri)
    root = found.root
    cams = found.cameras if format is None else (None if format == "ply" else format)
    if format == "colmap" and found.colmap_dir is None:
        found.colmap_dir = _find_colmap(root)
        if found.colmap_dir is None:
            raise SceneFormatError(uri, "--format colmap: no cameras.bin/cameras.txt in sparse/0, sparse or the root")
    if format == "ply" and found.ply is None:
        raise SceneFormatError(uri, "--format ply: no 3DGS .ply found")
    if cams is None and found.ply is None:
        raise SceneFormatError(
            uri,
            "no scene found: expected transforms.json, poses_bounds.npy, a COLMAP model (sparse/0/cameras.bin) or a 3DGS .ply",
        )
    scene = Scene(
        scene_id=scene_id or storage.basename(root),
        uri=uri,
        source_format=cams or "ply",
    )
    if format is None and found.others:
        scene.warnings.append(f"cameras read from {cams}; the folder also holds {', '.join(found.others)} (choose with --format)")
    if cams == "transforms":
        tf = uri if found.is_file else storage.join(root, "transforms.json")
        records, warns = read_transforms(tf)
        scene.warnings += warns
        scene.views = _finish_views(records, tf, missing_images, scene.warnings)
    elif cams == "llff":
        records, warns = read_llff(root)
        scene.warnings += warns
        scene.views = _finish_views(records, storage.join(root, "poses_bounds.npy"), missing_images, scene.warnings)
    elif cams == "colmap":
        if found.colmap_dir is None:  # detect() names colmap only when it found the model
            raise SceneFormatError(uri, "no COLMAP model (cameras.bin/cameras.txt) in sparse/0, sparse or the root")
        _load_colmap(scene, root, found.colmap_dir, missing_images)
    if found.ply is not None:
        scene.gaussians_uri = found.ply
        if load_gaussians:
            scene.gaussians = read_ply(found.ply)
    return scene


def _image_dir_for_colmap(root: str) -> str:
    for d in ("images", "input", "."):
        directory = root if d == "." else storage.join(root, d)
        if storage.is_dir(directory):
            return directory
    return root


def _load_colmap(scene: Scene, root: str, directory: str, missing_images: MissingImages) -> None:
    model = read_colmap_model(directory)
    if model.images_uri is None:
        scene.unposed_cameras = model.unposed_cameras()
        scene.warnings.append(
            f"{storage.join(directory, '')} has cameras but no images.bin/images.txt: "
            f"{len(model.cameras)} camera(s) without poses, so the scene has no posed views"
        )
        return
    image_dir = _image_dir_for_colmap(root)
    records = []
    index = _DirectoryIndex()  # shared with _finish_views: each folder is listed once
    named = model.views()
    for view_id, (name, cam) in zip(view_ids([name for name, _ in named]), named):
        # COLMAP has no mask convention; masks/<image name>.png is picked up where present.
        mask = storage.join(root, "masks", *(posixpath.splitext(name)[0] + ".png").split("/"))
        records.append(FrameRecord(view_id, cam, storage.join(image_dir, *name.split("/")), mask if index.exists(mask) else None))
    scene.views = _finish_views(records, directory, missing_images, scene.warnings, index)


class _DirectoryIndex:
    """Answers "does this file exist?" from one listing per directory: one request per folder
    instead of one per image, which matters on S3."""

    def __init__(self) -> None:
        self._names: dict[str, set[str]] = {}

    def exists(self, uri: str) -> bool:
        directory = storage.parent(uri)
        if directory not in self._names:
            try:
                self._names[directory] = set(storage.list_dir(directory))
            except StorageError:
                self._names[directory] = set()
        return storage.basename(uri) in self._names[directory]


def _finish_views(
    records: list[FrameRecord],
    source: str,
    policy: MissingImages,
    warnings: list[str],
    index: _DirectoryIndex | None = None,
) -> list[View]:
    views: list[View] = []
    missing: list[str] = []
    index = index or _DirectoryIndex()
    for i, rec in enumerate(records):
        exists = index.exists(rec.image_uri)
        if not exists:
            missing.append(rec.image_uri)
            if policy == "error":
                raise SceneFormatError(source, f"image file of frame {i} does not exist: {rec.image_uri}")
        cam = rec.camera
        if cam is None:  # size only in the image header
            if not exists:
                raise SceneFormatError(source, f"frame {i}: no image size ('w'/'h') and the image {rec.image_uri} is missing")
            try:
                w, h = storage.read_image_size(rec.image_uri)
            except FormatError as exc:
                raise SceneFormatError(rec.image_uri, exc.problem) from exc
            if rec.camera_for_size is None:
                raise ValueError(f"frame {i} ({rec.view_id}): a FrameRecord without a camera needs camera_for_size")
            cam = rec.camera_for_size(w, h)
        mask = rec.mask_uri
        if mask is not None and not index.exists(mask):
            warnings.append(f"mask of view {rec.view_id} does not exist: {mask}")
            mask = None
        if exists or policy == "warn":
            views.append(View(rec.view_id, cam, rec.image_uri if exists else None, mask, rec.metadata))
    if records and len(missing) == len(records):
        raise SceneFormatError(source, f"none of the {len(records)} listed images exist (first: {missing[0]})")
    if missing:
        shown = ", ".join(posixpath.basename(m) for m in missing[:5]) + ("..." if len(missing) > 5 else "")
        action = "dropped" if policy == "drop" else "kept without images"
        warnings.append(f"{len(missing)} of {len(records)} listed images are missing ({action}): {shown}")
    return views
