"""Which scenes a bulk job labels: ``--scenes FILE|PREFIX``.

A *file* lists scene URIs, one per line (blank lines and ``#`` comments ignored; relative paths
are relative to the file's folder). A *prefix* (a local folder or an ``s3://`` prefix) is either a
scene itself or holds scenes as sub-folders; sub-folders that are not scenes (no camera source
and no Gaussian model) are ignored, hidden and ``_``-prefixed ones too.
"""

from __future__ import annotations

from trackref3d import storage
from trackref3d.errors import ConfigError, TrackRef3DError


def _is_scene(uri: str) -> bool:
    from trackref3d.scene.scene import detect

    try:
        found = detect(uri)
    except TrackRef3DError:
        return False
    return found.cameras is not None or found.ply is not None


def resolve_scenes(source: str) -> list[str]:
    """The scene URIs named by ``source`` (see the module docstring), in order, without repeats.

    Raises ConfigError when ``source`` does not exist or names no scene.
    """
    if not storage.exists(source):
        raise ConfigError(source, "does not exist (expected a file listing scene URIs, or a folder/prefix of scenes)")
    if storage.is_file(source) and not source.lower().endswith((".json", ".ply", ".npy")):
        base = storage.parent(source)
        out = []
        for lineno, line in enumerate(storage.read_text(source).splitlines(), 1):
            text = line.split("#", 1)[0].strip()
            if not text:
                continue
            uri = storage.normalize(text if "://" in text or text.startswith("/") else storage.join(base, text))
            if uri in out:
                raise ConfigError(f"{source}:{lineno}", f"lists {text!r} twice")
            out.append(uri)
        if not out:
            raise ConfigError(source, "lists no scenes")
        return out
    if _is_scene(source):
        return [storage.normalize(source)]
    # Absolute: the URIs are opened by Ray workers, whose working directory is not this one.
    source = storage.normalize(source)
    subs = [storage.join(source, n) for n in storage.list_dir(source) if not n.startswith((".", "_"))]
    out = [s for s in subs if storage.is_dir(s) and _is_scene(s)]
    if not out:
        raise ConfigError(source, "holds no scenes (no sub-folder has cameras or a 3DGS model)")
    return out
