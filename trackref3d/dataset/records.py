"""The consensus dataset of one scene as typed records, and how it is built from the stages' outputs.

A :class:`ConsensusDataset` holds exactly what the published files hold (see
:mod:`trackref3d.dataset.store` for the layout): the scene's views with their cameras, every
detection as a mask row with its raw, clustered and canonical label, and one row per track
with the consensus (canonical label, evidence, keyframe, descriptions, aliases, geometry).
Records use plain Python values (tuples, floats rounded to their stored precision), so a
dataset read back compares equal to the one written.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, is_dataclass
from typing import TYPE_CHECKING, Any, ClassVar, overload

import numpy as np
import numpy.typing as npt

from trackref3d.language.lexicon import Sense
from trackref3d.rle import RLE

if TYPE_CHECKING:
    from trackref3d.scene.camera import Camera

DEFAULT_DATASET = "default"


def _f32(x: float) -> float:
    """``x`` as the float32 the Parquet column stores (so records round-trip exactly)."""
    return float(np.float32(x))


@overload
def _vec(v: None, n: int, what: str) -> None: ...
@overload
def _vec(v: npt.ArrayLike, n: int, what: str) -> tuple[float, ...]: ...
def _vec(v: npt.ArrayLike | None, n: int, what: str) -> tuple[float, ...] | None:
    """``v`` (any nesting) flattened to ``n`` finite floats; None stays None."""
    if v is None:
        return None
    out = tuple(float(x) for x in np.asarray(v, dtype=np.float64).reshape(-1))
    if len(out) != n or not all(math.isfinite(x) for x in out):
        raise ValueError(f"{what} must be {n} finite numbers, got {v!r}")
    return out


@dataclass(frozen=True)
class ViewRecord:
    """One view of the scene.

    Attributes:
        view_id: the scene's view id.
        image_uri: where the image is (None when the scene lists it but it does not exist).
        width, height: image size in pixels.
        K: 3x3 pinhole intrinsics (pixels; pixel centres at ``u + 0.5``), row-major nested tuples.
        world_to_camera: 4x4 rigid transform, OpenCV axes (x right, y down, z forward), row-major.
    """

    view_id: str
    image_uri: str | None
    width: int
    height: int
    K: tuple[tuple[float, ...], ...]
    world_to_camera: tuple[tuple[float, ...], ...]

    def __post_init__(self) -> None:
        k = _vec(self.K, 9, f"view {self.view_id!r}: K")
        w2c = _vec(self.world_to_camera, 16, f"view {self.view_id!r}: world_to_camera")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(f"view {self.view_id!r}: width and height must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "view_id", str(self.view_id))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "K", tuple(k[i : i + 3] for i in range(0, 9, 3)))
        object.__setattr__(self, "world_to_camera", tuple(w2c[i : i + 4] for i in range(0, 16, 4)))

    @classmethod
    def of_camera(cls, view_id: str, image_uri: str | None, camera: Camera) -> ViewRecord:
        """The record of a view seen by ``camera`` (its size, intrinsics and pose)."""
        k = tuple(tuple(float(x) for x in row) for row in camera.K)
        w2c = tuple(tuple(float(x) for x in row) for row in camera.world_to_camera)
        return cls(view_id, image_uri, camera.width, camera.height, k, w2c)


@dataclass(frozen=True)
class MaskRecord:
    """One detection of one view, with its labels at every step of the consensus.

    Attributes:
        view_id: the view.
        mask_id: the detection's index in that view (``det_id`` of the tracker and the consensus).
        track_id: the track holding it, or -1 (``UNTRACKED``: the tracker dropped it).
        raw_label: what the detector said.
        cluster_label: the name of the synonym cluster of ``raw_label`` (None if the consensus never saw it).
        canonical_label: the track's voted identity, which replaces the raw label (None when untracked).
        score: detector confidence (float32).
        bbox: ``(x1, y1, x2, y2)`` detector box in pixels (float32 values).
        area: mask pixels (None without a mask).
        rle: the mask, COCO run-length encoded (None when no segmenter produced one).
    """

    view_id: str
    mask_id: int
    track_id: int
    raw_label: str
    cluster_label: str | None
    canonical_label: str | None
    score: float
    bbox: tuple[float, float, float, float]
    area: int | None
    rle: RLE | None

    def __post_init__(self) -> None:
        bbox = tuple(_f32(v) for v in self.bbox)
        if len(bbox) != 4:
            raise ValueError(f"view {self.view_id!r} mask {self.mask_id}: bbox must be (x1, y1, x2, y2)")
        object.__setattr__(self, "view_id", str(self.view_id))
        object.__setattr__(self, "mask_id", int(self.mask_id))
        object.__setattr__(self, "track_id", int(self.track_id))
        object.__setattr__(self, "score", _f32(self.score))
        object.__setattr__(self, "bbox", bbox)
        if self.area is None and self.rle is not None:
            object.__setattr__(self, "area", self.rle.area())
        elif self.area is not None:
            object.__setattr__(self, "area", int(self.area))

    @property
    def tracked(self) -> bool:
        return self.track_id >= 0


@dataclass(frozen=True)
class TrackRecord:
    """The consensus of one track (see :class:`~trackref3d.consensus.records.TrackConsensus`).

    Attributes:
        track_id, canonical_label, agreement, label_histogram, cluster_histogram, aliases,
        keyframe_view, descriptions, n_views, score: as in ``TrackConsensus``.
        centroid: (3,) centre of the track's Gaussians, world units (None when the tracker had no geometry).
        extent: (3,) robust size along x, y, z, world units (None likewise).
        support_size: number of Gaussians the track renders through (None likewise).
        sense: the lexicon's sense of the canonical label and its words (None when labelled without a
            lexicon or the label has no physical sense).
    """

    track_id: int
    canonical_label: str
    agreement: float
    label_histogram: dict[str, int]
    keyframe_view: str
    descriptions: tuple[str, ...]
    aliases: tuple[str, ...]
    n_views: int
    cluster_histogram: dict[str, int] = field(default_factory=dict)
    score: float = 0.0
    centroid: tuple[float, float, float] | None = None
    extent: tuple[float, float, float] | None = None
    support_size: int | None = None
    sense: Sense | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "track_id", int(self.track_id))
        object.__setattr__(self, "agreement", float(self.agreement))
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "n_views", int(self.n_views))
        object.__setattr__(self, "label_histogram", {str(k): int(v) for k, v in self.label_histogram.items()})
        object.__setattr__(self, "cluster_histogram", {str(k): int(v) for k, v in self.cluster_histogram.items()})
        object.__setattr__(self, "descriptions", tuple(str(d) for d in self.descriptions))
        object.__setattr__(self, "aliases", tuple(str(a) for a in self.aliases))
        object.__setattr__(self, "centroid", _vec(self.centroid, 3, f"track {self.track_id}: centroid"))
        object.__setattr__(self, "extent", _vec(self.extent, 3, f"track {self.track_id}: extent"))
        if self.support_size is not None:
            object.__setattr__(self, "support_size", int(self.support_size))


@dataclass(eq=False)
class ConsensusDataset:
    """Everything published for one scene.

    Attributes:
        name: the dataset (folder under the root) this scene belongs to.
        scene_id: the scene's id (its folder name in the dataset).
        scene_hash: ``Scene.content_hash()`` of the labelled scene.
        views: in capture order.
        masks: every detection, in capture order then ``mask_id`` (untracked ones included, ``track_id`` -1).
        tracks: by ascending ``track_id``.
        scene_uri: where the scene was read from (informative; the hash identifies it).
        backends: detector / segmenter / captioner / describer / text encoder specs, the tracker, versions.
        consensus: the consensus parameters and ablation switches used (tau_sem, sigma, keyframe strategy, ...).
        tracking: the tracker's options and statistics.
        timings: seconds per stage.
        quarantined: views left out of labelling because they kept failing (a corrupt image, a backend
            error), by view id with the error; they stay in ``views`` and have no masks.
    """

    name: str
    scene_id: str
    scene_hash: str
    views: tuple[ViewRecord, ...]
    masks: tuple[MaskRecord, ...]
    tracks: tuple[TrackRecord, ...]
    scene_uri: str | None = None
    backends: dict = field(default_factory=dict)
    consensus: dict = field(default_factory=dict)
    tracking: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)
    quarantined: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.views = tuple(self.views)
        self.masks = tuple(self.masks)
        self.tracks = tuple(sorted(self.tracks, key=lambda t: t.track_id))
        self.backends, self.consensus = jsonable(self.backends), jsonable(self.consensus)
        self.tracking, self.timings = jsonable(self.tracking), jsonable(self.timings)
        self.quarantined = {str(k): str(v) for k, v in dict(self.quarantined).items()}

    def track(self, track_id: int) -> TrackRecord:
        for t in self.tracks:
            if t.track_id == track_id:
                return t
        raise KeyError(f"dataset {self.name}/{self.scene_id} has no track {track_id}")

    def view(self, view_id: str) -> ViewRecord:
        for v in self.views:
            if v.view_id == view_id:
                return v
        raise KeyError(f"dataset {self.name}/{self.scene_id} has no view {view_id!r}")

    def masks_of(self, track_id: int) -> list[MaskRecord]:
        """The track's masks, in capture order (one per view)."""
        return [m for m in self.masks if m.track_id == track_id]

    def masks_in(self, view_id: str) -> list[MaskRecord]:
        return [m for m in self.masks if m.view_id == view_id]

    def counts(self) -> dict[str, int]:
        tracked = [m for m in self.masks if m.tracked]
        return {
            "views": len(self.views),
            "views_with_detections": len({m.view_id for m in self.masks}),
            "detections": len(self.masks),
            "tracked_masks": len(tracked),
            "untracked_masks": len(self.masks) - len(tracked),
            "tracks": len(self.tracks),
            "raw_labels": len({m.raw_label for m in self.masks}),
            "canonical_labels": len({t.canonical_label for t in self.tracks}),
            "descriptions": sum(len(t.descriptions) for t in self.tracks),
            "aliases": sum(len(t.aliases) for t in self.tracks),
            "quarantined_views": len(self.quarantined),
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ConsensusDataset):
            return NotImplemented
        keys = ("name", "scene_id", "scene_hash", "views", "masks", "tracks", "scene_uri", "backends", "consensus", "quarantined")
        # Timings are measurements, not content: the dataset-level ones and the tracker's own.
        same = all(getattr(self, k) == getattr(other, k) for k in keys)
        return same and _without_seconds(self.tracking) == _without_seconds(other.tracking)

    # Unhashable: mutable, equality is by value. mypy has no way to drop the inherited
    # object.__hash__ other than overriding it with None.
    __hash__: ClassVar[None] = None  # type: ignore[assignment]


