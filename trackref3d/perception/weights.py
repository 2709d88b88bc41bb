"""Local model folders: a plain directory, or a Hugging Face cache entry. Nothing is downloaded.

Accepted forms of a model path:

- a directory holding ``config.json`` and the weights (what ``save_pretrained`` writes, or a
  ``git clone`` of a model repository);
- a Hugging Face cache snapshot ``.../models--org--name/snapshots/<revision>``;
- the cache entry ``.../models--org--name`` itself: the snapshot named by ``refs/main`` is
  used, or the only snapshot there is.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

from trackref3d.errors import ConfigError

WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json")


def resolve_model_dir(path: str | os.PathLike, *, where: str) -> Path:
    """The local directory holding a model. ``where`` names the spec in errors."""
    text = "" if path is None else str(path)
    if not text:
        raise ConfigError(where, "needs a local model directory (NAME:/path/to/model)")
    if "://" in text and not text.startswith("file://"):
        raise ConfigError(where, f"model weights must be on the local filesystem, not {text} (copy or mount them first)")
    p = Path(text.removeprefix("file://")).expanduser()
    if not p.exists():
        raise ConfigError(where, f"model directory {p} does not exist")
    if not p.is_dir():
        raise ConfigError(where, f"model path {p} is a file; give the directory that holds config.json and the weights")
    if (p / "snapshots").is_dir() and p.name.startswith("models--"):
        p = _snapshot(p, where)
    return p


def _snapshot(entry: Path, where: str) -> Path:
    ref = entry / "refs" / "main"
    if ref.is_file():
        revision = ref.read_text().strip()
        snap = entry / "snapshots" / revision
        if snap.is_dir():
            return snap
        raise ConfigError(where, f"{ref} names revision {revision}, but {snap} does not exist")
    snaps = sorted(d for d in (entry / "snapshots").iterdir() if d.is_dir())
    if len(snaps) == 1:
        return snaps[0]
    if not snaps:
        raise ConfigError(where, f"Hugging Face cache entry {entry} has no snapshots")
    names = ", ".join(s.name for s in snaps)
    raise ConfigError(where, f"{entry} has several snapshots ({names}) and no refs/main; give the snapshot directory")


def require_files(directory: Path, groups: Sequence[tuple[str, Sequence[str]]], *, where: str) -> None:
    """Check that, for each ``(what, alternatives)``, at least one alternative exists in ``directory``.

    ConfigError listing every missing group, e.g. ``no config.json; no model.safetensors or
    pytorch_model.bin (weights)``.
    """
    missing = []
    for what, names in groups:
        if not any((directory / n).exists() for n in names):
            alts = " or ".join(names)
            missing.append(f"no {alts}" + ("" if what == names[0] else f" ({what})"))
    if missing:
        raise ConfigError(where, f"{directory} is not a complete model directory: {'; '.join(missing)}")


CONFIG = ("config.json", ("config.json",))
WEIGHTS = ("weights", WEIGHT_FILES)
TOKENIZER = ("tokenizer", ("tokenizer.json", "vocab.json", "vocab.txt", "tokenizer.model"))
PROCESSOR = ("processor config", ("processor_config.json", "preprocessor_config.json"))


def from_local(loader, model_dir: Path, *, where: str, what: str, **kwargs):
    """``loader.from_pretrained(model_dir, local_files_only=True, **kwargs)``: the one place every
    backend loads weights, tokenizers and processors, so none can reach the hub. A folder that
    transformers cannot load is a :class:`ConfigError` naming it and ``what`` was being loaded."""
    try:
        return loader.from_pretrained(str(model_dir), local_files_only=True, **kwargs)
    except (OSError, ValueError, KeyError, TypeError, ImportError) as exc:
        raise ConfigError(where, f"cannot load {what} from {model_dir}: {exc}") from exc
