"""Publishing and reading consensus datasets: Parquet + ``manifest.json`` + ``_SUCCESS``.

Layout of a dataset ``<root>/<dataset>/`` (local disk or S3): one folder per published scene, and
beside them folders whose names start with ``_``, which no scene id may (:func:`check_name`), so
:func:`list_scenes` never takes them for scenes::

    <root>/<dataset>/
      <scene_id>/                   a published scene (below)
      _cache/<stage>/...            the per-view stage cache (:mod:`trackref3d.pipeline.cache`)
      _jobs/<job id>.json           label jobs' summaries
      _fields/<scene_id>/field.pt   referring fields published by train jobs (:func:`field_uri`), with
                                    field.pt.manifest.json, field.pt._SUCCESS and, while one trains,
                                    .staging-field.pt/ beside it (:mod:`trackref3d.field.publish`)
      _fields/_jobs/<job id>.json   train jobs' summaries

A scene's folder is published atomically by :func:`trackref3d.storage.publish`, so ``_SUCCESS`` is
written last::

    <root>/<dataset>/<scene_id>/
      manifest.json    format, schema_version, trackref3d version, dataset, scene {id, content_hash, uri},
                       backends (specs + versions), consensus (thresholds and switches), tracking
                       (tracker, stats), counts, timings (s), files {name: {rows, sha256}}, content_hash
      views.parquet    view_id, image_uri, width, height, K (9 float64, row-major), world_to_camera (16, row-major)
      masks.parquet    view_id, mask_id, track_id (-1: untracked), raw_label, cluster_label, canonical_label,
                       score (float32), bbox (4 float32: x1 y1 x2 y2 px), area, rle (COCO compressed string,
                       size = the view's height x width; null without a mask)
      tracks.parquet   track_id, canonical_label, agreement, label_histogram (map), cluster_histogram (map),
                       keyframe_view, descriptions (list), aliases (list), n_views (the views the
                       track has a mask in, at most one mask per view: its view count), score,
                       centroid (3 float64 | null), extent (3 | null), support_size (int | null);
                       labelled with a lexicon also sense (JSON of :class:`~trackref3d.language.lexicon.Sense`
                       | null: name, offset, lexname, gloss, synonyms, hypernyms, generic, plurals). The
                       column is absent without one, so such a dataset is what it was before lexicons.
      _SUCCESS         {"schema_version", "content_hash"}

Reproducible: rows are sorted (capture order, ``mask_id``; ``track_id``), histograms by count
then label, and the files are written with fixed options, so equal inputs give byte-identical
Parquet files; ``content_hash`` (SHA-256 over the three files) identifies the content, and the
manifest's timings are the only part that changes between equal runs.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from typing import Any

import numpy as np

from trackref3d import __version__, storage
from trackref3d.dataset.records import ConsensusDataset, MaskRecord, TrackRecord, ViewRecord
from trackref3d.errors import ConfigError, FormatError, StorageError
from trackref3d.language.lexicon import Sense
from trackref3d.rle import RLE, compress_counts, decompress_counts

FORMAT = "trackref3d.consensus-dataset"
SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
FILES = ("views.parquet", "masks.parquet", "tracks.parquet")
CACHE_DIR = "_cache"
JOBS_DIR = "_jobs"
FIELDS_DIR = "_fields"
FIELD_FILE = "field.pt"
_META_KEY = b"trackref3d.dataset"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")


class NotPublishedError(StorageError):
    """A dataset folder exists (or is being written) but has no ``_SUCCESS`` marker."""


def _schemas(sense: bool = False):
    import pyarrow as pa

    f32, f64, i32, i64, s = pa.float32(), pa.float64(), pa.int32(), pa.int64(), pa.string()
    hist = pa.map_(s, i32)
    return {
        "views.parquet": pa.schema(
            [
                ("view_id", s),
                ("image_uri", s),
                ("width", i32),
                ("height", i32),
                ("K", pa.list_(f64)),
                ("world_to_camera", pa.list_(f64)),
            ]
        ),
        "masks.parquet": pa.schema(
            [
                ("view_id", s),
                ("mask_id", i32),
                ("track_id", i64),
                ("raw_label", s),
                ("cluster_label", s),
                ("canonical_label", s),
                ("score", f32),
                ("bbox", pa.list_(f32)),
                ("area", i64),
                ("rle", s),
            ]
        ),
        "tracks.parquet": pa.schema(
            [
                ("track_id", i64),
                ("canonical_label", s),
                ("agreement", f64),
                ("label_histogram", hist),
                ("cluster_histogram", hist),
                ("keyframe_view", s),
                ("descriptions", pa.list_(s)),
                ("aliases", pa.list_(s)),
                ("n_views", i32),
                ("score", f64),
                ("centroid", pa.list_(f64)),
                ("extent", pa.list_(f64)),
                ("support_size", i64),
            ]
            + ([("sense", s)] if sense else [])
        ),
    }


def _hist(h: dict[str, int]) -> list[tuple[str, int]]:
    return sorted(h.items(), key=lambda kv: (-kv[1], kv[0]))


def _rows_major(matrix: tuple[tuple[float, ...], ...]) -> list[float]:
    return [float(x) for row in matrix for x in row]


def _opt(vec: tuple[float, ...] | None) -> list[float] | None:
    return None if vec is None else list(vec)


def dataset_tables(ds: ConsensusDataset) -> dict:
    """The three ``pyarrow.Table`` s of a dataset, by file name, in their stored form."""
    import pyarrow as pa

    lexical = any(t.sense is not None for t in ds.tracks)
    rows = {
        "views.parquet": [
            {
                "view_id": v.view_id,
                "image_uri": v.image_uri,
                "width": v.width,
                "height": v.height,
                "K": _rows_major(v.K),
                "world_to_camera": _rows_major(v.world_to_camera),
            }
            for v in ds.views
        ],
        "masks.parquet": [
            {
                "view_id": m.view_id,
                "mask_id": m.mask_id,
                "track_id": m.track_id,
                "raw_label": m.raw_label,
                "cluster_label": m.cluster_label,
                "canonical_label": m.canonical_label,
                "score": m.score,
                "bbox": list(m.bbox),
                "area": m.area,
                "rle": None if m.rle is None else compress_counts(m.rle.counts),
            }
            for m in ds.masks
        ],
        "tracks.parquet": [
            {
                "track_id": t.track_id,
                "canonical_label": t.canonical_label,
                "agreement": t.agreement,
                "label_histogram": _hist(t.label_histogram),
                "cluster_histogram": _hist(t.cluster_histogram),
                "keyframe_view": t.keyframe_view,
                "descriptions": list(t.descriptions),
                "aliases": list(t.aliases),
                "n_views": t.n_views,
                "score": t.score,
                "centroid": _opt(t.centroid),
                "extent": _opt(t.extent),
                "support_size": t.support_size,
                **({"sense": _sense_json(t.sense)} if lexical else {}),
            }
            for t in ds.tracks
        ],
    }
    out = {}
    for name, schema in _schemas(lexical).items():
        meta = json.dumps({"format": FORMAT, "schema_version": SCHEMA_VERSION, "table": name.split(".")[0]}).encode()
        schema = schema.with_metadata({_META_KEY: meta})
        out[name] = pa.Table.from_pylist(rows[name], schema=schema)
    return out


def _sense_json(sense: Sense | None) -> str | None:
    return None if sense is None else json.dumps(sense.to_dict(), sort_keys=True)


def _sense_of(text: str | None, where: str) -> Sense | None:
    if text is None:
        return None
    try:
        d = json.loads(text)
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return Sense(**fields)
    except (ValueError, TypeError) as exc:
        raise FormatError(where, f"malformed sense {text[:80]!r} ({exc})") from exc


def _parquet_bytes(table) -> bytes:
    import pyarrow.parquet as pq

    sink = io.BytesIO()
    pq.write_table(table, sink, compression="zstd", compression_level=3, use_dictionary=True, write_statistics=True)
    return sink.getvalue()


def check_name(name: str, what: str) -> str:
    """A dataset or scene name usable as one path segment on every store, or ConfigError."""
    name = str(name)
    if not _NAME.match(name):
        raise ConfigError(
            what, f"{name!r} is not a usable name (letters, digits, '.', '_', '-'; not starting with '.', '_' or '-')"
        )
    return name


def scene_uri(root: str, dataset: str, scene_id: str) -> str:
    """``<root>/<dataset>/<scene_id>``: where a scene's dataset is published."""
    return storage.join(root, check_name(dataset, "dataset name"), check_name(scene_id, "scene id"))


