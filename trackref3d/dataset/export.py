"""Exports of a consensus dataset for other tools: COCO instance JSON and the Ref-LERF layout.

**COCO** (:func:`to_coco`, :func:`write_coco`): ``images`` (``id`` 1.. in capture order,
``file_name`` = view id + the image's extension, so ``precomputed:`` and any COCO reader that
matches images by file stem find the view; ``width``, ``height``, plus ``view_id`` and
``image_uri``), ``categories`` (one per canonical label, sorted, ``id`` 1..), ``annotations``
(one per tracked mask: ``segmentation`` as RLE ``{"size": [h, w], "counts"}`` with counts the
compressed string of pycocotools or, with ``compressed=False``, the list of run lengths;
``area``; ``bbox`` ``[x, y, w, h]`` from the detector box; ``iscrowd`` 0; ``score``; and the
extra fields ``track_id``, ``mask_id``, ``raw_label``, ``cluster_label``), and a top-level
``tracks`` list (canonical label, agreement, keyframe view, descriptions, aliases). Untracked
detections have no canonical label and are left out.

**Ref-LERF** (:func:`write_ref_lerf`, published atomically with ``_SUCCESS``)::

    <out>/json/frame_00001.json       one per view, frames numbered 1.. in capture order:
                                      {"info": {"name": view_id, "frame", "width", "height", "image_uri"},
                                       "objects": [{"category", "segmentation", "sentence": [...],
                                                    "track_id", "aliases"}]}
    <out>/gt_mask/frame_00001/track_0003.png   8-bit mask, 255 inside (``segmentation`` is this path,
                                               relative to ``<out>``)

``category`` is the track's canonical label; ``sentence`` its descriptions, short to long (the
canonical label alone when it has none). ``_SUCCESS`` holds ``{"format": "ref-lerf", "scene_id",
"scene_hash", "frames", "objects", "categories"}`` (counts of frames, mask files and distinct categories).

**Publishing.** Both are atomic: the COCO file is written to a temporary name and renamed (one PUT
on S3), the Ref-LERF folder is staged beside ``<out>`` and moved into place before ``_SUCCESS``.
Neither replaces an existing output unless asked to (``overwrite=True``), and a Ref-LERF export
replaces only a folder that is empty or holds an earlier export, never an unrelated folder.
:func:`export_dataset` is the one call behind ``trackref3d dataset export`` and the service's
export jobs: it reads a published scene and writes either format.
"""

from __future__ import annotations

import posixpath
from dataclasses import dataclass, field
from typing import Any

from trackref3d import __version__, storage
from trackref3d.dataset.records import ConsensusDataset, MaskRecord
from trackref3d.dataset.store import SCHEMA_VERSION, is_dataset_scene, list_scenes, read_dataset, read_manifest
from trackref3d.errors import ConfigError, StorageError

REF_LERF_JSON = "json"
REF_LERF_MASKS = "gt_mask"
#: The export formats, as ``trackref3d dataset export --format`` and the API name them.
FORMATS = ("coco", "ref-lerf")


class OutputExistsError(StorageError):
    """An export's output location is taken and replacing it was not asked for."""


def _file_name(view_id: str, image_uri: str | None) -> str:
    ext = posixpath.splitext(str(image_uri))[1] if image_uri else ""
    return f"{view_id}{ext or '.png'}"


