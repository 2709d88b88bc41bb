"""Running the CLI in the test's own process (``trackref3d.cli.main``), for what needs no subprocess."""

from __future__ import annotations

from trackref3d.cli import main


def run_main(capsys, *args: str) -> tuple[int, str]:
    """``trackref3d ARGS`` through :func:`trackref3d.cli.main`; returns its exit code and its stderr
    followed by its stdout."""
    capsys.readouterr()
    try:
        main(list(args))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.err + captured.out
