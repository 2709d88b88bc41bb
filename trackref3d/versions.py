"""The installed versions that a dataset's manifest and a stage cache's keys record."""

from __future__ import annotations

from importlib import metadata

from trackref3d import __version__

#: Packages whose versions a dataset's manifest records.
VERSIONED_PACKAGES = ("numpy", "torch", "transformers", "scipy", "opencv-python-headless", "pyarrow")


def package_versions(names: tuple[str, ...] = VERSIONED_PACKAGES) -> dict[str, str]:
    """trackref3d's version and those of the installed ``names`` (absent packages are left out)."""
    out = {"trackref3d": __version__}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out