def field_uri(dataset_uri: str, scene_id: str) -> str:
    """``<dataset_uri>/_fields/<scene_id>/field.pt``: where a train job publishes a scene's field by default."""
    return storage.join(dataset_uri, FIELDS_DIR, scene_id, FIELD_FILE)


def manifest_of(ds: ConsensusDataset, files: dict[str, dict]) -> dict:
    """The manifest for ``ds``; ``files`` maps each file name to ``{"rows", "sha256"}``."""
    content = hashlib.sha256()
    for name in FILES:
        content.update(name.encode() + b"\0" + files[name]["sha256"].encode() + b"\n")
    return {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "trackref3d_version": __version__,
        "dataset": ds.name,
        "scene": {"id": ds.scene_id, "content_hash": ds.scene_hash, "uri": ds.scene_uri},
        "backends": ds.backends,
        "consensus": ds.consensus,
        "tracking": ds.tracking,
        "counts": ds.counts(),
        "timings": ds.timings,
        "quarantined": ds.quarantined,
        "files": files,
        "content_hash": content.hexdigest(),
    }


def write_dataset(ds: ConsensusDataset, root: str, *, overwrite: bool = False) -> str:
    """Publish ``ds`` at ``<root>/<ds.name>/<ds.scene_id>`` atomically; returns that URI.

    Raises StorageError if it is already published (unless ``overwrite``), ConfigError for a
    name that cannot be a path segment. On any failure nothing published changes.
    """
    dest = scene_uri(root, ds.name, ds.scene_id)
    if not overwrite and storage.is_published(dest):
        raise StorageError(dest, "a dataset is already published here (pass overwrite to replace it)")
    blobs = {name: _parquet_bytes(table) for name, table in dataset_tables(ds).items()}
    rows = {"views.parquet": len(ds.views), "masks.parquet": len(ds.masks), "tracks.parquet": len(ds.tracks)}
    files = {name: {"rows": rows[name], "sha256": hashlib.sha256(blobs[name]).hexdigest()} for name in FILES}
    manifest = manifest_of(ds, files)
    marker = {"schema_version": SCHEMA_VERSION, "content_hash": manifest["content_hash"]}
    with storage.publish(dest, overwrite=overwrite, marker=marker) as stage:
        for name in FILES:
            storage.write_bytes(stage.path(name), blobs[name])
        storage.write_json(stage.path(MANIFEST), manifest)
    return dest


