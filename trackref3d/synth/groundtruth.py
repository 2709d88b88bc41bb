"""SynthRef ground truth: the on-disk layout, its typed records, and the reader.

A SynthRef scene is a normal ``transforms.json`` capture (any scene reader loads it) with
its ground truth in a ``synthref/`` folder beside it::

    <scene>/
      transforms.json          views in capture order (an orbit around the table); each
                               frame also carries "synthref_split": "train" | "test"
      images/<view>.png        RGB rendered with the rasterizer (lossless)
      gaussians.ply            the scene's 3DGS model (INRIA layout, SH degree 0)
      synthref/
        scene.json             objects, split, generator parameters, canonical frame
        instances/<view>.png   uint16 (H, W) instance-id map: object id, 0 = background
        visibility.json        per view and object: visible / amodal pixels, visible fraction, box
      _SUCCESS                 written last (the scene is published atomically)

**Canonical scene frame** (all 3D ground truth, metres): the origin is the centre of the
table top, ``+z`` is up (the top is the plane ``z = 0``), and a viewer standing at the
table's front edge looks along ``+y``. So ``+x`` is *right*, ``-x`` *left*, ``-y`` *in
front* (towards that viewer) and ``+y`` *behind*. Spatial words in ground-truth
descriptions ("left of", "behind", "the leftmost") use this frame, whatever the camera.

**Instance maps**: with ``W_k(p)`` the blend weight that object ``k``'s Gaussians contribute
to pixel ``p`` (the rasterizer's ``alpha * T``), a pixel belongs to ``argmax_k W_k(p)`` when
that weight is at least ``instance_threshold`` (0.5), otherwise to the background (0). The
table and the room are background. Objects' Gaussians are contiguous index ranges of the
``.ply`` (``SynthObject.gaussians``), background Gaussians come first.

**Visibility**: ``visible_pixels`` counts the object's pixels in the instance map;
``amodal_pixels`` those of the object rendered alone (same rule, nothing in front of it) on
a canvas extended beyond the image borders, so truncation by the frame counts as occlusion;
``visible_fraction = visible_pixels / amodal_pixels`` (0 when the object is not in view).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from trackref3d import storage
from trackref3d.errors import FormatError, SceneFormatError
from trackref3d.scene import Scene, load_scene

FORMAT = "synthref"
FORMAT_VERSION = 1
GT_DIR = "synthref"
SCENE_JSON = "scene.json"
VISIBILITY_JSON = "visibility.json"
INSTANCES_DIR = "instances"
SPLIT_KEY = "synthref_split"  # per-frame field in transforms.json
#: How many views' instance maps a loaded scene keeps (:meth:`SynthRef.instance_map`).
INSTANCE_CACHE = 32


@dataclass(frozen=True)
class SynthObject:
    """One ground-truth object.

    Attributes:
        id: instance id (1..N) as in the instance maps.
        category: canonical category name (``"mug"``), the exact string label accuracy is measured against.
        color: colour name from the palette (``"red"``).
        rgb: (3,) the palette colour in [0, 1].
        centroid: (3,) centre of the object's bounding box, canonical frame, metres.
        size: (3,) extent of the bounding box along x, y, z (width, depth, height), metres.
        bbox_min, bbox_max: (3,) axis-aligned bounding box, canonical frame.
        yaw_deg: rotation about +z applied to the object's model.
        gaussians: ``(start, stop)``: the object's Gaussians are ``start <= i < stop`` in the ``.ply``.
        descriptions: referring expressions that pick out this object alone in the scene, short to long.
        paraphrases: more such expressions, worded with other templates and nouns and sharing no
            string with any object's ``descriptions``: a held-out set for measuring how a referring
            field generalises to phrasings it was not trained on.
    """

    id: int
    category: str
    color: str
    rgb: tuple[float, float, float]
    centroid: tuple[float, float, float]
    size: tuple[float, float, float]
    bbox_min: tuple[float, float, float]
    bbox_max: tuple[float, float, float]
    yaw_deg: float
    gaussians: tuple[int, int]
    descriptions: tuple[str, ...] = ()
    paraphrases: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        """``"red mug"``: colour and category."""
        return f"{self.color} {self.category}"

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "category": self.category,
            "color": self.color,
            "rgb": list(self.rgb),
            "centroid": list(self.centroid),
            "size": list(self.size),
            "bbox_min": list(self.bbox_min),
            "bbox_max": list(self.bbox_max),
            "yaw_deg": self.yaw_deg,
            "gaussians": list(self.gaussians),
            "descriptions": list(self.descriptions),
            "paraphrases": list(self.paraphrases),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str) -> SynthObject:
        try:

            def vec(key: str) -> tuple[float, float, float]:
                v = tuple(float(x) for x in d[key])
                if len(v) != 3 or not all(np.isfinite(v)):
                    raise ValueError(f"'{key}' must be 3 finite numbers")
                return v

            start, stop = (int(x) for x in d["gaussians"])
            if not 0 <= start <= stop:
                raise ValueError(f"'gaussians' must be [start, stop] with 0 <= start <= stop, got {d['gaussians']}")
            return cls(
                id=int(d["id"]),
                category=str(d["category"]),
                color=str(d["color"]),
                rgb=vec("rgb"),
                centroid=vec("centroid"),
                size=vec("size"),
                bbox_min=vec("bbox_min"),
                bbox_max=vec("bbox_max"),
                yaw_deg=float(d.get("yaw_deg", 0.0)),
                gaussians=(start, stop),
                descriptions=tuple(str(t) for t in d.get("descriptions", [])),
                paraphrases=tuple(str(t) for t in d.get("paraphrases", [])),
            )
        except KeyError as exc:
            raise SceneFormatError(where, f"object {d.get('id', '?')} has no field {exc}") from exc
        except (TypeError, ValueError) as exc:
            raise SceneFormatError(where, f"object {d.get('id', '?')}: {exc}") from exc


@dataclass(frozen=True)
class Visibility:
    """How much of one object one view shows.

    Attributes:
        visible_pixels: the object's pixels in the instance map.
        amodal_pixels: its pixels when rendered alone on a canvas extended past the image borders.
        visible_fraction: ``visible_pixels / amodal_pixels`` in [0, 1] (0 when ``amodal_pixels`` is 0).
        bbox: ``[x1, y1, x2, y2]`` of the visible pixels (continuous pixels, x2 = last column + 1), None if none.
    """

    visible_pixels: int
    amodal_pixels: int
    visible_fraction: float
    bbox: tuple[float, float, float, float] | None

    def to_dict(self) -> dict:
        return {
            "visible_pixels": self.visible_pixels,
            "amodal_pixels": self.amodal_pixels,
            "visible_fraction": self.visible_fraction,
            "bbox": None if self.bbox is None else list(self.bbox),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str) -> Visibility:
        try:
            bbox = d.get("bbox")
            return cls(
                int(d["visible_pixels"]),
                int(d["amodal_pixels"]),
                float(d["visible_fraction"]),
                None if bbox is None else tuple(float(x) for x in bbox),  # type: ignore[arg-type]
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SceneFormatError(where, f"bad visibility record {d!r}: {exc}") from exc


@dataclass
class SynthRef:
    """A loaded SynthRef scene: the capture (:class:`~trackref3d.scene.Scene`) and its ground truth.

    Attributes:
        uri: the scene folder.
        scene: the capture as every scene reader sees it (views in capture order).
        objects: ground-truth objects, ordered by id.
        split: ``{"train": [view ids], "test": [view ids]}``.
        seed: the generator seed.
        params: the generator's parameters (``objects``, ``views``, ``width``, ``height``, ...).
        instance_threshold: the blend weight an object needs to own a pixel (see the module docs).
        visibility: ``{view_id: {object_id: Visibility}}`` for every view and object.
    """

    uri: str
    scene: Scene
    objects: list[SynthObject]
    split: dict[str, list[str]]
    seed: int
    params: dict
    instance_threshold: float
    visibility: dict[str, dict[int, Visibility]] = field(default_factory=dict)
    _instances: OrderedDict[str, np.ndarray] = field(default_factory=OrderedDict, repr=False)

    @property
    def view_ids(self) -> list[str]:
        return [v.view_id for v in self.scene.views]

    def object(self, object_id: int) -> SynthObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"{self.uri}: no object with id {object_id}")

    def instance_uri(self, view_id: str) -> str:
        return storage.join(self.uri, GT_DIR, INSTANCES_DIR, f"{view_id}.png")

    def instance_map(self, view_id: str) -> np.ndarray:
        """uint16 ``(H, W)`` object ids of a view, 0 = background.

        The :data:`INSTANCE_CACHE` most recently read views are kept: readers take a view's map
        a few times in a row, and keeping every view's would grow with the capture (1.4 MB per
        960x720 view, 1.4 GB at 1000 views, per reader).
        """
        if view_id in self._instances:
            self._instances.move_to_end(view_id)
        else:
            view = self.scene.view(view_id)
            uri = self.instance_uri(view_id)
            try:
                m = storage.read_image(uri)
            except FormatError as exc:
                raise SceneFormatError(uri, exc.problem) from exc
            if m.dtype != np.uint16 or m.shape != (view.camera.height, view.camera.width):
                raise SceneFormatError(
                    uri,
                    f"instance map must be a 16-bit PNG of {view.camera.width}x{view.camera.height}, "
                    f"got {m.dtype} {m.shape[::-1]}",
                )
            if int(m.max(initial=0)) > max((o.id for o in self.objects), default=0):
                raise SceneFormatError(uri, f"holds object id {int(m.max())}, but the scene has {len(self.objects)} objects")
            self._instances[view_id] = m
            while len(self._instances) > INSTANCE_CACHE:
                self._instances.popitem(last=False)
        return self._instances[view_id]

    def gaussian_object_ids(self) -> np.ndarray:
        """int32 ``(N,)``: the object id of every Gaussian in the ``.ply``, 0 for background."""
        if self.scene.gaussians is not None:
            n = len(self.scene.gaussians)
        else:
            n = int(self.params.get("num_gaussians", max((o.gaussians[1] for o in self.objects), default=0)))
        ids = np.zeros(n, dtype=np.int32)
        for o in self.objects:
            ids[o.gaussians[0] : o.gaussians[1]] = o.id
        return ids

    def descriptions(self) -> dict[int, list[str]]:
        return {o.id: list(o.descriptions) for o in self.objects}


def is_synthref(uri: str) -> bool:
    """True when ``uri`` holds a SynthRef scene (its ``synthref/scene.json`` exists)."""
    return storage.exists(storage.join(storage.normalize(uri), GT_DIR, SCENE_JSON))


def load_synthref(uri: str, *, load_gaussians: bool = True) -> SynthRef:
    """Load a SynthRef scene and its ground truth from any storage URI.

    Raises:
        SceneFormatError: ``uri`` is not a SynthRef scene, or its ground truth is malformed
            (the error names the file).
        StorageError: the URI cannot be read.
    """
    uri = storage.normalize(uri)
    meta_uri = storage.join(uri, GT_DIR, SCENE_JSON)
    if not storage.exists(meta_uri):
        raise SceneFormatError(
            uri, f"not a SynthRef scene: {GT_DIR}/{SCENE_JSON} is missing (make one with `trackref3d synth make`)"
        )
    meta = storage.read_json(meta_uri)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise SceneFormatError(meta_uri, f'not a SynthRef scene description (expected "format": "{FORMAT}")')
    if meta.get("version") != FORMAT_VERSION:
        raise SceneFormatError(meta_uri, f"SynthRef format version {meta.get('version')!r}; this reader knows {FORMAT_VERSION}")
    scene = load_scene(uri, format="transforms", load_gaussians=load_gaussians, missing_images="error")
    try:
        objects = sorted((SynthObject.from_dict(o, meta_uri) for o in meta["objects"]), key=lambda o: o.id)
        split = {k: [str(v) for v in meta["split"][k]] for k in ("train", "test")}
        seed, params, threshold = int(meta["seed"]), dict(meta["params"]), float(meta["instance_threshold"])
    except (KeyError, TypeError, ValueError) as exc:
        raise SceneFormatError(meta_uri, f"malformed SynthRef scene description: {exc!r}") from exc
    ids = [o.id for o in objects]
    if ids != list(range(1, len(objects) + 1)):
        raise SceneFormatError(meta_uri, f"object ids must be 1..{len(objects)}, got {ids}")
    known = set(scene_ids := [v.view_id for v in scene.views])
    unknown = [v for v in split["train"] + split["test"] if v not in known]
    if unknown:
        raise SceneFormatError(meta_uri, f"split names views the capture lacks: {unknown[:5]}")
    if scene.gaussians is not None:
        n = len(scene.gaussians)
        bad = [o.id for o in objects if o.gaussians[1] > n]
        if bad:
            raise SceneFormatError(meta_uri, f"objects {bad} index Gaussians past the {n} of {scene.gaussians_uri}")
    vis_uri = storage.join(uri, GT_DIR, VISIBILITY_JSON)
    raw = storage.read_json(vis_uri)
    if not isinstance(raw, dict) or not isinstance(raw.get("views"), dict):
        raise SceneFormatError(vis_uri, 'expected {"views": {view_id: {object_id: {...}}}}')
    visibility: dict[str, dict[int, Visibility]] = {}
    for view_id in scene_ids:
        per_view = raw["views"].get(view_id)
        if not isinstance(per_view, dict):
            raise SceneFormatError(vis_uri, f"no visibility records for view {view_id!r}")
        try:
            visibility[view_id] = {int(k): Visibility.from_dict(v, vis_uri) for k, v in per_view.items()}
        except ValueError as exc:
            raise SceneFormatError(vis_uri, f"view {view_id!r}: {exc}") from exc
    return SynthRef(uri, scene, objects, split, seed, params, threshold, visibility)