def _without_seconds(obj: Any) -> Any:
    """``obj`` without the entries that time something (``seconds``, ``*_s``), at any depth."""
    if isinstance(obj, dict):
        return {k: _without_seconds(v) for k, v in obj.items() if not (k == "seconds" or str(k).endswith("_s"))}
    return obj


def jsonable(obj: Any) -> Any:
    """``obj`` as plain JSON values: dataclasses and mappings become dicts (string keys), tuples and
    arrays lists, numpy scalars Python numbers; anything else its ``str``."""
    if obj is None or isinstance(obj, (bool, int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(asdict(obj))
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        items = sorted(obj, key=str) if isinstance(obj, (set, frozenset)) else obj
        return [jsonable(v) for v in items]
    return str(obj)


def build_dataset(
    scene,
    detections: Mapping[str, Any] | Sequence[Any],
    tracks,
    consensus,
    *,
    name: str = DEFAULT_DATASET,
    backends: Mapping | None = None,
    timings: Mapping | None = None,
    scene_hash: str | None = None,
    quarantined: Mapping[str, str] | None = None,
) -> ConsensusDataset:
    """The dataset of one labelled scene.

    Args:
        scene: the :class:`~trackref3d.scene.Scene` (cameras, id, content hash).
        detections: :class:`~trackref3d.perception.records.ViewDetections` by view id (or a list).
        tracks: the :class:`~trackref3d.tracking.records.TrackSet` over those detections.
        consensus: the :class:`~trackref3d.consensus.records.Consensus` of those tracks.
        name: the dataset name.
        backends, timings: recorded in the manifest.
        scene_hash: the scene's content hash if already known (else ``scene.content_hash()``, which reads every image).
        quarantined: views left out because they kept failing, by view id with the error (manifest ``quarantined``).

    Raises ValueError when the records disagree (a view the scene lacks, a consensus track the
    TrackSet lacks, a mask label for a detection that does not exist).
    """
    dets = dict(detections) if isinstance(detections, Mapping) else {d.view_id: d for d in detections}
    tracks.check(dets)
    if set(consensus.tracks) != set(tracks.tracks):
        only_c, only_t = sorted(set(consensus.tracks) - set(tracks.tracks)), sorted(set(tracks.tracks) - set(consensus.tracks))
        raise ValueError(f"consensus and tracks disagree: tracks only in the consensus {only_c}, only in the TrackSet {only_t}")
    views = tuple(ViewRecord.of_camera(vid, scene.view(vid).image_uri, scene.view(vid).camera) for vid in tracks.view_ids)
    masks = _mask_records(dets, tracks, consensus)
    track_records = _track_records(tracks, consensus)
    return ConsensusDataset(  # the records are checked before the content hash reads every image
        name=name,
        scene_id=scene.scene_id,
        scene_hash=scene_hash or scene.content_hash(),
        views=views,
        masks=masks,
        tracks=track_records,
        scene_uri=scene.uri,
        backends=dict(backends or {}),
        consensus=dict(consensus.config),
        tracking={"tracker": tracks.tracker, "stats": tracks.stats},
        timings=dict(timings or {}),
        quarantined=dict(quarantined or {}),
    )


def _mask_records(dets: Mapping[str, Any], tracks, consensus) -> tuple[MaskRecord, ...]:
    """Every detection of ``dets`` (view id -> ViewDetections) as a :class:`MaskRecord`, in the
    capture order of ``tracks`` (a TrackSet) then detection index, with its track and the labels the
    ``consensus`` gave it (an untracked one: its raw label's cluster, no canonical label).

    Raises ValueError where the consensus and the TrackSet disagree about a detection's track.
    """
    labels = {(m.view_id, m.det_id): m for m in consensus.masks}
    masks = []
    for vid in tracks.view_ids:
        det = dets.get(vid)
        if det is None:
            continue
        for i in range(len(det)):
            tid = tracks.track_of(vid, i)
            ml = labels.get((vid, i))
            if tid >= 0 and ml is None:
                raise ValueError(f"view {vid!r} detection {i} is in track {tid} but the consensus has no label for it")
            if ml is not None and ml.track_id != tid:
                raise ValueError(f"view {vid!r} detection {i}: the consensus says track {ml.track_id}, the TrackSet {tid}")
            raw = det.labels[i]
            rle = det.masks[i] if det.masks is not None else None
            masks.append(
                MaskRecord(
                    vid,
                    i,
                    tid,
                    raw,
                    ml.cluster_label if ml is not None else consensus.clusters.get(raw),
                    ml.canonical_label if ml is not None else None,
                    float(det.scores[i]),
                    tuple(det.boxes[i]),
                    None,
                    rle,
                )
            )
    return tuple(masks)


def _track_records(tracks, consensus) -> tuple[TrackRecord, ...]:
    """One :class:`TrackRecord` per track of ``consensus`` (by ascending id): its consensus, with the
    centroid, extent and support size of the same track in ``tracks`` (a TrackSet)."""
    recs = []
    for tid, tc in sorted(consensus.tracks.items()):
        t = tracks.tracks[tid]
        recs.append(
            TrackRecord(
                tid,
                tc.canonical_label,
                tc.agreement,
                dict(tc.label_histogram),
                tc.keyframe_view,
                tuple(tc.descriptions),
                tuple(tc.aliases),
                tc.n_views,
                dict(tc.cluster_histogram),
                tc.score,
                t.centroid,
                t.extent,
                len(t.support) if t.support is not None else None,
                tc.sense,
            )
        )
    return tuple(recs)
