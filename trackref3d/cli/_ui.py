"""What every command module shares: the two consoles, progress bars, and option parsing helpers.

Progress goes to stderr and is shown only on a terminal: pipes and logs get one summary line per
command instead (and the Hugging Face download bars are switched off there too).
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterator
from typing import Annotated, Any, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from trackref3d.errors import TrackRef3DError

#: Results (tables, JSON) go to stdout; progress, summaries and errors to stderr.
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)

RayAddressOption = Annotated[
    Optional[str],
    typer.Option(
        "--ray-address",
        help="Ray cluster to run on ('auto', 'HOST:6379', 'ray://HOST:10001'). Default: the Ray job's cluster "
        "when run by 'ray job submit', else a local Ray started on 127.0.0.1 for this command.",
    ),
]
#: A field query's lexical back-off (``load_predictor(lexicon=...)``; None: the default).
LexiconOption = Annotated[
    Optional[str], typer.Option("--lexicon", help="Query-time lexical back-off: wordnet (default) or none.")
]
#: A field's calibration of its logits (``load_predictor(calibration=...)``; None: the default).
CalibrationOption = Annotated[
    Optional[str],
    typer.Option(
        "--calibration",
        help="The logits' offset: field (default: the field's own, chosen at the end of its training; the "
        "constant for a field that records none) or constant.",
    ),
]
#: A field query's nearest-text back-off (``load_predictor(nearest_text=...)``).
NearestTextOption = Annotated[
    bool,
    typer.Option(
        "--nearest-text/--no-nearest-text",
        help="Answer a query that is not a training text by its nearest training text (default on).",
    ),
]


def say(line: str) -> None:
    """One plain line on stderr (no markup, no highlighting): a job's log line."""
    err.print(escape(line), highlight=False)


def quiet_downloads_off_terminal() -> None:
    """Like our own bars: no Hugging Face progress bars in pipes and logs."""
    if not err.is_terminal:
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")


@contextlib.contextmanager
def progress(label: str) -> Iterator[Callable[[int, int], None]]:
    """``advance(done, total)`` driving a transient progress bar on stderr, shown only on a terminal."""
    if not err.is_terminal:
        yield lambda done, total: None
        return
    with Progress(
        TextColumn(f"[cyan]{label}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
    ) as bar:
        task = bar.add_task(label, total=None)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield advance


@contextlib.contextmanager
def stage_progress(labels: dict[str, str]) -> Iterator[Callable[[str, int, int], None]]:
    """``report(stage, done, total)`` showing one :func:`progress` bar per stage, one after another."""
    state: dict = {"stage": None, "bar": None, "advance": None}

    def report(stage: str, done: int, total: int) -> None:
        if state["stage"] != stage:
            if state["bar"] is not None:
                state["bar"].__exit__(None, None, None)
            state["stage"], state["bar"] = stage, progress(labels.get(stage, stage))
            state["advance"] = state["bar"].__enter__()
        state["advance"](done, total)

    try:
        yield report
    finally:
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)


@contextlib.contextmanager
def job_progress() -> Iterator[Callable[[str, int, int], None]]:
    """``report(stage, done, total)`` for the ``views`` and ``scenes`` of a job: two bars on a terminal."""
    if not err.is_terminal:
        yield lambda stage, done, total: None
        return
    with Progress(
        TextColumn("[cyan]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        transient=True,
    ) as bar:
        tasks = {"views": bar.add_task("views", total=None), "scenes": bar.add_task("scenes", total=None)}

        def report(stage: str, done: int, total: int) -> None:
            if stage in tasks:
                bar.update(tasks[stage], completed=done, total=total)

        yield report


@contextlib.contextmanager
def step_progress(
    describe: Callable[[dict], str], *, logged: str, labels: dict[str, str], default_label: str, every_s: float = 30.0
) -> Iterator[Callable[[str, int, int, dict], None]]:
    """``report(stage, done, total, record)`` for a loop of steps: on a terminal a bar per stage
    (``labels.get(stage, default_label)``) with ``describe(record)`` beside it; otherwise a line
    ``step done/total: describe(record)`` for the stage ``logged``, at its first step, every
    ``every_s`` seconds and at its end."""
    if not err.is_terminal:
        state = {"last": 0.0}

        def log(stage: str, done: int, total: int, rec: dict) -> None:
            if stage == logged and (done == total or time.perf_counter() - state["last"] > every_s):
                state["last"] = time.perf_counter()
                err.print(f"step {done}/{total}: {describe(rec)}", highlight=False)

        yield log
        return
    columns = (
        TextColumn("[cyan]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns, console=err, transient=True) as bar:
        tasks: dict[str, Any] = {}

        def report(stage: str, done: int, total: int, rec: dict) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(labels.get(stage, default_label), total=total, info="")
            bar.update(tasks[stage], completed=done, total=total, info=describe(rec) if rec else "")

        yield report


def training_progress():
    """``report(stage, done, total, record)`` of a field's training: the loss terms (:func:`step_progress`)."""
    return step_progress(
        lambda rec: f"loss {rec['loss']:.4f} (bce {rec['seg']:.4f}, contrastive {rec['con']:.4f})",
        logged="train",
        labels={"contributions": "contribution lists"},
        default_label="training",
    )


def comma_list(*texts: str | None) -> list[str]:
    """The items of comma-separated option values, stripped, empty ones dropped:
    ``comma_list("0001, 0002", "0005")`` is ``["0001", "0002", "0005"]``."""
    return [v.strip() for text in texts if text for v in text.split(",") if v.strip()]


def optional_spec(spec: str | None) -> str | None:
    """A backend option's spec, or None when it is not given or says ``none`` (``--segmenter none``)."""
    return None if spec in (None, "none") else spec


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """``"160x120"`` -> ``(160, 120)``; TrackRef3DError naming ``option`` otherwise."""
    w, sep, h = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        return int(w), int(h)
    except ValueError:
        raise TrackRef3DError(option, f"expected WIDTHxHEIGHT such as 160x120, got {text!r}") from None
