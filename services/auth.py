"""Who may touch which storage: bearer tokens, each granted storage prefixes to read (and write).

Every URI a request names goes through :func:`canonical_uri` first: only absolute local paths,
``file://`` and ``s3://`` are accepted; ``..`` segments, relative paths, NUL and control characters
are refused outright (not normalised away), so a path means what it says. Local paths are then
compared after resolving symlinks, so a link inside a granted prefix cannot reach outside it.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from services.store import Grant, Token

SCHEMES = ("file", "s3")
MAX_URI_LENGTH = 2048
_BUCKET = re.compile(r"^[a-z0-9][a-z0-9.\-]{1,61}[a-z0-9]$")
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


class ApiError(Exception):
    """An error the API returns as ``{"error": {"code", "message"}}`` with ``status``."""

    def __init__(self, status: int, code: str, message: str):
        self.status, self.code, self.message = status, code, message
        super().__init__(message)


def bad_uri(where: str, uri: str, problem: str) -> ApiError:
    return ApiError(400, "bad_uri", f"{where}: {uri!r} {problem}")


def canonical_uri(uri: str, where: str) -> str:
    """``uri`` as the service compares it: ``/abs/path`` or ``s3://bucket/key`` (no trailing ``/``).

    Raises ApiError 400 for an unknown scheme, a relative path, ``..`` or ``.`` segments, empty
    S3 key segments, control characters or a URI over 2048 characters.
    """
    if not isinstance(uri, str) or not uri.strip():
        raise ApiError(400, "bad_uri", f"{where}: a URI must be a non-empty string")
    if len(uri) > MAX_URI_LENGTH:
        raise bad_uri(where, uri[:80] + "...", f"is longer than {MAX_URI_LENGTH} characters")
    if _CONTROL.search(uri):
        raise bad_uri(where, uri, "contains control characters")
    if "://" in uri:
        scheme, rest = uri.split("://", 1)
        scheme = scheme.lower()
    elif re.match(r"^[A-Za-z][A-Za-z0-9+.\-]*:", uri) and not uri.startswith("/"):
        scheme, rest = uri.split(":", 1)[0].lower(), ""
    else:
        scheme, rest = "file", uri
    if scheme not in SCHEMES:
        raise bad_uri(where, uri, f"has an unsupported scheme {scheme!r} (use an absolute path, file:// or s3://)")
    if scheme == "file":
        if not rest.startswith("/"):
            raise bad_uri(where, uri, "is not absolute (give an absolute path, file:///path or s3://bucket/key)")
        parts = [p for p in rest.split("/") if p != ""]
        if any(p in ("..", ".") for p in parts):
            raise bad_uri(where, uri, "contains '..' or '.' path segments (path traversal is refused)")
        return "/" + "/".join(parts)
    bucket, _, key = rest.partition("/")
    if not _BUCKET.match(bucket):
        raise bad_uri(where, uri, f"has an invalid S3 bucket name {bucket!r}")
    parts = key.rstrip("/").split("/") if key.rstrip("/") else []
    if any(p in ("", "..", ".") for p in parts):
        raise bad_uri(where, uri, "contains empty, '..' or '.' key segments (path traversal is refused)")
    return f"s3://{bucket}" + ("/" + "/".join(parts) if parts else "")


def canonical_prefix(prefix: str, where: str = "--prefix") -> str:
    """A grant's prefix: :func:`canonical_uri` with a trailing ``/`` (a folder, not a name start)."""
    return canonical_uri(prefix, where).rstrip("/") + "/"


def _resolved(uri: str) -> str:
    return os.path.realpath(uri) if uri.startswith("/") else uri


def _within(uri: str, prefix: str) -> bool:
    uri, prefix = _resolved(uri), _resolved(prefix.rstrip("/") or "/")
    return uri == prefix or uri.startswith(prefix.rstrip("/") + "/")


@dataclass(frozen=True)
class Caller:
    """The token behind a request, and what it may do."""

    token: Token

    def can(self, uri: str, *, write: bool = False) -> bool:
        """True when ``uri`` (canonical) lies within a prefix granted for reading (writing)."""
        return any(_within(uri, g.prefix) and (g.write or not write) for g in self.token.grants)

    def require(self, uri: str, where: str, *, write: bool = False) -> str:
        """Canonicalise ``uri`` and check it; returns the canonical URI or raises ApiError (400/403)."""
        canonical = canonical_uri(uri, where)
        if not self.can(canonical, write=write):
            verb = "write" if write else "read"
            granted = ", ".join(g.prefix + ("" if g.write else " (read-only)") for g in self.token.grants)
            raise ApiError(403, "forbidden", f"{where}: token {self.token.id} may not {verb} {canonical} (granted: {granted})")
        return canonical


def grants_from(prefixes: list[str], read_only: list[str]) -> list[Grant]:
    """Grants for ``trackref3d token create``: read-write ``prefixes`` and ``read_only`` ones (canonical)."""
    return [Grant(canonical_prefix(p), True) for p in prefixes] + [
        Grant(canonical_prefix(p, "--read-prefix"), False) for p in read_only
    ]
