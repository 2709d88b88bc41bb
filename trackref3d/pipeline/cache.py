"""The per-view stage cache: detections, masks and Gaussian supports kept in object storage between runs.

Layout: ``<root>/<dataset>/_cache/<stage>/<scene hash[:16]>/<key>.parquet``, one small Parquet file
(the detections table of :mod:`trackref3d.perception.records`) per view and stage. The key hashes
the scene's content hash, the view id and the stage's *backend fingerprint*
(:func:`backend_fingerprint`: the spec, the batch size and device that shape the result, package
versions and the weights folder's file listing). Anything that could change the output changes
the key, so a cached entry is always the output an uninterrupted run would compute.

Supports (:class:`SupportsCache`) live at ``<root>/<dataset>/_cache/supports/<scene hash[:16]>/<key>.npz``,
one ``.npz`` of a view's :class:`~trackref3d.tracking.supports.ViewSupports` (exact arrays: ids int64,
shares and weights float32); the key hashes the scene hash, the view id, the view's masks
(:func:`masks_fingerprint`), the support settings (working resolution, thresholds, the method that
ran) and the versions of the packages that compute them.

Writes are atomic (:func:`trackref3d.storage.write_bytes`: rename on local disk, one PUT on S3):
a process killed mid-write leaves no entry, and an entry that does not parse is treated as
missing and recomputed.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

from trackref3d import storage
from trackref3d.dataset.store import CACHE_DIR, check_name
from trackref3d.errors import TrackRef3DError
from trackref3d.perception.records import ViewDetections, from_table, to_table
from trackref3d.versions import package_versions

_FINGERPRINT_PACKAGES = ("torch", "transformers", "numpy")
_SUPPORTS_PACKAGES = ("torch", "numpy", "gsplat")
#: The stage name of the supports entries under the cache root.
SUPPORTS_STAGE = "supports"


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


def masks_fingerprint(detections: ViewDetections) -> str:
    """A hex digest of a view's masks (their size and run lengths, in order): equal masks, equal
    digest, whichever run or cache they came from. ValueError for detections without masks."""
    if detections.masks is None:
        raise ValueError(f"view {detections.view_id!r} has no masks (run a segmenter)")
    h = hashlib.sha256(f"{detections.height}x{detections.width}:{len(detections.masks)}".encode())
    for m in detections.masks:
        counts = m.counts.astype("<u8", copy=False)
        h.update(len(counts).to_bytes(8, "little"))
        h.update(counts.tobytes())
    return h.hexdigest()


def encode_supports(supports: Any) -> bytes:
    """A :class:`~trackref3d.tracking.supports.ViewSupports` as ``.npz`` bytes (exact arrays)."""
    import numpy as np

    sups = supports.supports
    lengths = np.array([len(s.ids) for s in sups], dtype=np.int64)
    buf = io.BytesIO()
    np.savez(
        buf,
        view_id=np.array(supports.view_id),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        ids=np.concatenate([s.ids for s in sups]) if sups else np.zeros(0, np.int64),
        shares=np.concatenate([s.weights for s in sups]) if sups else np.zeros(0, np.float32),
        visible_ids=supports.visible.ids,
        visible_weights=supports.visible.weights,
    )
    return buf.getvalue()


def decode_supports(data: bytes, where: str) -> Any:
    """The :class:`~trackref3d.tracking.supports.ViewSupports` of :func:`encode_supports`' bytes;
    FormatError naming ``where`` when they do not decode."""
    import numpy as np

    from trackref3d.errors import FormatError
    from trackref3d.tracking.records import GaussianSupport
    from trackref3d.tracking.supports import ViewSupports

    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            offsets, ids, shares = z["offsets"], z["ids"], z["shares"]
            supports = tuple(GaussianSupport(ids[a:b], shares[a:b]) for a, b in zip(offsets[:-1], offsets[1:]))
            return ViewSupports(str(z["view_id"]), supports, GaussianSupport(z["visible_ids"], z["visible_weights"]))
    except (OSError, KeyError, ValueError, EOFError) as exc:
        raise FormatError(where, f"is not a supports entry: {exc}") from exc


@dataclass(frozen=True)
class SupportsCache:
    """Where the supports of one scene live, for one set of support settings.

    Attributes:
        root: ``<root>/<dataset>/_cache``.
        scene_hash: the scene's content hash.
        method: the supports method that runs (``csr`` or ``render``, already resolved).
        params: the settings (:class:`~trackref3d.pipeline.supports.SupportParams`, a dataclass).
    """

    root: str
    scene_hash: str
    method: str
    params: Any

    def uri(self, detections: ViewDetections) -> str:
        """The entry of the view of ``detections`` (keyed by its masks, module docstring)."""
        doc = {
            "scene": self.scene_hash,
            "view": detections.view_id,
            "masks": masks_fingerprint(detections),
            "params": {**asdict(self.params), "method": self.method},
            "versions": package_versions(_SUPPORTS_PACKAGES),
        }
        key = hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()[:40]
        return storage.join(self.root, SUPPORTS_STAGE, self.scene_hash[:16], f"{key}.npz")

    @staticmethod
    def has(uri: str) -> bool:
        """Whether ``uri`` holds an entry (writes are atomic; one damaged afterwards does not read,
        and its reader computes the view instead)."""
        try:
            return storage.exists(uri)
        except TrackRef3DError:
            return False

    @staticmethod
    def put(uri: str, supports: Any) -> None:
        storage.write_bytes(uri, encode_supports(supports))


def read_supports(uri: str, view_id: str | None = None) -> Any:
    """The :class:`~trackref3d.tracking.supports.ViewSupports` at ``uri``, or None when it is absent,
    damaged or (given ``view_id``) of another view."""
    try:
        if not storage.exists(uri):
            return None
        got = decode_supports(storage.read_bytes(uri), uri)
    except TrackRef3DError:
        return None
    return got if view_id is None or got.view_id == view_id else None


def cache_root(out_root: str, dataset: str) -> str:
    """``<out_root>/<dataset>/_cache``."""
    return storage.join(out_root, check_name(dataset, "dataset name"), CACHE_DIR)


def count_entries(root: str, stage: str) -> int:
    """How many per-view entries ``stage`` holds under ``root`` (all scenes); 0 when there is no cache."""
    base = storage.join(root, stage)
    if not storage.exists(base):
        return 0
    return sum(
        1
        for scene in storage.list_dir(base)
        for name in storage.list_dir(storage.join(base, scene))
        if name.endswith((".parquet", ".npz"))
    )
