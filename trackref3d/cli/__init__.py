"""The ``trackref3d`` command line.

Each module of this package adds its commands with ``register(app)``; this one only builds the
app and turns errors into exit codes. Errors caused by input
(:class:`~trackref3d.errors.TrackRef3DError`) print one line on stderr and exit with code 2;
``--debug`` prints the traceback as well. Anything else is a bug: one line, exit code 1
(``--debug`` shows where). Command modules import the library (and torch) only when a command runs.
"""

from __future__ import annotations

import sys
import traceback
from typing import Annotated, Optional

import typer
from rich.markup import escape

from trackref3d import __version__
from trackref3d.cli import dataset, demo, field, fit, label, scene, service, synth
from trackref3d.cli import eval as evaluation
from trackref3d.cli._ui import err
from trackref3d.errors import TrackRef3DError

app = typer.Typer(
    name="trackref3d",
    help="Track-then-label referring segmentation for 3D Gaussian Splatting scenes.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        print(f"trackref3d {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks on errors.")] = False,
    version: Annotated[
        Optional[bool], typer.Option("--version", callback=_version, is_eager=True, help="Print the version.")
    ] = None,
) -> None:
    """``--debug`` is read by :func:`main` from the arguments (it must hold before any command runs)."""


for _module in (scene, fit, synth, label, field, evaluation, dataset, demo, service):
    _module.register(app)


def main(argv: list[str] | None = None) -> None:
    """Entry point: runs the typer app and turns errors into one line and an exit code.

    Usage errors are click's (its message, exit code 2); input errors are ours (one line,
    exit code 2); anything else is a bug (one line, exit code 1).
    """
    args = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in args
    try:
        app(args=args, prog_name="trackref3d")
    except TrackRef3DError as exc:
        if debug:
            traceback.print_exc()
        err.print(f"[bold red]error:[/bold red] {escape(str(exc))}", highlight=False)
        sys.exit(2)
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)
    except Exception as exc:  # noqa: BLE001 - last resort: one line, not a traceback
        if debug:
            traceback.print_exc()
        err.print(
            f"[bold red]internal error:[/bold red] {type(exc).__name__}: {escape(str(exc))} "
            "(rerun with --debug for the traceback)",
            highlight=False,
        )
        sys.exit(1)
