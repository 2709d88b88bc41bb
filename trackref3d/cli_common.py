"""Small pieces the command modules (``cli``, ``cli_field``, ``cli_eval``) share."""

from __future__ import annotations


def comma_list(*texts: str | None) -> list[str]:
    """The items of comma-separated option values, stripped, empty ones dropped:
    ``comma_list("0001, 0002", "0005")`` is ``["0001", "0002", "0005"]``."""
    return [v.strip() for text in texts if text for v in text.split(",") if v.strip()]


def optional_spec(spec: str | None) -> str | None:
    """A backend option's spec, or None when it is not given or says ``none`` (``--segmenter none``)."""
    return None if spec in (None, "none") else spec
