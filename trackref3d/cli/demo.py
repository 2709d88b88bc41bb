"""``trackref3d demo``: the main job on one generated scene (:mod:`trackref3d.demo`)."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from trackref3d.cli._ui import err, out, parse_size, quiet_downloads_off_terminal, stage_progress

STAGE_LABELS = {
    "scene": "generating the SynthRef scene",
    "label": "labelling: simulated perception in Ray actor pools, then tracking + consensus",
    "contributions": "caching contributions",
    "train": "training the field (HTS)",
    "queries": "example queries",
    "eval": "evaluating the test views",
}


def demo(
    out_uri: Annotated[
        str, typer.Option("--out", help="Output folder (local path or s3:// URI); a re-run replaces it.")
    ] = "demo-out",
    seed: Annotated[int, typer.Option("--seed", help="Scene, detector and training seed.")] = 0,
    objects: Annotated[int, typer.Option("--objects", min=1, help="Objects on the table.")] = 6,
    views: Annotated[int, typer.Option("--views", min=2, help="Views along the orbit (every 8th is a test view).")] = 48,
    size: Annotated[str, typer.Option("--size", help="Image size WIDTHxHEIGHT.")] = "160x120",
    profile: Annotated[
        str, typer.Option("--profile", help="Simulated perception noise: clean, paper-like, hard.")
    ] = "paper-like",
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, help="Training epochs (default: the trainer's).")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    ray_address: Annotated[
        Optional[str], typer.Option("--ray-address", help="Ray cluster to label on (default: a local Ray on 127.0.0.1).")
    ] = None,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Actors per perception pool.")] = 1,
    in_process: Annotated[bool, typer.Option("--in-process", help="Label in this process, without Ray.")] = False,
) -> None:
    """Generate a scene, label it, train a referring field, query it, evaluate it and write a report."""
    from trackref3d.demo import DemoConfig, run_demo

    quiet_downloads_off_terminal()
    width, height = parse_size(size)
    config = DemoConfig(
        seed=seed,
        objects=objects,
        views=views,
        width=width,
        height=height,
        profile=profile,
        epochs=epochs,
        device=device,
        ray_address=ray_address,
        workers=workers,
        in_process=in_process,
    )
    with stage_progress(STAGE_LABELS) as report:
        last: dict[str, str | None] = {"stage": None}

        def progress(stage: str, done: int, total: int) -> None:
            if stage != last["stage"] and not err.is_terminal:  # a line per stage in logs, bars on a terminal
                err.print(f"demo: {STAGE_LABELS.get(stage, stage)} ...", highlight=False, markup=False)
            last["stage"] = stage
            report(stage, done, total)

        result = run_demo(out_uri, config, progress=progress)
    table = Table(title="mIoU on the test views (held-out paraphrases are never trained on)")
    for name in result.miou:
        table.add_column(name, justify="right")
    table.add_row(*("-" if v is None else f"{v:.3f}" for v in result.miou.values()))
    out.print(table)
    times = ", ".join(f"{k} {v:.0f} s" for k, v in result.timings.items() if k != "total")
    err.print(f"demo finished in {result.timings['total']:.0f} s ({times})", highlight=False)
    out.print(f"report: {escape(result.report_html)}  (markdown: {escape(result.report_md)})", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
