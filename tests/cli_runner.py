"""Running the CLI in the test's own process (``trackref3d.cli.main``), for what needs no subprocess."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
from pathlib import Path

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


def run_in_process(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """``trackref3d ARGS`` through :func:`trackref3d.cli.main` in ``cwd`` (default: where the test is),
    its stdout and stderr apart, as ``subprocess.run(..., capture_output=True, text=True)`` returns
    them (for module fixtures, which have no ``capsys``)."""
    out, err, before = io.StringIO(), io.StringIO(), os.getcwd()
    if cwd is not None:
        os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            main(list(args))
        code = 0
    except SystemExit as exc:
        code = int(exc.code or 0)
    finally:
        os.chdir(before)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())
