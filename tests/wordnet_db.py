"""The installed WordNet 3.0 database for the lexicon tests (``make test`` installs Debian's ``wordnet-base``).

Without it a test is skipped with the reason, unless ``CI=true``: CI must run the lexicon tests, so
there a missing database fails them.
"""

from __future__ import annotations

import os

import pytest

from trackref3d.language.wordnet import LexiconError, WordNet, wordnet


def require_wordnet() -> WordNet:
    """The database (:func:`~trackref3d.language.wordnet.wordnet`); skips the test without it, or fails it
    when ``CI`` is ``true``."""
    try:
        return wordnet()
    except LexiconError as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"WordNet is missing ({exc}); CI=true, so the lexicon tests must run", pytrace=False)
        pytest.skip(f"WordNet 3.0 is not installed (apt-get install wordnet-base, or `make test` as root): {exc}")
