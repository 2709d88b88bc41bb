"""Where the shared real captures are, and writable copies of them for tests that corrupt them.

The captures live in ``../shared/data`` beside the repository (CI lays them out the same
way); ``TRACKREF3D_TEST_DATA`` points elsewhere. A missing folder fails the tests that need
it rather than skipping them.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

DATA = Path(os.environ.get("TRACKREF3D_TEST_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def sample(name: str) -> Path:
    src = DATA / name
    if not src.is_dir():
        pytest.fail(f"sample data set {src} is missing (set TRACKREF3D_TEST_DATA to the shared/data folder)")
    return src


def copy_sample(name: str, dst: Path) -> Path:
    """A writable copy of ``shared/data/<name>`` (the originals are read-only, and copytree
    would copy that mode onto the copies)."""
    src = sample(name)
    for dirpath, _, files in os.walk(src):
        target = dst / Path(dirpath).relative_to(src)
        target.mkdir(parents=True, exist_ok=True)
        for f in files:
            shutil.copyfile(Path(dirpath) / f, target / f)
    return dst
