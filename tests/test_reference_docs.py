"""The generated reference docs (``docs/cli.md``, ``docs/api.md``, ``docs/openapi.json``) match the code.

The generator (``docs/generate_reference.py``) runs in this process: it walks the typer app and builds
the service's OpenAPI spec on an in-memory store (no Ray, no port), as ``test_service_contract`` does.
When an option, a route or a model changes, this test fails until the docs are regenerated.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parent.parent
GENERATOR = ROOT / "docs" / "generate_reference.py"
DIFF_LINES = 60  # enough to see what changed without burying the instruction


def load_generator() -> ModuleType:
    # docs/ is not a package: the script is loaded from its path (the tree under test, not an installed copy).
    spec = importlib.util.spec_from_file_location("generate_reference", GENERATOR)
    assert spec is not None and spec.loader is not None, GENERATOR
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_reference_docs_are_current() -> None:
    generator = load_generator()
    diffs: dict[str, str] = generator.stale(generator.render(), ROOT)
    if diffs:
        shown = []
        for diff in diffs.values():
            lines = diff.splitlines()
            more = f"\n... ({len(lines) - DIFF_LINES} more diff lines)" if len(lines) > DIFF_LINES else ""
            shown.append("\n".join(lines[:DIFF_LINES]) + more)
        pytest.fail(
            f"{', '.join(diffs)} out of date with the code: run `{generator.REGENERATE}` (or `make docs`) "
            "and commit the result.\n\n" + "\n\n".join(shown),
            pytrace=False,  # the message says what to do; a traceback into this test adds nothing
        )
