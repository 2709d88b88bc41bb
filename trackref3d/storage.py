"""Object storage behind one set of functions: local paths, ``file://`` and ``s3://`` URIs.

Everything the project reads or writes goes through here, so a scene, a dataset or a
field can live on local disk or in S3 without the caller knowing which.

S3 endpoint (for MinIO, moto or any S3-compatible server) comes from, in order:
``configure(s3_endpoint_url=...)``, ``TRACKREF3D_S3_ENDPOINT_URL``, ``AWS_ENDPOINT_URL_S3``,
``AWS_ENDPOINT_URL``; credentials from the usual AWS variables or files.

Atomic publish (:func:`publish`): a directory-like output is written under a hidden staging
prefix beside its destination, moved into place, and only then marked complete by the
``_SUCCESS`` object, written last. Readers use :func:`is_published` and never see a
half-written output; a crash leaves at most a hidden staging prefix or an unmarked
destination, neither of which looks complete.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import posixpath
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import fsspec
import numpy as np

from trackref3d.errors import FormatError, StorageError

SUCCESS_MARKER = "_SUCCESS"
STAGING_PREFIX = ".staging-"
SUPPORTED_SCHEMES = ("file", "s3", "memory")

_config: dict[str, Any] = {}


def configure(*, s3_endpoint_url: str | None = None, **s3_options: Any) -> None:
    """Set process-wide storage options (an S3 endpoint, extra ``s3fs`` options).

    Passing ``s3_endpoint_url=None`` clears an earlier setting.
    """
    _config.clear()
    if s3_endpoint_url:
        _config["s3_endpoint_url"] = s3_endpoint_url
    _config.update(s3_options)


def s3_endpoint_url() -> str | None:
    """The S3 endpoint in force, or None for AWS itself."""
    return (
        _config.get("s3_endpoint_url")
        or os.environ.get("TRACKREF3D_S3_ENDPOINT_URL")
        or os.environ.get("AWS_ENDPOINT_URL_S3")
        or os.environ.get("AWS_ENDPOINT_URL")
        or None
    )


def scheme(uri: str) -> str:
    """``'file'`` for plain paths and ``file://``, else the URI's scheme (``'s3'``, ...)."""
    uri = str(uri)
    if "://" not in uri:
        return "file"
    return uri.split("://", 1)[0].lower()


def normalize(uri: str) -> str:
    """Local paths (and ``file://`` URIs) become absolute paths; other URIs lose a trailing ``/``."""
    uri = str(uri)
    if uri.startswith("file://"):
        uri = uri[len("file://") :]
    if "://" not in uri:
        return os.path.abspath(os.path.expanduser(uri))
    return uri.rstrip("/")


def join(base: str, *parts: str) -> str:
    """Join URI path components with ``/`` (local paths use the OS rules)."""
    base = str(base)
    if scheme(base) == "file" and "://" not in base:
        return os.path.join(base, *parts)
    return posixpath.join(base.rstrip("/"), *parts)


def basename(uri: str) -> str:
    return posixpath.basename(str(uri).rstrip("/")) if "://" in str(uri) else os.path.basename(os.path.normpath(str(uri)))


def parent(uri: str) -> str:
    uri = str(uri)
    if "://" not in uri:
        return os.path.dirname(os.path.abspath(uri))
    head, path = uri.split("://", 1)
    return f"{head}://{posixpath.dirname(path.rstrip('/'))}"


def _filesystem(uri: str) -> tuple[fsspec.AbstractFileSystem, str]:
    sch = scheme(uri)
    if sch not in SUPPORTED_SCHEMES:
        raise StorageError(uri, f"unknown storage scheme '{sch}://' (supported: local paths, file://, s3://)")
    if sch == "s3":
        options: dict[str, Any] = {
            # Listings are re-read every time: atomic publish must see other writers' markers.
            "use_listings_cache": False,
            # Fail in seconds, not minutes, when the endpoint is down or wrong.
            "config_kwargs": {"connect_timeout": 5, "read_timeout": 30, "retries": {"max_attempts": 2}},
        }
        endpoint = s3_endpoint_url()
        if endpoint:
            options["endpoint_url"] = endpoint
        options.update({k: v for k, v in _config.items() if k != "s3_endpoint_url"})
        # ``retries`` is an S3FileSystem attribute, not a constructor option: passed to the
        # constructor it reaches aiobotocore's AioSession and every S3 call fails.
        retries = options.pop("retries", 2)
        fs, path = fsspec.core.url_to_fs(uri, **options)
        fs.retries = retries
    else:
        fs, path = fsspec.core.url_to_fs(uri)
    return fs, path


