"""Trained fields published like datasets: staged while training, then made visible in one step.

A field's URI is its checkpoint file (``<dir>/<name>``, e.g. ``<dataset>/_fields/<scene>/field.pt``),
the path users pass to ``query``, ``select``, ``eval`` and :func:`~trackref3d.field.load_predictor`.
Beside it::

    <dir>/<name>                    the published checkpoint (:mod:`trackref3d.field.checkpoint`)
    <dir>/<name>.manifest.json      format, version, the checkpoint's sha256 and size, dataset (URI, name,
                                    schema version, content hash), scene (id, URI, content hash, Gaussians'
                                    hash and count), text encoder, config (TrainConfig), steps, epochs,
                                    final_loss, views, texts, calibration (the logit offset training chose:
                                    :mod:`trackref3d.field.calibrate`), timings (s: prepare, train,
                                    calibrate, total), published_at,
                                    versions (trackref3d and the packages of
                                    :data:`~trackref3d.versions.VERSIONED_PACKAGES`)
    <dir>/<name>._SUCCESS           {"sha256", "steps"}: written last; without it the field is not published
    <dir>/.staging-<name>/          while a run trains: checkpoint.pt (saved after every epoch: what
                                    ``--resume`` continues) and progress.json (phase, step, total_steps,
                                    epoch, loss, the trainer's host/pid/heartbeat)

Publishing (:func:`publish_field`) removes the old marker, moves the staged checkpoint onto
``<name>``, writes the manifest and then the marker, and removes the staging folder. Until then an
older published field stays as it was, readable; between the first and the last step readers see
no published field (as for a dataset being replaced). :func:`load_published` reads a field only
when its marker is there and names the checkpoint's sha256. A checkpoint with neither marker nor
manifest (written before fields were published) is read when it records a finished run.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass

from trackref3d import storage
from trackref3d.dataset.store import NotPublishedError
from trackref3d.errors import FormatError, StorageError
from trackref3d.liveness import is_alive, owner

MANIFEST_FORMAT = "trackref3d.field-manifest"
MANIFEST_VERSION = 1
STAGED_CHECKPOINT = "checkpoint.pt"
PROGRESS = "progress.json"
#: ``FieldState.status``: published, a run training, a run's staged checkpoint left by a dead trainer, nothing.
PUBLISHED, TRAINING, INTERRUPTED, ABSENT = "published", "training", "interrupted", "absent"


class FieldNotPublishedError(NotPublishedError):
    """A field URI holds no published field: a run is training or was interrupted, or a publish is under way."""


@dataclass(frozen=True)
class FieldPaths:
    """Where the members of the field at ``field`` live (see the module docstring)."""

    field: str
    manifest: str
    marker: str
    staging: str
    staged: str
    progress: str

    @classmethod
    def of(cls, uri: str) -> FieldPaths:
        uri = storage.normalize(uri)
        name, folder = storage.basename(uri), storage.parent(uri)
        staging = storage.join(folder, f"{storage.STAGING_PREFIX}{name}")
        return cls(
            field=uri,
            manifest=f"{uri}.manifest.json",
            marker=f"{uri}.{storage.SUCCESS_MARKER}",
            staging=staging,
            staged=storage.join(staging, STAGED_CHECKPOINT),
            progress=storage.join(staging, PROGRESS),
        )


@dataclass(frozen=True)
class FieldState:
    """What is at a field URI, read without loading a checkpoint (:func:`field_state`).

    ``status``: ``published`` (the marker is there), else ``training`` (a staged run whose trainer
    is alive), ``interrupted`` (a staged run whose trainer is gone) or ``absent``. ``manifest``: the
    published field's manifest (None unless published). ``progress``: the staged run's
    progress.json (None without one): it also says when a published field is being retrained.
    ``legacy``: a checkpoint without marker or manifest is at the URI (its run is unknown until loaded).
    """

    status: str
    manifest: dict | None = None
    progress: dict | None = None
    legacy: bool = False

    @property
    def training(self) -> bool:
        """True while a live run trains this field (whether or not an older one is published)."""
        return self.progress is not None and is_alive(self.progress.get("trainer"))


def field_state(uri: str) -> FieldState:
    """The :class:`FieldState` at ``uri``: a few small reads (the marker, the manifest, progress.json)."""
    paths = FieldPaths.of(uri)
    progress = read_progress(uri)
    if storage.exists(paths.marker):
        manifest = storage.read_json(paths.manifest) if storage.exists(paths.manifest) else None
        return FieldState(PUBLISHED, manifest=manifest, progress=progress)
    legacy = storage.exists(paths.field) and not storage.exists(paths.manifest)
    if progress is not None or storage.exists(paths.staged):
        alive = progress is not None and is_alive(progress.get("trainer"))
        return FieldState(TRAINING if alive else INTERRUPTED, progress=progress, legacy=legacy)
    return FieldState(ABSENT, legacy=legacy)


def read_progress(uri: str) -> dict | None:
    """The staged run's progress.json of the field at ``uri`` (None without one, or when unreadable mid-write)."""
    where = FieldPaths.of(uri).progress
    try:
        got = storage.read_json(where) if storage.exists(where) else None
    except FormatError:
        return None
    return got if isinstance(got, dict) else None


