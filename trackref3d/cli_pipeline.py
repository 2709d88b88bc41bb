"""``trackref3d label-bulk`` and ``trackref3d train-bulk``: the Ray jobs (also ``jobs/*.py``).

``trackref3d label`` runs through the same job (one scene) unless ``--in-process``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from trackref3d.cli_common import comma_list, optional_spec
from trackref3d.errors import ConfigError, TrackRef3DError

err = Console(stderr=True, soft_wrap=True)

RayAddressOption = Annotated[
    Optional[str],
    typer.Option(
        "--ray-address",
        help="Ray cluster to run on ('auto', 'HOST:6379', 'ray://HOST:10001'). Default: the Ray job's cluster "
        "when run by 'ray job submit', else a local Ray started on 127.0.0.1 for this command.",
    ),
]
WorkersOption = Annotated[
    int, typer.Option("--workers", min=1, help="Actors in each perception pool (detector, segmenter, captioner).")
]


@contextlib.contextmanager
def job_progress() -> Iterator[Callable[[str, int, int], None]]:
    """``report(stage, done, total)`` for the ``views`` and ``scenes`` of a job: two bars on a terminal."""
    if not err.is_terminal:
        yield lambda stage, done, total: None
        return
    with Progress(TextColumn("[cyan]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=err, transient=True) as bar:  # fmt: skip
        tasks = {"views": bar.add_task("views", total=None), "scenes": bar.add_task("scenes", total=None)}

        def report(stage: str, done: int, total: int) -> None:
            if stage in tasks:
                bar.update(tasks[stage], completed=done, total=total)

        yield report


def _log(line: str) -> None:
    err.print(escape(line), highlight=False)


def run_label(scenes: list[str], *, single: bool = False, **options):
    """Run a label job from CLI options, print its summary line, exit 1 when a scene failed
    (``single``: raise the one scene's error, exit code 2 as for any bad input); returns the
    :class:`~trackref3d.pipeline.JobSummary`."""
    from trackref3d.pipeline import LabelJobConfig, run_label_job

    ray_address, summary_uri = options.pop("ray_address"), options.pop("summary_uri")
    config = LabelJobConfig(**options)
    with job_progress() as report:
        summary = run_label_job(scenes, config, ray_address=ray_address, summary_uri=summary_uri, progress=report, log=_log)
    t = summary.totals()
    err.print(
        f"{t['published']} published, {t['skipped']} skipped, {t['failed']} failed of {t['scenes']} scenes; "
        f"{t['computed']} views computed, {t['cached']} from the cache, {t['quarantined']} quarantined "
        f"({t['views_per_second']:.2f} views/s) in {summary.seconds:.1f} s; summary: {escape(summary.summary_uri)}",
        highlight=False,
    )
    if not summary.ok and single:
        raise TrackRef3DError(summary.scenes[0].uri, summary.scenes[0].error or "failed")
    if not summary.ok:
        for s in summary.by_status("failed"):
            err.print(f"error: {escape(s.uri)}: {escape(s.error or '')}", highlight=False)
        raise typer.Exit(1)
    return summary


def label_bulk(
    scenes: Annotated[
        list[str],
        typer.Option(
            "--scenes",
            help="A scene, a file listing scene URIs (one per line), or a folder / s3:// prefix of scenes; repeatable.",
        ),
    ],
    out_uri: Annotated[str, typer.Option("--out", help="Dataset root: writes <out>/<dataset>/<scene id>/ (local or s3://).")],
    detector: Annotated[
        str, typer.Option("--detector", help="Detector spec, e.g. florence2:/models/Florence-2-large; 'simulated' on SynthRef.")
    ],
    dataset: Annotated[str, typer.Option("--dataset", help="Dataset name (a folder under --out).")] = "default",
    segmenter: Annotated[
        Optional[str],
        typer.Option("--segmenter", help="Segmenter spec (e.g. sam2:/models/sam2.1-hiera-large); 'none': the detector's masks."),
    ] = None,
    captioner: Annotated[
        Optional[str], typer.Option("--captioner", help="Captioner spec for descriptions; 'none' describes from geometry.")
    ] = None,
    tracker: Annotated[str, typer.Option("--tracker", help="gaussian, flow, none or oracle.")] = "gaussian",
    text_encoder: Annotated[str, typer.Option("--text-encoder", help="Text encoder spec for synonym clustering.")] = "minilm",
    batch_size: Annotated[int, typer.Option("--batch-size", min=1, help="Views per perception call.")] = 4,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda (default: CUDA where a worker has a GPU).")] = None,
    ray_address: RayAddressOption = None,
    workers: WorkersOption = 1,
    pipeline_depth: Annotated[
        int, typer.Option("--pipeline-depth", min=1, help="Chunks in flight per worker (2: a worker's stages overlap).")
    ] = 1,
    cpus_per_worker: Annotated[
        float, typer.Option("--cpus-per-worker", min=0, help="CPUs each perception actor requests.")
    ] = 1.0,
    gpus_per_worker: Annotated[
        float, typer.Option("--gpus-per-worker", min=0, help="GPUs each perception actor requests (fractions share a GPU).")
    ] = 0.0,
    max_failed_views: Annotated[
        str, typer.Option("--max-failed-views", help="A scene with more failed views does not publish: a count or a share (10%).")
    ] = "10%",
    retries: Annotated[
        int, typer.Option("--retries", min=0, help="Extra attempts of a failing view before it is quarantined.")
    ] = 2,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Re-label scenes already published (default: skip them).")
    ] = False,
    no_cache: Annotated[bool, typer.Option("--no-cache", help="Neither read nor write the per-view cache.")] = False,
    summary_uri: Annotated[
        Optional[str], typer.Option("--summary", help="Where to write the job summary JSON (default <out>/<dataset>/_jobs/).")
    ] = None,
) -> None:
    """Label many scenes in one Ray job: perception in actor pools, tracking + consensus per scene, atomic publish."""
    from trackref3d.pipeline import resolve_scenes

    if not err.is_terminal:
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    uris: list[str] = []
    for source in scenes:
        for uri in resolve_scenes(source):
            if uri in uris:
                raise ConfigError(source, f"names the scene {uri} again (it is already in this job)")
            uris.append(uri)
    run_label(
        uris, out=out_uri, dataset=dataset, detector=detector,
        segmenter=optional_spec(segmenter), captioner=optional_spec(captioner), tracker=tracker, text_encoder=text_encoder,
        batch_size=batch_size, device=device, workers=workers, pipeline_depth=pipeline_depth, cpus_per_worker=cpus_per_worker,
        gpus_per_worker=gpus_per_worker, max_failed_views=max_failed_views, retries=retries, overwrite=overwrite,
        cache=not no_cache, ray_address=ray_address, summary_uri=summary_uri,
    )  # fmt: skip


def train_bulk(
    datasets: Annotated[
        list[str], typer.Option("--datasets", help="A dataset <root>/<dataset>: one field per published scene; repeatable.")
    ],
    out_uri: Annotated[
        Optional[str], typer.Option("--out", help="Where fields go: <out>/<scene id>/field.pt (default <datasets>/_fields).")
    ] = None,
    scenes: Annotated[Optional[str], typer.Option("--scenes", help="Comma-separated scene ids (default: all published).")] = None,
    objective: Annotated[str, typer.Option("--objective", help="hts or descriptions-only.")] = "hts",
    epochs: Annotated[Optional[int], typer.Option("--epochs", min=1, help="Passes over the (view, text) pairs.")] = None,
    seed: Annotated[int, typer.Option("--seed", help="Seeds initialisation, data order and pixel sampling.")] = 0,
    ray_address: RayAddressOption = None,
    cpus_per_task: Annotated[float, typer.Option("--cpus-per-task", min=0, help="CPUs each training task requests.")] = 1.0,
    gpus_per_task: Annotated[float, typer.Option("--gpus-per-task", min=0, help="GPUs each training task requests.")] = 0.0,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda (default: CUDA if the task has one).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Retrain scenes that already have a field.")] = False,
    summary_uri: Annotated[Optional[str], typer.Option("--summary", help="Where to write the job summary JSON.")] = None,
) -> None:
    """Train one referring field per published scene of a dataset, as parallel Ray tasks."""
    from trackref3d.field import TrainConfig
    from trackref3d.pipeline.train_job import run_train_job

    options = {"objective": objective, "epochs": epochs, "seed": seed}
    config = TrainConfig(**{k: v for k, v in options.items() if v is not None})
    summary = run_train_job(
        datasets, config, out=out_uri, scenes=comma_list(scenes) if scenes else None, ray_address=ray_address,
        cpus_per_task=cpus_per_task, gpus_per_task=gpus_per_task, device=device, overwrite=overwrite,
        summary_uri=summary_uri, log=_log,
    )  # fmt: skip
    totals = summary.to_dict()["totals"]
    err.print(
        f"{totals['published']} trained, {totals['skipped']} skipped, {totals['failed']} failed of {totals['fields']} scenes "
        f"in {summary.seconds:.1f} s; fields under {escape(summary.out)}; summary: {escape(summary.summary_uri)}",
        highlight=False,
    )
    if not summary.ok:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("label-bulk")(label_bulk)
    app.command("train-bulk")(train_bulk)
