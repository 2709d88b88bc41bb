"""Field checkpoints: one ``torch.save`` file holding everything a query or a resumed run needs.

Contents (plain tensors, numbers, strings, lists and dicts: loaded with ``weights_only=True``):
``format``/``version``; ``model`` (the module's sizes) and ``state`` (per-Gaussian features,
MLP and attention weights, the normalisation box); ``optimizer`` (Adam state); ``step``;
``rng`` (the seed and torch's CPU generator state); ``config`` (:class:`TrainConfig`);
``text_encoder`` (spec string and configuration); ``scene`` (id, URI, content hash, the
Gaussians' hash and count); ``dataset`` (URI, name, schema version, content hash); ``views``
(training view ids); ``texts`` (the training texts); ``seen`` (which Gaussians any training
view reached), ``history`` (per-step loss records) and, once training has finished, ``calibration``
(the field's logit offset and how it was chosen: :mod:`trackref3d.field.calibrate`; a checkpoint
without it gets the constant offset).
"""

from __future__ import annotations

import io

import torch

from trackref3d import storage
from trackref3d.dataset.records import jsonable
from trackref3d.errors import ConfigError, FormatError

FORMAT = "trackref3d.field"
VERSION = 1
REQUIRED = ("model", "state", "step", "config", "text_encoder", "scene", "dataset")


def scene_record(trainer) -> dict:
    """The scene a :class:`~trackref3d.field.trainer.Trainer` trains on, as checkpoints and manifests
    record it: id, URI, the dataset's scene hash, the Gaussians' hash and count."""
    scene, gaussians = trainer.scene, trainer.scene.gaussians
    return {
        "id": scene.scene_id,
        "uri": scene.uri,
        "content_hash": trainer.dataset.scene_hash,
        "gaussians_hash": gaussians.content_hash(),
        "num_gaussians": len(gaussians),
    }


def trainer_state(trainer) -> dict:
    """The checkpoint dictionary of a :class:`~trackref3d.field.trainer.Trainer` (``calibration`` once it has one)."""
    state = {
        "format": FORMAT,
        "version": VERSION,
        "model": trainer.model.spec(),
        "state": {k: v.detach().cpu().clone() for k, v in trainer.model.state_dict().items()},
        "optimizer": _to_cpu(trainer.optimizer.state_dict()),
        "step": int(trainer.step),
        "epoch": float(trainer.epoch),
        "rng": {"seed": int(trainer.config.seed), "torch": torch.get_rng_state()},
        "config": trainer.config.to_dict(),
        "text_encoder": {"spec": trainer.encoder_spec, "config": jsonable(getattr(trainer.encoder, "config", dict)())},
        "scene": scene_record(trainer),
        "dataset": dict(trainer.dataset_version),
        "views": list(trainer.view_ids),
        "texts": list(trainer.data.texts),
        "seen": trainer.seen().cpu(),
        "history": [dict(r) for r in trainer.history],
    }
    if trainer.calibration is not None:
        state["calibration"] = dict(trainer.calibration)
    return state


def _to_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu().clone()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def save_checkpoint(uri: str, state: dict) -> None:
    """Write a checkpoint dictionary to any storage URI (atomically)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    storage.write_bytes(uri, buf.getvalue())


def load_checkpoint(uri: str) -> dict:
    """Read and check a checkpoint file, published or not (a field's users read it with
    :func:`~trackref3d.field.publish.load_published`); FormatError naming ``uri`` if it is not one,
    StorageError if missing."""
    return parse_checkpoint(storage.read_bytes(uri), uri)


def finished(state: dict) -> bool:
    """True when a checkpoint's run trained its ``epochs`` (or its ``max_steps``)."""
    config = state.get("config") or {}
    cap = config.get("max_steps")
    return float(state.get("epoch", 0.0)) >= float(config.get("epochs", 0)) or (cap is not None and int(state["step"]) >= cap)


def parse_checkpoint(data: bytes, uri: str) -> dict:
    """The checked checkpoint dictionary in ``data`` (read from ``uri``, which errors name)."""
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle / zip errors all mean "not a checkpoint"
        raise FormatError(uri, f"not a field checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise FormatError(uri, "not a field checkpoint (no 'trackref3d.field' format marker)")
    if state.get("version") != VERSION:
        raise FormatError(uri, f"unsupported field checkpoint version {state.get('version')!r} (this trackref3d reads {VERSION})")
    missing = [k for k in REQUIRED if k not in state]
    if missing:
        raise FormatError(uri, f"field checkpoint lacks {', '.join(missing)}")
    return state


def check_scene(state: dict, gaussians, where: str) -> None:
    """ConfigError unless ``gaussians`` are the cloud the checkpoint was trained on."""
    sc = state["scene"]
    if len(gaussians) != sc["num_gaussians"]:
        raise ConfigError(
            where,
            f"the field was trained on {sc['num_gaussians']} Gaussians of scene {sc['id']!r}, this scene has {len(gaussians)}",
        )
    if gaussians.content_hash() != sc["gaussians_hash"]:
        raise ConfigError(where, f"the scene's Gaussians differ from those the field was trained on (scene {sc['id']!r})")


def restore_trainer(trainer, state: dict, where: str) -> None:
    """Load a checkpoint into a trainer built on the same dataset, scene and configuration."""
    from trackref3d.field.config import TrainConfig

    check_scene(state, trainer.scene.gaussians, where)
    saved = TrainConfig.from_dict(state["config"], where=where).to_dict()
    ours = trainer.config.to_dict()
    differ = [k for k in ours if k not in ("epochs", "max_steps") and ours[k] != saved[k]]  # how long may change
    if differ:
        raise ConfigError(where, f"was trained with other settings ({', '.join(differ)}); resume with the same configuration")
    if list(state.get("texts", [])) != list(trainer.data.texts) or list(state.get("views", [])) != list(trainer.view_ids):
        raise ConfigError(where, "was trained on other texts or views than this dataset gives (was the dataset changed?)")
    version = state["dataset"].get("content_hash")
    if version and trainer.dataset_version.get("content_hash") not in (None, version):
        raise ConfigError(where, "was trained on another version of the dataset (content hashes differ)")
    trainer.model.load_state_dict({k: v.to(trainer.device) for k, v in state["state"].items()})
    if state.get("optimizer") is not None:
        trainer.optimizer.load_state_dict(state["optimizer"])
    trainer.step = int(state["step"])
    trainer.history = [dict(r) for r in state.get("history", [])]
    if "rng" in state and "torch" in state["rng"]:
        torch.set_rng_state(state["rng"]["torch"])
    trainer._epoch_chunks = None