def write_progress(uri: str, phase: str, step: int, total_steps: int, epoch: float, loss: float | None) -> None:
    """Record a staged run's progress (``phase``: ``prepare`` or ``train``) with this process as its trainer."""
    record = {"phase": phase, "step": int(step), "total_steps": int(total_steps), "epoch": float(epoch), "loss": loss}
    storage.write_json(FieldPaths.of(uri).progress, {**record, "trainer": owner()})


def discard_staging(uri: str) -> None:
    """Remove a staged run of the field at ``uri`` (a fresh run starts over)."""
    storage.remove(FieldPaths.of(uri).staging, recursive=True)


def field_manifest(trainer, timings: dict[str, float], data: bytes) -> dict:
    """The manifest of ``trainer``'s field, whose checkpoint bytes are ``data``."""
    from trackref3d.field.checkpoint import scene_record  # torch: only where a trainer publishes
    from trackref3d.versions import package_versions

    last = trainer.history[-1] if trainer.history else {}
    return {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "checkpoint": {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)},
        "dataset": dict(trainer.dataset_version),
        "scene": scene_record(trainer),
        "text_encoder": trainer.encoder_spec,
        "config": trainer.config.to_dict(),
        "steps": int(trainer.step),
        "epochs": float(trainer.epoch),
        "final_loss": last.get("loss"),
        "views": len(trainer.view_ids),
        "texts": len(trainer.data.texts),
        "calibration": None if trainer.calibration is None else dict(trainer.calibration),
        "timings": {k: round(float(v), 3) for k, v in timings.items()},
        "published_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": package_versions(),
    }


def publish_field(uri: str, manifest: dict) -> None:
    """Publish the staged checkpoint of the field at ``uri`` with ``manifest`` (see the module docstring)."""
    paths = FieldPaths.of(uri)
    storage.remove(paths.marker)  # from here until the new marker, readers see no published field
    storage.write_json(paths.manifest, manifest)  # first: a checkpoint beside a manifest and no marker is unpublished
    storage.move(paths.staged, paths.field)
    storage.write_json(paths.marker, {"sha256": manifest["checkpoint"]["sha256"], "steps": manifest["steps"]})
    storage.remove(paths.staging, recursive=True)


def load_published(uri: str) -> dict:
    """The checked checkpoint state of the published field at ``uri``.

    Raises FieldNotPublishedError when the marker is missing (a run training, interrupted, or a publish
    under way) or names other content than the checkpoint's; StorageError when nothing is there.
    """
    from trackref3d.field.checkpoint import finished, parse_checkpoint

    paths = FieldPaths.of(uri)
    if storage.exists(paths.marker):
        marker = storage.read_json(paths.marker)
        data = storage.read_bytes(paths.field)
        if not isinstance(marker, dict) or marker.get("sha256") != hashlib.sha256(data).hexdigest():
            raise FieldNotPublishedError(
                uri, f"the checkpoint is not the one {paths.marker} publishes (it was changed, or a publish is under way)"
            )
        return parse_checkpoint(data, uri)
    if not storage.exists(paths.field):
        state = field_state(uri)
        if state.status in (TRAINING, INTERRUPTED):
            raise FieldNotPublishedError(uri, _unpublished(state))
        raise StorageError(uri, "does not exist")
    if storage.exists(paths.manifest):
        raise FieldNotPublishedError(uri, f"not published (no {paths.marker}: a publish is under way or failed)")
    state_dict = parse_checkpoint(storage.read_bytes(paths.field), uri)  # written before fields were published
    if not finished(state_dict):
        raise FieldNotPublishedError(
            uri,
            "an unfinished checkpoint of an interrupted run (no _SUCCESS marker): continue it with `trackref3d train --resume`",
        )
    return state_dict


def _unpublished(state: FieldState) -> str:
    p = state.progress or {}
    where = f"step {p.get('step', 0)} of {p.get('total_steps', '?')}"
    if state.status == TRAINING:
        return f"not published yet: a run is training it ({where})"
    return f"not published: a run stopped at {where}; continue it with `trackref3d train --resume` or start over with --overwrite"