def list_scenes(dataset_uri: str) -> list[str]:
    """Ids of the published scenes under ``<root>/<dataset>``: unpublished and staging folders are
    ignored, and so are other published outputs kept there (a Ref-LERF export has no manifest)."""
    names = storage.list_dir(dataset_uri)
    return [n for n in names if not n.startswith((".", "_")) and is_dataset_scene(storage.join(dataset_uri, n))]


def is_dataset_scene(uri: str) -> bool:
    """True when ``uri`` is a published scene of a consensus dataset."""
    return storage.is_published(uri) and storage.exists(storage.join(uri, MANIFEST))


# --------------------------------------------------------------------------- reading


def read_manifest(uri: str) -> dict:
    """The checked manifest of the published scene at ``uri``."""
    uri = storage.normalize(uri)
    if not storage.is_published(uri):
        if storage.exists(uri):
            raise NotPublishedError(uri, "is not a published dataset (no _SUCCESS marker: a write is in progress or failed)")
        raise StorageError(uri, "does not exist")
    where = storage.join(uri, MANIFEST)
    m = storage.read_json(where)
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise FormatError(
            where, f"not a consensus dataset manifest (format is {m.get('format') if isinstance(m, dict) else m!r})"
        )
    version = m.get("schema_version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise FormatError(where, f"schema_version must be an integer, got {version!r}")
    if version != SCHEMA_VERSION:
        newer = "newer" if version > SCHEMA_VERSION else "older"
        raise FormatError(where, f"schema version {version} ({newer} than this trackref3d's {SCHEMA_VERSION}): cannot read it")
    for key, kind in (("scene", dict), ("files", dict), ("dataset", str)):
        if not isinstance(m.get(key), kind):
            raise FormatError(where, f"'{key}' is missing or not a {kind.__name__}")
    for name in FILES:
        if not isinstance(m["files"].get(name), dict) or "sha256" not in m["files"][name]:
            raise FormatError(where, f"'files' does not list {name} with its sha256")
    return m


def _table(uri: str, name: str, manifest: dict, optional: tuple[str, ...] = ()):
    """``(where, columns, rows)`` of a file; the ``optional`` columns of :func:`_schemas`' lexical schema
    are read when present (checked for type) and absent from ``columns`` otherwise."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    where = storage.join(uri, name)
    data = storage.read_bytes(where)
    if hashlib.sha256(data).hexdigest() != manifest["files"][name]["sha256"]:
        raise FormatError(
            where, "content does not match the manifest's sha256 (the file was changed or truncated after publishing)"
        )
    try:
        table = pq.read_table(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError) as exc:
        raise FormatError(where, f"not a readable Parquet file ({exc})") from exc
    expected = [f for f in _schemas(sense=True)[name] if f.name not in optional or f.name in table.column_names]
    missing = [f.name for f in expected if f.name not in table.column_names]
    if missing:
        raise FormatError(where, f"missing column(s) {', '.join(missing)}")
    for f in expected:
        got = table.schema.field(f.name).type
        if not got.equals(f.type):
            raise FormatError(where, f"column '{f.name}' has type {got}, expected {f.type}")
    return where, {f.name: table.column(f.name).to_pylist() for f in expected}, table.num_rows


def _need(where: str, i: int, row: dict, keys: tuple[str, ...]) -> None:
    for k in keys:
        if row[k] is None:
            raise FormatError(where, f"row {i}: '{k}' is null")


def _rows(cols: dict, n: int) -> list[dict]:
    return [{k: v[i] for k, v in cols.items()} for i in range(n)]


def read_dataset(uri: str) -> ConsensusDataset:
    """The published scene at ``uri`` (``<root>/<dataset>/<scene_id>``).

    Raises NotPublishedError for a folder without ``_SUCCESS``, FormatError naming the file for a
    wrong schema version, missing or mistyped columns, changed files or inconsistent rows.
    """
    uri = storage.normalize(uri)
    m = read_manifest(uri)
    where, cols, n = _table(uri, "views.parquet", m)
    views = []
    for i, r in enumerate(_rows(cols, n)):
        _need(where, i, r, ("view_id", "width", "height", "K", "world_to_camera"))
        try:
            views.append(ViewRecord(r["view_id"], r["image_uri"], r["width"], r["height"], r["K"], r["world_to_camera"]))
        except ValueError as exc:
            raise FormatError(where, f"row {i}: {exc}") from exc
    sizes = {v.view_id: (v.height, v.width) for v in views}
    if len(sizes) != len(views):
        raise FormatError(where, "a view_id appears twice")
    where, cols, n = _table(uri, "tracks.parquet", m, optional=("sense",))
    tracks = []
    for i, r in enumerate(_rows(cols, n)):
        _need(where, i, r, ("track_id", "canonical_label", "agreement", "keyframe_view", "n_views"))
        if r["keyframe_view"] not in sizes:
            raise FormatError(where, f"row {i}: keyframe_view {r['keyframe_view']!r} is not in views.parquet")
        try:
            tracks.append(
                TrackRecord(
                    r["track_id"],
                    r["canonical_label"],
                    r["agreement"],
                    dict(r["label_histogram"] or []),
                    r["keyframe_view"],
                    tuple(r["descriptions"] or ()),
                    tuple(r["aliases"] or ()),
                    r["n_views"],
                    dict(r["cluster_histogram"] or []),
                    r["score"] or 0.0,
                    r["centroid"],
                    r["extent"],
                    r["support_size"],
                    _sense_of(r.get("sense"), f"{where} row {i}"),
                )
            )
        except ValueError as exc:
            raise FormatError(where, f"row {i}: {exc}") from exc
    track_ids = {t.track_id for t in tracks}
    if len(track_ids) != len(tracks):
        raise FormatError(where, "a track_id appears twice")
    where, cols, n = _table(uri, "masks.parquet", m)
    masks = []
    for i, r in enumerate(_rows(cols, n)):
        _need(where, i, r, ("view_id", "mask_id", "track_id", "raw_label", "score", "bbox"))
        size = sizes.get(r["view_id"])
        if size is None:
            raise FormatError(where, f"row {i}: view {r['view_id']!r} is not in views.parquet")
        if r["track_id"] >= 0 and r["track_id"] not in track_ids:
            raise FormatError(where, f"row {i}: track {r['track_id']} is not in tracks.parquet")
        try:
            rle = None
            if r["rle"] is not None:
                rle = RLE(size[0], size[1], decompress_counts(r["rle"], f"{where} row {i}"))
            masks.append(
                MaskRecord(
                    r["view_id"],
                    r["mask_id"],
                    r["track_id"],
                    r["raw_label"],
                    r["cluster_label"],
                    r["canonical_label"],
                    r["score"],
                    tuple(r["bbox"]),
                    r["area"],
                    rle,
                )
            )
        except ValueError as exc:
            raise FormatError(where, f"row {i}: {exc}") from exc
    scene = m["scene"]
    return ConsensusDataset(
        name=m["dataset"],
        scene_id=str(scene.get("id")),
        scene_hash=str(scene.get("content_hash")),
        views=tuple(views),
        masks=tuple(masks),
        tracks=tuple(tracks),
        scene_uri=scene.get("uri"),
        backends=m.get("backends") or {},
        consensus=m.get("consensus") or {},
        tracking=m.get("tracking") or {},
        timings=m.get("timings") or {},
        quarantined=m.get("quarantined") or {},
    )


def mask_array(ds: ConsensusDataset, mask: MaskRecord) -> np.ndarray:
    """Bool ``(height, width)`` of a mask row (all False when it has no RLE)."""
    v = ds.view(mask.view_id)
    return mask.rle.decode() if mask.rle is not None else np.zeros((v.height, v.width), bool)
