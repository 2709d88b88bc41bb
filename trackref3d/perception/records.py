"""``ViewDetections``: what per-view discovery produces, and its Parquet form.

Coordinate frame: pixels of the original view image, x right, y down; a box
``[x1, y1, x2, y2]`` spans ``x1 <= x <= x2``, ``y1 <= y <= y2`` in continuous pixel
coordinates (pixel ``u`` covers ``[u, u+1)``). Masks are COCO-style RLE of the full image.

Parquet layout (one row per detection; what ``trackref3d detect`` writes):

| column | type | meaning |
| --- | --- | --- |
| ``view_id`` | string | the scene's view id |
| ``det_id`` | int32 | index of the detection within its view |
| ``label`` | string | free-text label |
| ``score`` | float32 | detector confidence in [0, 1] |
| ``x1, y1, x2, y2`` | float32 | box in pixels |
| ``rle_counts`` | list<uint32>, nullable | column-major run lengths of the mask (null: no mask) |
| ``height, width`` | int32 | image size in pixels |

Views without detections have no rows; the schema metadata key ``trackref3d.views`` lists
every processed view as ``[{"view_id", "height", "width"}, ...]`` so they survive a round trip.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from trackref3d.errors import FormatError
from trackref3d.rle import RLE, decode, encode

VIEWS_METADATA_KEY = b"trackref3d.views"
PARQUET_COLUMNS = ("view_id", "det_id", "label", "score", "x1", "y1", "x2", "y2", "rle_counts", "height", "width")


def check_boxes(boxes: object, where: str) -> np.ndarray:
    """Float32 ``(N, 4)`` boxes; ValueError if not finite or not ``x2 >= x1, y2 >= y1``."""
    arr = np.asarray(boxes, dtype=np.float32)
    if arr.size == 0:
        return np.zeros((0, 4), np.float32)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"{where}: boxes must be (N, 4) [x1, y1, x2, y2], got shape {arr.shape}")
    if not np.isfinite(arr).all() or (arr[:, 2] < arr[:, 0]).any() or (arr[:, 3] < arr[:, 1]).any():
        raise ValueError(f"{where}: boxes must be finite [x1, y1, x2, y2] with x2 >= x1 and y2 >= y1")
    return arr


@dataclass(frozen=True, eq=False)
class ViewDetections:
    """Detections of one view.

    Attributes:
        view_id: the scene's view id.
        image_size: ``(height, width)`` of the view image in pixels.
        boxes: float32 ``(N, 4)``, ``[x1, y1, x2, y2]`` in pixels of the original image.
        labels: N free-text labels.
        scores: float32 ``(N,)`` confidences in [0, 1].
        masks: None (not segmented yet) or N RLE masks of size ``image_size``.
    """

    view_id: str
    image_size: tuple[int, int]
    boxes: np.ndarray
    labels: tuple[str, ...]
    scores: np.ndarray
    masks: tuple[RLE, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.image_size)
        if h <= 0 or w <= 0:
            raise ValueError(f"view {self.view_id!r}: image_size must be positive (height, width), got {self.image_size}")
        where = f"view {self.view_id!r}"
        boxes = check_boxes(np.asarray(self.boxes, dtype=np.float32).reshape(-1, 4), where)
        labels = tuple(str(v) for v in self.labels)
        scores = np.asarray(self.scores, dtype=np.float32).reshape(-1)
        n = boxes.shape[0]
        if len(labels) != n or scores.shape[0] != n:
            raise ValueError(f"view {self.view_id!r}: {n} boxes but {len(labels)} labels and {scores.shape[0]} scores")
        if not np.isfinite(scores).all():
            raise ValueError(f"{where}: scores must be finite")
        masks = self.masks
        if masks is not None:
            masks = tuple(masks)
            if len(masks) != n:
                raise ValueError(f"view {self.view_id!r}: {n} boxes but {len(masks)} masks")
            for m in masks:
                if not isinstance(m, RLE):
                    raise ValueError(f"view {self.view_id!r}: masks must be RLE, got {type(m).__name__}")
                if m.size != (h, w):
                    raise ValueError(f"view {self.view_id!r}: a mask is {m.width}x{m.height} but the image is {w}x{h}")
        object.__setattr__(self, "view_id", str(self.view_id))
        object.__setattr__(self, "image_size", (h, w))
        object.__setattr__(self, "boxes", boxes)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "scores", scores)
        object.__setattr__(self, "masks", masks)

    @classmethod
    def empty(cls, view_id: str, image_size: tuple[int, int]) -> ViewDetections:
        return cls(view_id, image_size, np.zeros((0, 4), np.float32), (), np.zeros(0, np.float32))

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def height(self) -> int:
        return self.image_size[0]

    @property
    def width(self) -> int:
        return self.image_size[1]

    def with_masks(self, masks: Sequence[RLE] | np.ndarray) -> ViewDetections:
        """A copy with masks: N RLEs, or a bool array ``(N, height, width)`` (encoded here)."""
        if isinstance(masks, np.ndarray):
            masks = [encode(m) for m in masks.reshape(-1, *self.image_size)] if masks.size else []
        return ViewDetections(self.view_id, self.image_size, self.boxes, self.labels, self.scores, tuple(masks))

    def mask_array(self) -> np.ndarray:
        """Bool ``(N, height, width)`` of the masks; ValueError if the view has none."""
        if self.masks is None:
            raise ValueError(f"view {self.view_id!r} has no masks (run a segmenter)")
        out = np.zeros((len(self), *self.image_size), dtype=bool)
        for i, m in enumerate(self.masks):
            out[i] = decode(m)
        return out

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ViewDetections):
            return NotImplemented
        return (
            self.view_id == other.view_id
            and self.image_size == other.image_size
            and self.labels == other.labels
            and np.array_equal(self.boxes, other.boxes)
            and np.array_equal(self.scores, other.scores)
            and self.masks == other.masks
        )

    # Unhashable: mutable numpy payload, equality is by value. mypy has no way to drop the
    # inherited object.__hash__ other than overriding it with None.
    __hash__: ClassVar[None] = None  # type: ignore[assignment]

    def rows(self) -> list[dict]:
        """One dict per detection with the Parquet columns (see the module docstring)."""
        out = []
        for i in range(len(self)):
            x1, y1, x2, y2 = (float(v) for v in self.boxes[i])
            out.append(
                {
                    "view_id": self.view_id,
                    "det_id": i,
                    "label": self.labels[i],
                    "score": float(self.scores[i]),
                    "x1": x1,
                    "y1": y1,
                    "x2": x2,
                    "y2": y2,
                    "rle_counts": None if self.masks is None else self.masks[i].counts.tolist(),
                    "height": self.height,
                    "width": self.width,
                }
            )
        return out


def parquet_schema():
    import pyarrow as pa

    f32, i32 = pa.float32(), pa.int32()
    return pa.schema(
        [
            ("view_id", pa.string()),
            ("det_id", i32),
            ("label", pa.string()),
            ("score", f32),
            ("x1", f32),
            ("y1", f32),
            ("x2", f32),
            ("y2", f32),
            ("rle_counts", pa.list_(pa.uint32())),
            ("height", i32),
            ("width", i32),
        ]
    )


def to_table(detections: Iterable[ViewDetections]):
    """A ``pyarrow.Table`` of many views (one row per detection; every view listed in the metadata)."""
    import pyarrow as pa

    detections = list(detections)
    rows = [r for d in detections for r in d.rows()]
    schema = parquet_schema()
    views = [{"view_id": d.view_id, "height": d.height, "width": d.width} for d in detections]
    schema = schema.with_metadata({VIEWS_METADATA_KEY: json.dumps(views).encode()})
    columns = {name: [r[name] for r in rows] for name in schema.names}
    return pa.table(columns, schema=schema)


def from_table(table, where: str) -> dict[str, ViewDetections]:
    """Views by id from a table written by :func:`to_table` (or any table with the same columns).

    FormatError naming ``where`` if columns are missing or values are inconsistent.
    """
    missing = [c for c in PARQUET_COLUMNS if c not in table.column_names]
    if missing:
        raise FormatError(where, f"not a detections table: missing column(s) {', '.join(missing)}")
    sizes: dict[str, tuple[int, int]] = {}
    meta = (table.schema.metadata or {}).get(VIEWS_METADATA_KEY)
    if meta is not None:
        try:
            for v in json.loads(meta):
                sizes[str(v["view_id"])] = (int(v["height"]), int(v["width"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise FormatError(where, f"unreadable '{VIEWS_METADATA_KEY.decode()}' metadata ({exc})") from exc
    cols = {c: table.column(c).to_pylist() for c in PARQUET_COLUMNS}
    per_view: dict[str, list[int]] = {}
    for i, vid in enumerate(cols["view_id"]):
        if vid is None:
            raise FormatError(where, f"row {i}: view_id is null")
        per_view.setdefault(str(vid), []).append(i)
    out: dict[str, ViewDetections] = {}
    for vid in list(sizes) + [v for v in per_view if v not in sizes]:
        idx = sorted(per_view.get(vid, []), key=lambda i: cols["det_id"][i] if cols["det_id"][i] is not None else -1)
        size = sizes.get(vid)
        for i in idx:
            hw = (cols["height"][i], cols["width"][i])
            if None in hw:
                raise FormatError(where, f"row {i} (view {vid}): height/width is null")
            if size is None:
                size = (int(hw[0]), int(hw[1]))
            elif tuple(int(v) for v in hw) != size:
                raise FormatError(where, f"row {i} (view {vid}): image size {hw[1]}x{hw[0]} disagrees with {size[1]}x{size[0]}")
        if size is None:
            continue
        try:
            counts = [cols["rle_counts"][i] for i in idx]
            masks = None
            if any(c is not None for c in counts):
                if any(c is None for c in counts):
                    raise ValueError("some detections have masks and others do not")
                masks = tuple(RLE(size[0], size[1], np.asarray(c, dtype=np.int64)) for c in counts)
            out[vid] = ViewDetections(
                vid,
                size,
                np.array([[cols[k][i] for k in ("x1", "y1", "x2", "y2")] for i in idx], dtype=np.float32).reshape(-1, 4),
                tuple(cols["label"][i] or "" for i in idx),
                np.array([cols["score"][i] for i in idx], dtype=np.float32),
                masks,
            )
        except (ValueError, TypeError) as exc:
            raise FormatError(where, f"view {vid}: {exc}") from exc
    return out