def to_coco(ds: ConsensusDataset, *, compressed: bool = True) -> dict:
    """The dataset as one COCO instance-segmentation document (see the module docstring)."""
    images, image_ids = [], {}
    for k, v in enumerate(ds.views, start=1):
        image_ids[v.view_id] = k
        images.append(
            {
                "id": k,
                "file_name": _file_name(v.view_id, v.image_uri),
                "width": v.width,
                "height": v.height,
                "view_id": v.view_id,
                "image_uri": v.image_uri,
            }
        )
    labels = sorted({t.canonical_label for t in ds.tracks})
    category_ids = {name: j for j, name in enumerate(labels, start=1)}
    annotations: list[dict[str, Any]] = []
    for m in ds.masks:
        if not m.tracked or m.canonical_label is None:
            continue
        x1, y1, x2, y2 = m.bbox
        ann = {
            "id": len(annotations) + 1,
            "image_id": image_ids[m.view_id],
            "category_id": category_ids[m.canonical_label],
            "bbox": [x1, y1, x2 - x1, y2 - y1],
            "iscrowd": 0,
            "score": m.score,
            "track_id": m.track_id,
            "mask_id": m.mask_id,
            "raw_label": m.raw_label,
            "cluster_label": m.cluster_label,
        }
        if m.rle is not None:
            ann["segmentation"] = m.rle.to_coco(compressed=compressed)
            ann["area"] = m.rle.area()
        else:
            ann["area"] = float((x2 - x1) * (y2 - y1))
        annotations.append(ann)
    tracks = [
        {
            "track_id": t.track_id,
            "category_id": category_ids[t.canonical_label],
            "canonical_label": t.canonical_label,
            "agreement": t.agreement,
            "keyframe_view": t.keyframe_view,
            "n_views": t.n_views,
            "descriptions": list(t.descriptions),
            "aliases": list(t.aliases),
        }
        for t in ds.tracks
    ]
    return {
        "info": {
            "description": f"trackref3d consensus dataset {ds.name}/{ds.scene_id}",
            "version": str(SCHEMA_VERSION),
            "trackref3d_version": __version__,
            "scene_id": ds.scene_id,
            "scene_hash": ds.scene_hash,
        },
        "images": images,
        "categories": [{"id": category_ids[n], "name": n, "supercategory": ""} for n in labels],
        "annotations": annotations,
        "tracks": tracks,
    }


def write_coco(ds: ConsensusDataset, uri: str, *, compressed: bool = True, overwrite: bool = False) -> str:
    """Write :func:`to_coco` as one JSON file at ``uri`` (local: temp file + rename; S3: one PUT);
    an existing file is replaced only with ``overwrite``. Returns ``uri``."""
    check_output(uri, "coco", overwrite=overwrite)
    storage.write_json(uri, to_coco(ds, compressed=compressed), indent=None)
    return uri


def frame_name(index: int) -> str:
    """``frame_00001`` for the first view (Ref-LERF numbering starts at 1)."""
    return f"frame_{index:05d}"


def ref_lerf_documents(ds: ConsensusDataset) -> dict[str, tuple[dict, list[tuple[str, MaskRecord]]]]:
    """Per frame name: its JSON document and the ``(relative mask path, mask)`` pairs it refers to."""
    by_view: dict[str, list[MaskRecord]] = {}
    for m in ds.masks:
        if m.tracked and m.rle is not None:
            by_view.setdefault(m.view_id, []).append(m)
    tracks = {t.track_id: t for t in ds.tracks}
    out = {}
    for k, v in enumerate(ds.views, start=1):
        frame = frame_name(k)
        objects, files = [], []
        for m in by_view.get(v.view_id, []):
            t = tracks[m.track_id]
            path = f"{REF_LERF_MASKS}/{frame}/track_{m.track_id:04d}.png"
            objects.append(
                {
                    "category": t.canonical_label,
                    "segmentation": path,
                    "sentence": list(t.descriptions) or [t.canonical_label],
                    "track_id": t.track_id,
                    "aliases": list(t.aliases),
                }
            )
            files.append((path, m))
        info = {"name": v.view_id, "frame": k, "width": v.width, "height": v.height, "image_uri": v.image_uri}
        out[frame] = ({"info": info, "objects": objects}, files)
    return out


def write_ref_lerf(ds: ConsensusDataset, uri: str, *, overwrite: bool = False) -> str:
    """Publish the Ref-LERF layout of ``ds`` at ``uri`` (atomically: ``_SUCCESS`` last); returns
    the published URI. An existing folder is replaced only with ``overwrite``, and only when it is
    empty or holds an earlier export (see :func:`check_output`)."""
    check_output(uri, "ref-lerf", overwrite=overwrite)
    docs = ref_lerf_documents(ds)
    marker = {
        "format": "ref-lerf",
        "scene_id": ds.scene_id,
        "scene_hash": ds.scene_hash,
        "frames": len(docs),
        "objects": sum(len(files) for _doc, files in docs.values()),
        "categories": len({obj["category"] for doc, _files in docs.values() for obj in doc["objects"]}),
    }
    with storage.publish(uri, overwrite=overwrite, marker=marker) as stage:
        for frame, (doc, files) in docs.items():
            storage.write_json(stage.path(REF_LERF_JSON, f"{frame}.json"), doc)
            for path, m in files:
                if m.rle is None:  # ref_lerf_documents lists only masks with an RLE
                    raise ValueError(f"mask {m.mask_id} of view {m.view_id!r} has no RLE")
                storage.write_image(stage.path(*path.split("/")), m.rle.decode())
    return stage.destination


