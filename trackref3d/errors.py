"""Typed errors. Every error a user can cause names the file (or URI) and the problem.

The CLI turns any :class:`TrackRef3DError` into one line on stderr and exit code 2;
anything else is a bug and is reported as such (``--debug`` shows the traceback).
"""

from __future__ import annotations


class TrackRef3DError(Exception):
    """Base of every error caused by input, configuration or environment."""

    def __init__(self, where: str, problem: str):
        self.where = str(where)
        self.problem = problem
        super().__init__(f"{self.where}: {problem}")

    def __reduce__(self):
        # Picklable with its two arguments, so that errors raised in Ray workers reach the
        # driver as themselves (Ray would otherwise send an UnserializableException).
        return (type(self), (self.where, self.problem))


class FormatError(TrackRef3DError):
    """A file exists and was read, but its content is malformed (bad JSON, undecodable image, ...)."""


class SceneFormatError(FormatError):
    """A scene file (ply, COLMAP model, transforms.json, poses_bounds.npy, image, mask) is malformed."""


class StorageError(TrackRef3DError):
    """A storage URI cannot be read or written (missing, unreachable, denied, unknown scheme)."""


class ConfigError(TrackRef3DError):
    """An option or configuration value is invalid."""