def _storage_error(uri: str, exc: BaseException) -> StorageError:
    """Translate a filesystem/S3 exception into a StorageError with a plain-language reason."""
    text = str(exc) or type(exc).__name__
    if isinstance(exc, FileNotFoundError):
        # Judge by the server's answer, not the path: s3fs puts the bare path in the text of a
        # missing key, and a missing key in "s3://my-bucket/..." is not a missing bucket.
        cause = exc.__cause__
        code = (getattr(cause, "response", None) or {}).get("Error", {}).get("Code")
        if scheme(uri) == "s3" and (code == "NoSuchBucket" or "specified bucket does not exist" in text.lower()):
            return StorageError(uri, f"bucket does not exist ({text})")
        return StorageError(uri, "does not exist")
    if isinstance(exc, PermissionError):
        return StorageError(uri, f"permission denied ({text})")
    if isinstance(exc, IsADirectoryError):
        return StorageError(uri, "is a directory, expected a file")
    if isinstance(exc, NotADirectoryError):
        return StorageError(uri, "a parent of this path is a file, not a directory")
    name = type(exc).__name__
    if "EndpointConnectionError" in name or "ConnectTimeout" in name or "ConnectionError" in name:
        return StorageError(uri, f"cannot reach the S3 endpoint {s3_endpoint_url() or '(AWS)'}: {text}")
    if "NoCredentials" in name:
        return StorageError(uri, "no S3 credentials found (set AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY)")
    return StorageError(uri, f"{name}: {text}")


@contextlib.contextmanager
def _io(uri: str) -> Iterator[None]:
    try:
        yield
    except (StorageError, FormatError):
        raise
    except Exception as exc:  # noqa: BLE001 - every backend error becomes a StorageError
        raise _storage_error(uri, exc) from exc


# --------------------------------------------------------------------------- queries


def exists(uri: str) -> bool:
    fs, path = _filesystem(uri)
    with _io(uri):
        return bool(fs.exists(path))


def is_dir(uri: str) -> bool:
    fs, path = _filesystem(uri)
    with _io(uri):
        return bool(fs.isdir(path))


def is_file(uri: str) -> bool:
    fs, path = _filesystem(uri)
    with _io(uri):
        return bool(fs.isfile(path))


def list_dir(uri: str) -> list[str]:
    """Names (not paths) of the entries directly under ``uri``, sorted. Raises if it is no directory."""
    fs, path = _filesystem(uri)
    with _io(uri):
        if not fs.isdir(path):
            if fs.exists(path):
                raise StorageError(uri, "is a file, expected a directory")
            raise StorageError(uri, "does not exist")
        entries = fs.ls(path, detail=False)
    names = {posixpath.basename(str(e).rstrip("/")) for e in entries}
    names.discard("")
    return sorted(names)


def size(uri: str) -> int:
    fs, path = _filesystem(uri)
    with _io(uri):
        return int(fs.size(path))


def version(uri: str) -> tuple:
    """What changes when the object at ``uri`` is rewritten: its size and modification time (or
    S3 ETag), for caches of things read from it."""
    fs, path = _filesystem(uri)
    with _io(uri):
        info = fs.info(path)
    stamp = info.get("mtime") or info.get("LastModified") or info.get("ETag") or info.get("created")
    return int(info.get("size") or 0), str(stamp)


# --------------------------------------------------------------------------- bytes


def read_bytes(uri: str) -> bytes:
    fs, path = _filesystem(uri)
    with _io(uri):
        if fs.isdir(path):
            raise StorageError(uri, "is a directory, expected a file")
        return fs.cat_file(path)


def read_head(uri: str, nbytes: int) -> bytes:
    """The first ``nbytes`` of a file (fewer if it is shorter): one ranged read on S3."""
    fs, path = _filesystem(uri)
    with _io(uri):
        if fs.isdir(path):
            raise StorageError(uri, "is a directory, expected a file")
        return fs.cat_file(path, start=0, end=nbytes)


def write_bytes(uri: str, data: bytes) -> None:
    """Write a whole object. Local files are written to a temporary name and renamed, so a
    reader sees either the old or the new content, never a partial file."""
    fs, path = _filesystem(uri)
    with _io(uri):
        if scheme(uri) == "file":
            directory = os.path.dirname(path)
            if directory:
                os.makedirs(directory, exist_ok=True)
            tmp = f"{path}.tmp-{uuid.uuid4().hex[:8]}"
            try:
                with open(tmp, "wb") as fh:
                    fh.write(data)
                os.replace(tmp, path)
            finally:
                if os.path.exists(tmp):
                    os.remove(tmp)
        else:
            fs.pipe_file(path, bytes(data))  # one PUT: atomic per object in S3