def check_output(uri: str, fmt: str, *, overwrite: bool) -> None:
    """Raise unless an export in ``fmt`` may be written at ``uri``.

    COCO writes one file: a folder there is refused, an existing file needs ``overwrite``.
    Ref-LERF writes a folder: a file there is refused, an existing folder needs ``overwrite`` and
    must be empty or hold only an earlier export's members (``json/``, ``gt_mask/``, ``_SUCCESS``),
    so a mistyped ``out`` never replaces an unrelated folder.
    """
    check_format(fmt)
    if not storage.exists(uri):
        return
    if fmt == "coco":
        if storage.is_dir(uri):
            raise StorageError(uri, "is a folder; the output of a COCO export is the JSON file to write")
        if not overwrite:
            raise OutputExistsError(uri, "already exists (pass --overwrite / overwrite=True to replace it)")
        return
    if not storage.is_dir(uri):
        raise StorageError(uri, "is a file; the output of a Ref-LERF export is a folder")
    if not overwrite:
        raise OutputExistsError(uri, "already exists (pass --overwrite / overwrite=True to replace it)")
    other = [n for n in storage.list_dir(uri) if n not in (REF_LERF_JSON, REF_LERF_MASKS, storage.SUCCESS_MARKER)]
    if other:
        shown = ", ".join(other[:5]) + (", ..." if len(other) > 5 else "")
        raise StorageError(uri, f"holds {shown}: not an earlier Ref-LERF export, so it is not replaced (choose another out)")


def check_format(fmt: str) -> None:
    """Raise ConfigError unless ``fmt`` is one of :data:`FORMATS`."""
    if fmt not in FORMATS:
        raise ConfigError("--format", f"unknown export format {fmt!r} (known: {', '.join(FORMATS)})")


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export_dataset` published: the ``format``, its ``uri``, the scene it came from
    (``dataset_uri``, ``scene_id``) and ``counts`` (COCO: images, annotations, categories;
    Ref-LERF: frames, objects, categories)."""

    format: str
    uri: str
    dataset_uri: str
    scene_id: str
    counts: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "kind": "export",
            "format": self.format,
            "uri": self.uri,
            "dataset_uri": self.dataset_uri,
            "scene_id": self.scene_id,
            "counts": dict(self.counts),
        }


def resolve_scene(uri: str) -> str:
    """The published scene ``uri`` names: the scene itself, or a dataset folder's only scene.

    Raises StorageError for a folder without published scenes or with several (naming them).
    Whether the scene itself is published is left to :func:`~trackref3d.dataset.read_dataset`.
    """
    uri = storage.normalize(uri)
    if is_dataset_scene(uri) or not storage.is_dir(uri) or storage.exists(storage.join(uri, "manifest.json")):
        return uri
    scenes = list_scenes(uri)
    if not scenes:
        raise StorageError(uri, "holds no published scene (expected <root>/<dataset>/<scene>/ with a _SUCCESS marker)")
    if len(scenes) > 1:
        raise StorageError(
            uri, f"holds {len(scenes)} scenes ({', '.join(scenes)}): name one, e.g. {storage.join(uri, scenes[0])}"
        )
    return storage.join(uri, scenes[0])


def export_dataset(uri: str, fmt: str, out: str, *, overwrite: bool = False) -> ExportResult:
    """Export the published scene at ``uri`` (or a dataset folder's only scene) as ``fmt`` to ``out``.

    Raises ConfigError for an unknown format, StorageError / NotPublishedError for a missing or
    unpublished scene, OutputExistsError for an existing ``out`` without ``overwrite`` (checked
    before the dataset is read, and again just before writing).
    """
    check_format(fmt)
    scene = resolve_scene(uri)
    read_manifest(scene)  # a missing or unpublished scene is reported before anything about ``out``
    out = storage.normalize(out)
    check_output(out, fmt, overwrite=overwrite)
    ds = read_dataset(scene)
    if fmt == "coco":
        doc = to_coco(ds)
        check_output(out, fmt, overwrite=overwrite)
        storage.write_json(out, doc, indent=None)
        counts = {k: len(doc[k]) for k in ("images", "annotations", "categories")}
        return ExportResult(fmt, out, scene, ds.scene_id, counts)
    published = write_ref_lerf(ds, out, overwrite=overwrite)
    marker = storage.read_json(storage.join(published, storage.SUCCESS_MARKER))
    counts = {k: int(marker[k]) for k in ("frames", "objects", "categories")}
    return ExportResult(fmt, published, scene, ds.scene_id, counts)
