"""The per-view stage cache: detections and masks kept in object storage between runs.

Layout: ``<root>/<dataset>/_cache/<stage>/<scene hash[:16]>/<key>.parquet``, one small Parquet file
(the detections table of :mod:`trackref3d.perception.records`) per view and stage. The key hashes
the scene's content hash, the view id and the stage's *backend fingerprint*
(:func:`backend_fingerprint`: the spec, the batch size and device that shape the result, package
versions and the weights folder's file listing). Anything that could change the output changes
the key, so a cached entry is always the output an uninterrupted run would compute.

Writes are atomic (:func:`trackref3d.storage.write_bytes`: rename on local disk, one PUT on S3):
a process killed mid-write leaves no entry, and an entry that does not parse is treated as
missing and recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass

from trackref3d import storage
from trackref3d.dataset.store import CACHE_DIR, check_name
from trackref3d.errors import TrackRef3DError
from trackref3d.perception.records import ViewDetections, from_table, to_table
from trackref3d.versions import package_versions

_FINGERPRINT_PACKAGES = ("torch", "transformers", "numpy")


def _weights_listing(path: str | None) -> list[tuple[str, int, int]]:
    """(relative name, size, mtime ns) of the files of a local weights folder (or file); [] otherwise."""
    if not path or "://" in path or not os.path.exists(path):
        return []
    if os.path.isfile(path):
        st = os.stat(path)
        return [(os.path.basename(path), st.st_size, st.st_mtime_ns)]
    out = []
    for base, _, files in os.walk(path):
        for name in files:
            full = os.path.join(base, name)
            st = os.stat(full)
            out.append((os.path.relpath(full, path), st.st_size, st.st_mtime_ns))
    return sorted(out)


def backend_fingerprint(spec: str, *, batch_size: int, device: str | None, upstream: str | None = None) -> str:
    """A hex digest of everything that shapes a stage's per-view output.

    ``spec`` is the backend spec already resolved for the scene (:func:`~trackref3d.perception.registry.spec_for_scene`);
    ``upstream`` the fingerprint of the stage feeding this one (the detector's, for the segmenter).
    """
    from trackref3d.perception.registry import parse_spec

    versions = package_versions(_FINGERPRINT_PACKAGES)
    parsed = parse_spec(spec)
    doc = {
        "spec": parsed.text,
        "weights": _weights_listing(parsed.path),
        "batch_size": int(batch_size),
        "device": device or "auto",
        "versions": versions,
        "upstream": upstream,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class StageCache:
    """Where one stage's per-view outputs of one scene live.

    Attributes:
        root: ``<root>/<dataset>/_cache``.
        stage: ``detect`` or ``segment``.
        scene_hash: the scene's content hash.
        fingerprint: the stage's :func:`backend_fingerprint`.
    """

    root: str
    stage: str
    scene_hash: str
    fingerprint: str

    def uri(self, view_id: str) -> str:
        key = hashlib.sha256(f"{self.scene_hash}\0{view_id}\0{self.fingerprint}".encode()).hexdigest()[:40]
        return storage.join(self.root, self.stage, self.scene_hash[:16], f"{key}.parquet")

    def get(self, view_id: str) -> ViewDetections | None:
        """The cached output of ``view_id``, or None (absent, unreadable or for another view)."""
        uri = self.uri(view_id)
        try:
            if not storage.exists(uri):
                return None
            found = from_table(storage.read_parquet(uri), uri)
        except TrackRef3DError:
            return None  # a damaged entry is a missing one: the stage recomputes it
        return found.get(view_id)

    def get_many(self, view_ids: Iterable[str]) -> dict[str, ViewDetections]:
        out = {}
        for vid in view_ids:
            got = self.get(vid)
            if got is not None:
                out[vid] = got
        return out

    def put(self, detections: ViewDetections) -> None:
        import pyarrow as pa  # noqa: F401  (to_table needs it; imported here for a clear ImportError)

        storage.write_parquet(self.uri(detections.view_id), to_table([detections]))


def cache_root(out_root: str, dataset: str) -> str:
    """``<out_root>/<dataset>/_cache``."""
    return storage.join(out_root, check_name(dataset, "dataset name"), CACHE_DIR)


def count_entries(root: str, stage: str) -> int:
    """How many per-view entries ``stage`` holds under ``root`` (all scenes); 0 when there is no cache."""
    base = storage.join(root, stage)
    if not storage.exists(base):
        return 0
    return sum(
        1 for scene in storage.list_dir(base) for name in storage.list_dir(storage.join(base, scene)) if name.endswith(".parquet")
    )
