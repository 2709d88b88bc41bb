"""``trackref3d detect``, ``label`` and ``label-bulk``: perception and the track-then-label job.

``label`` runs one scene through the same Ray job as ``label-bulk`` unless ``--in-process``;
``jobs/label_scenes.py`` is ``label-bulk`` as a ``ray job submit`` entrypoint.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.markup import escape

from trackref3d.cli._ui import (
    err,
    job_progress,
    optional_spec,
    progress,
    RayAddressOption,
    WorkersOption,
    quiet_downloads_off_terminal,
    say,
    stage_progress,
)
from trackref3d.errors import ConfigError, TrackRef3DError

# `detect` and `label` take the same segmenter option.
SegmenterOption = Annotated[
    Optional[str],
    typer.Option("--segmenter", help="Segmenter spec, e.g. sam2:/models/sam2.1-hiera-large; 'none' keeps the detector's masks."),
]

def detect(
    scene: Annotated[str, typer.Option("--scene", help="Scene directory or file (local path, file:// or s3:// URI).")],
    detector: Annotated[
        str,
        typer.Option(
            "--detector",
            help="Detector spec, e.g. florence2:/models/Florence-2-large ('simulated' on a SynthRef scene: that scene).",
        ),
    ],
    out_uri: Annotated[str, typer.Option("--out", help="Output Parquet file (local path, file:// or s3:// URI).")],
    segmenter: SegmenterOption = None,
    batch_size: Annotated[
        Optional[int], typer.Option("--batch-size", min=1, help="Views per model batch (default: the spec's batch_size, else 4).")
    ] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    dtype: Annotated[
        Optional[str], typer.Option("--dtype", help="float32, float16 or bfloat16 (default: bf16/fp16 on CUDA, fp32 on CPU).")
    ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing output file.")] = False,
) -> None:
    """Detect (and segment) objects in every view; write one Parquet row per detection (RLE masks)."""
    import time

    from trackref3d import storage
    from trackref3d.perception import load_detector, load_segmenter, spec_for_scene, to_table
    from trackref3d.perception.base import segment_views
    from trackref3d.scene import load_scene

    if not out_uri.lower().endswith(".parquet"):
        raise TrackRef3DError(out_uri, "--out must name a .parquet file")
    if storage.exists(out_uri) and not overwrite:
        raise TrackRef3DError(out_uri, "already exists (pass --overwrite to replace it)")
    s = load_scene(scene, load_gaussians=False)  # detection reads images only; the .ply can be large
    views = [v for v in s.views if v.image_uri is not None]
    if not views:
        raise TrackRef3DError(s.uri, "the scene has no views with images")
    options = {"device": device, "dtype": dtype, "batch_size": batch_size}  # None: the spec's value or the default
    det = load_detector(spec_for_scene(detector, s.uri), **options)
    seg = None if optional_spec(segmenter) is None else load_segmenter(spec_for_scene(segmenter, s.uri), **options)
    views_per_step = batch_size or getattr(det, "batch_size", None) or 4
    results = []
    start = time.perf_counter()
    with progress("detecting") as advance:
        advance(0, len(views))
        for first in range(0, len(views), views_per_step):
            chunk = views[first : first + views_per_step]
            images = [s.load_image(v) for v in chunk]
            found = det.detect(images, [v.view_id for v in chunk])
            if seg is not None:
                masks = segment_views(seg, images, [d.boxes for d in found])
                found = [d.with_masks(m) for d, m in zip(found, masks)]
            results.extend(found)
            advance(len(results), len(views))
    elapsed = time.perf_counter() - start
    storage.write_parquet(out_uri, to_table(results))  # local: temp file + rename; S3: one PUT
    n = sum(len(d) for d in results)
    with_masks = sum(len(d) for d in results if d.masks is not None)
    err.print(
        f"wrote {n} detections ({with_masks} with masks) in {len(results)} views to {escape(out_uri)} "
        f"({elapsed / len(results):.2f} s/view)",
        highlight=False,
    )


def label(
    scene: Annotated[str, typer.Option("--scene", help="Scene directory or file (local path, file:// or s3:// URI).")],
    out_uri: Annotated[str, typer.Option("--out", help="Dataset root: writes <out>/<dataset>/<scene id>/ (local or s3://).")],
    detector: Annotated[
        str, typer.Option("--detector", help="Detector spec, e.g. florence2:/models/Florence-2-large; 'simulated' on SynthRef.")
    ],
    dataset: Annotated[str, typer.Option("--dataset", help="Dataset name (a folder under --out).")] = "default",
    segmenter: SegmenterOption = None,
    captioner: Annotated[
        Optional[str],
        typer.Option("--captioner", help="Captioner spec for descriptions; 'none' describes from the scene's geometry."),
    ] = None,
    tracker: Annotated[
        str, typer.Option("--tracker", help="gaussian (needs the 3DGS model), flow, none, or oracle (SynthRef ground truth).")
    ] = "gaussian",
    text_encoder: Annotated[str, typer.Option("--text-encoder", help="Text encoder spec for synonym clustering.")] = "minilm",
    batch_size: Annotated[Optional[int], typer.Option("--batch-size", min=1, help="Views per detector batch.")] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a scene already published there.")] = False,
    ray_address: RayAddressOption = None,
    workers: WorkersOption = 1,
    in_process: Annotated[
        bool, typer.Option("--in-process", help="Run every stage in this process, without Ray (and without the cache).")
    ] = False,
) -> None:
    """Label a scene: discovery, tracking, consensus and descriptions, published as a consensus dataset.

    Runs as a Ray job (per-view perception in actor pools, the per-view cache under <out>/<dataset>/_cache)
    unless --in-process."""
    quiet_downloads_off_terminal()
    from trackref3d import storage
    from trackref3d.dataset import scene_uri, write_dataset
    from trackref3d.labeling import TRACKERS, label_scene
    from trackref3d.scene import load_scene

    if tracker not in TRACKERS:
        raise TrackRef3DError("--tracker", f"unknown tracker {tracker!r} (choose from {', '.join(TRACKERS)})")
    if in_process and (ray_address is not None or workers != 1):
        raise TrackRef3DError("--in-process", "runs without Ray: --ray-address and --workers do not apply")
    # Gaussians are loaded for every tracker: the scene's content hash (in the manifest) covers them.
    s = load_scene(scene)
    dest = scene_uri(out_uri, dataset, s.scene_id)
    if storage.is_published(dest) and not overwrite:
        raise TrackRef3DError(dest, "a dataset is already published here (pass --overwrite to replace it)")
    if not in_process:  # checked above, before Ray starts: bad input costs no cluster
        from trackref3d.labeling import check_tracker

        check_tracker(s, tracker)
        run_label(
            [scene], out=out_uri, dataset=dataset, detector=detector,
            segmenter=optional_spec(segmenter), captioner=optional_spec(captioner), tracker=tracker, text_encoder=text_encoder,
            batch_size=batch_size or 4, device=device, workers=workers, overwrite=overwrite, ray_address=ray_address,
            summary_uri=None, single=True,
        )  # fmt: skip
        return
    stages = {"detect": "detecting", "track": f"tracking ({tracker})", "consensus": "consensus + descriptions"}
    with stage_progress(stages) as report:
        result = label_scene(
            s, detector=detector, segmenter=optional_spec(segmenter), captioner=optional_spec(captioner),
            tracker=tracker, text_encoder=text_encoder,
            batch_size=batch_size, device=device, progress=report,
        )  # fmt: skip
    ds = result.to_dataset(dataset)
    uri = write_dataset(ds, out_uri, overwrite=overwrite)
    c = ds.counts()
    agreement = sum(t.agreement for t in ds.tracks) / max(1, len(ds.tracks))
    err.print(
        f"labeled {c['views']} views: {c['detections']} masks -> {c['tracks']} tracks, {c['canonical_labels']} labels "
        f"(mean agreement {agreement:.2f}), {c['descriptions']} descriptions in {result.timings['total']:.1f} s; "
        f"wrote {escape(uri)}",
        highlight=False,
    )


def run_label(scenes: list[str], *, single: bool = False, **options):
    """Run a label job from CLI options, print its summary line, exit 1 when a scene failed
    (``single``: raise the one scene's error, exit code 2 as for any bad input); returns the
    :class:`~trackref3d.pipeline.JobSummary`."""
    from trackref3d.pipeline import LabelJobConfig, run_label_job

    ray_address, summary_uri = options.pop("ray_address"), options.pop("summary_uri")
    config = LabelJobConfig(**options)
    with job_progress() as report:
        summary = run_label_job(scenes, config, ray_address=ray_address, summary_uri=summary_uri, progress=report, log=say)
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

    quiet_downloads_off_terminal()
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


def register(app: typer.Typer) -> None:
    app.command("detect")(detect)
    app.command("label")(label)
    app.command("label-bulk")(label_bulk)