def remove(uri: str, recursive: bool = False) -> None:
    fs, path = _filesystem(uri)
    with _io(uri):
        if fs.exists(path):
            fs.rm(path, recursive=recursive)


def move(src: str, dst: str) -> None:
    """Move the object at ``src`` to ``dst`` (same store). Local files are renamed (atomic on one
    filesystem); on S3 the object is copied (one server-side copy: ``dst`` appears whole) and then
    ``src`` deleted."""
    fs, src_path = _filesystem(src)
    _, dst_path = _filesystem(dst)
    with _io(src):
        if scheme(src) == "file":
            os.makedirs(os.path.dirname(dst_path), exist_ok=True)
            os.replace(src_path, dst_path)
        else:
            fs.copy(src_path, dst_path)
            fs.rm(src_path)


# --------------------------------------------------------------------------- typed content


def read_text(uri: str) -> str:
    data = read_bytes(uri)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(uri, f"not UTF-8 text ({exc})") from exc


def read_json(uri: str) -> Any:
    text = read_text(uri)
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(uri, f"invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from exc


def write_json(uri: str, obj: Any, *, indent: int | None = 2) -> None:
    write_bytes(uri, (json.dumps(obj, indent=indent, sort_keys=False) + "\n").encode("utf-8"))


def read_parquet(uri: str):
    """Read a Parquet file into a ``pyarrow.Table``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    data = read_bytes(uri)
    try:
        return pq.read_table(pa.BufferReader(data))
    except (pa.ArrowInvalid, OSError) as exc:
        raise FormatError(uri, f"not a readable Parquet file ({exc})") from exc


def write_parquet(uri: str, table) -> None:
    """Write a ``pyarrow.Table`` (or anything ``pyarrow.table`` accepts) as one Parquet file."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not isinstance(table, pa.Table):
        table = pa.table(table)
    sink = io.BytesIO()
    pq.write_table(table, sink)
    write_bytes(uri, sink.getvalue())


def read_image_size(uri: str) -> tuple[int, int]:
    """``(width, height)`` from the image header. Only the first blocks of the file are
    fetched (the header), so this is cheap on S3 too."""
    from PIL import Image, UnidentifiedImageError

    fs, path = _filesystem(uri)
    with _io(uri):
        if fs.isdir(path):
            raise StorageError(uri, "is a directory, expected a file")
        with fs.open(path, "rb", block_size=1 << 16) as fh:
            try:
                with Image.open(fh) as img:
                    return int(img.width), int(img.height)
            except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
                raise FormatError(uri, f"not a readable image ({exc})") from exc


def read_image(uri: str, mode: str | None = None) -> np.ndarray:
    """Decode an image fully; a truncated or corrupt file raises FormatError.

    ``mode=None`` keeps the stored layout: RGB ``uint8 (H, W, 3)``, RGBA ``(H, W, 4)``,
    greyscale ``uint8 (H, W)``, 16-bit PNG ``uint16 (H, W)``, palette images as their
    ``uint8`` indices (label maps). ``mode="RGB"`` converts anything to ``uint8 (H, W, 3)``.
    """
    from PIL import Image, UnidentifiedImageError

    data = read_bytes(uri)
    try:
        with Image.open(io.BytesIO(data)) as img:
            img.load()  # forces the full decode: truncated JPEGs fail here, not later
            if mode == "RGB":
                if img.mode.startswith("I"):
                    raise FormatError(uri, f"is a {img.mode} (integer) image, not a colour image")
                return np.asarray(img.convert("RGB"))
            if mode is not None:
                raise ValueError(f"read_image: mode must be None or 'RGB', got {mode!r}")
            if img.mode.startswith("I;16"):
                return np.asarray(img, dtype=np.uint16)
            if img.mode in ("I", "F"):
                return np.asarray(img)
            if img.mode in ("L", "P", "RGB", "RGBA"):
                return np.asarray(img)
            if img.mode == "1":
                return np.asarray(img.convert("L"))
            return np.asarray(img.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise FormatError(uri, f"corrupt or unreadable image ({exc})") from exc


def write_image(uri: str, array: np.ndarray, *, quality: int = 95) -> None:
    """Encode an image by the URI's extension (``.png``, ``.jpg``) and write it: see :func:`encode_image`."""
    ext = os.path.splitext(str(uri))[1].lower()
    write_bytes(uri, encode_image(array, ext, quality=quality, where=uri))


def encode_image(array: np.ndarray, ext: str, *, quality: int = 95, where: str = "image") -> bytes:
    """The bytes of ``array`` as a ``.png`` or ``.jpg`` file. ``uint16 (H, W)`` is encoded as a
    16-bit PNG; ``bool`` masks as 0/255. StorageError (naming ``where``) for other formats or dtypes."""
    from PIL import Image

    arr = np.asarray(array)
    if arr.dtype == bool:
        arr = arr.astype(np.uint8) * 255
    fmt = {".png": "PNG", ".jpg": "JPEG", ".jpeg": "JPEG"}.get(ext.lower())
    if fmt is None:
        raise StorageError(where, f"unsupported image extension '{ext}' (use .png or .jpg)")
    if arr.dtype == np.uint16:
        if fmt != "PNG":
            raise StorageError(where, "16-bit images can only be written as PNG")
        img = Image.fromarray(arr)
    elif arr.dtype == np.uint8:
        img = Image.fromarray(arr)
    else:
        raise StorageError(where, f"cannot encode an image of dtype {arr.dtype} (use uint8, uint16 or bool)")
    sink = io.BytesIO()
    img.save(sink, format=fmt, **({"quality": quality} if fmt == "JPEG" else {}))
    return sink.getvalue()


# --------------------------------------------------------------------------- atomic publish


def is_published(uri: str) -> bool:
    """True when ``uri`` is a complete output: its ``_SUCCESS`` marker exists."""
    return exists(join(uri, SUCCESS_MARKER))


@dataclass(frozen=True)
class Staging:
    """Where a publish in progress writes. ``path(name)`` gives the staged URI of a member."""

    uri: str
    destination: str

    def path(self, *parts: str) -> str:
        return join(self.uri, *parts)


@contextlib.contextmanager
def publish(destination: str, *, overwrite: bool = False, marker: dict | None = None) -> Iterator[Staging]:
    """Write a directory-like output atomically.

    Usage::

        with storage.publish("s3://bucket/ds/scene") as stage:
            storage.write_json(stage.path("manifest.json"), manifest)
            storage.write_parquet(stage.path("tracks.parquet"), table)

    Inside the block everything goes to a hidden staging prefix beside ``destination``.
    On a clean exit the staged tree is moved to ``destination`` and ``_SUCCESS`` (holding
    ``marker`` as JSON, if given) is written last. On an exception the staging prefix is
    removed and ``destination`` is left as it was.

    An already published ``destination`` raises :class:`StorageError` unless
    ``overwrite=True``; then its marker is removed first, so during the replacement readers
    see it as absent rather than mixed.
    """
    destination = str(destination).rstrip("/") if "://" in str(destination) else os.path.abspath(destination)
    if not overwrite and is_published(destination):
        raise StorageError(destination, "already published (pass overwrite=True to replace it)")
    staging_uri = join(parent(destination), f"{STAGING_PREFIX}{basename(destination)}-{uuid.uuid4().hex[:12]}")
    stage = Staging(uri=staging_uri, destination=destination)
    if scheme(destination) == "file":
        # The local path, not the URI: os.makedirs("file:///x") would create "./file:/x".
        os.makedirs(_filesystem(staging_uri)[1], exist_ok=True)
    try:
        yield stage
    except BaseException:
        with contextlib.suppress(Exception):
            remove(staging_uri, recursive=True)
        raise
    try:
        _commit(stage, overwrite=overwrite, marker=marker)
    except BaseException:
        with contextlib.suppress(Exception):
            remove(staging_uri, recursive=True)
        raise


def _commit(stage: Staging, *, overwrite: bool, marker: dict | None) -> None:
    dest = stage.destination
    if exists(dest):
        if is_published(dest) and not overwrite:
            raise StorageError(dest, "was published by another writer meanwhile (pass overwrite=True to replace it)")
        # Un-mark first: from here until the new marker lands, readers see "absent".
        remove(join(dest, SUCCESS_MARKER))
    fs, dest_path = _filesystem(dest)
    _, stage_path = _filesystem(stage.uri)
    with _io(dest):
        if scheme(dest) == "file":
            if os.path.exists(dest_path):
                # A local path (dest may be a file:// URI, which os.replace would take as relative).
                trash = os.path.join(os.path.dirname(dest_path), f"{STAGING_PREFIX}old-{basename(dest)}-{uuid.uuid4().hex[:12]}")
                os.replace(dest_path, trash)
                os.replace(stage_path, dest_path)
                remove(trash, recursive=True)
            else:
                os.makedirs(os.path.dirname(dest_path), exist_ok=True)
                os.replace(stage_path, dest_path)
        else:
            if fs.exists(dest_path):
                fs.rm(dest_path, recursive=True)
            staged = fs.find(stage_path)
            for src in staged:
                fs.copy(src, posixpath.join(dest_path, posixpath.relpath(src, stage_path)))
            if staged:
                fs.rm(stage_path, recursive=True)
    write_json(join(dest, SUCCESS_MARKER), marker or {})
