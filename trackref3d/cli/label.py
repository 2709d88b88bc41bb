"""``trackref3d detect``, ``label`` and ``label-bulk``: perception and the track-then-label job.

``label`` runs one scene through the same Ray job as ``label-bulk`` unless ``--in-process``;
``jobs/label_scenes.py`` is ``label-bulk`` as a ``ray job submit`` entrypoint.
"""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.markup import escape

from trackref3d.cli._options import keyword, options_command
from trackref3d.cli._ui import (
    RayAddressOption,
    err,
    job_progress,
    optional_spec,
    progress,
    quiet_downloads_off_terminal,
    say,
    stage_progress,
)
from trackref3d.errors import ConfigError, TrackRef3DError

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
    from trackref3d.pipeline.local import detect_views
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
    seg_spec = optional_spec(segmenter)
    seg = None if seg_spec is None else load_segmenter(spec_for_scene(seg_spec, s.uri), **options)
    start = time.perf_counter()
    with progress("detecting") as advance:
        results = list(detect_views(s, views, det, seg, batch_size, lambda _stage, done, total: advance(done, total)).values())
    elapsed = time.perf_counter() - start
    storage.write_parquet(out_uri, to_table(results))  # local: temp file + rename; S3: one PUT
    n = sum(len(d) for d in results)
    with_masks = sum(len(d) for d in results if d.masks is not None)
    err.print(
        f"wrote {n} detections ({with_masks} with masks) in {len(results)} views to {escape(out_uri)} "
        f"({elapsed / len(results):.2f} s/view)",
        highlight=False,
    )


def _label(values: dict, *, scene: str, ray_address: str | None, in_process: bool) -> None:
    """``trackref3d label``: one scene through the label job (``label_bulk``'s), or in this process."""
    quiet_downloads_off_terminal()
    from trackref3d import storage
    from trackref3d.dataset import scene_uri, write_dataset
    from trackref3d.options import from_dict
    from trackref3d.perception.registry import spec_for_scene
    from trackref3d.pipeline import LabelJobConfig
    from trackref3d.pipeline.cache import cache_root
    from trackref3d.pipeline.fitting import check_model, fit_outcome, fit_stage
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene
    from trackref3d.tracking import check_tracker

    config = from_dict(LabelJobConfig, values)
    if in_process and (ray_address is not None or config.workers != 1):
        raise TrackRef3DError("--in-process", "runs without Ray: --ray-address and --workers do not apply")
    # Gaussians are loaded for every tracker: the scene's content hash (in the manifest) covers them.
    s = load_scene(scene)
    if not config.fit:  # before Ray starts: bad input costs no cluster
        check_model(s, config)
    check_tracker(config.tracker, s if s.gaussians is not None or not config.fit else None)
    dest = scene_uri(config.out, config.dataset, s.scene_id)
    if storage.is_published(dest) and not config.overwrite:
        raise TrackRef3DError(dest, "a dataset is already published here (pass --overwrite to replace it)")
    if not in_process:
        run_label([scene], config, ray_address=ray_address, summary_uri=None, single=True)
        return
    fit = None
    if config.fit:
        if s.gaussians is not None:
            say(fit_outcome(s.uri, None))
        else:
            err.print(f"fitting a 3DGS model to {escape(s.uri)} ({config.fitting.steps} steps)", highlight=False)
            stage = fit_stage(s.uri, config, cache_root(config.out, config.dataset))
            fit = stage["fit"]
            s = load_scene(stage["uri"], scene_id=stage["scene_id"])
            check_tracker(config.tracker, s)
            err.print(escape(fit_outcome(s.uri, fit)), highlight=False)
    # A simulated backend reads the capture's ground truth, not the fitted scene's folder.
    source = fit["source_uri"] if fit is not None else s.uri
    detector, segmenter, captioner = (
        spec_for_scene(spec, source) if spec is not None else None
        for spec in (config.detector, config.segmenter, config.captioner)
    )
    stages = {"detect": "detecting", "track": f"tracking ({config.tracker})", "consensus": "consensus + descriptions"}
    with stage_progress(stages) as report:
        result = label_scene(
            s,
            detector=detector,
            segmenter=segmenter,
            captioner=captioner,
            tracker=config.tracker,
            text_encoder=config.text_encoder,
            tracker_options=config.tracker_options(),
            batch_size=config.batch_size,
            device=config.device,
            progress=report,
            lexicon=config.lexicon,
        )
    if fit is not None:
        result.backends["fit"] = fit
    ds = result.to_dataset(config.dataset)
    uri = write_dataset(ds, config.out, overwrite=config.overwrite)
    c = ds.counts()
    agreement = sum(t.agreement for t in ds.tracks) / max(1, len(ds.tracks))
    err.print(
        f"labeled {c['views']} views: {c['detections']} masks -> {c['tracks']} tracks, {c['canonical_labels']} labels "
        f"(mean agreement {agreement:.2f}), {c['descriptions']} descriptions in {result.timings['total']:.1f} s; "
        f"wrote {escape(uri)}",
        highlight=False,
    )


def run_label(scenes: list[str], config, *, ray_address: str | None, summary_uri: str | None, single: bool = False):
    """Run a label job, print its summary line, exit 1 when a scene failed (``single``: raise the one
    scene's error, exit code 2 as for any bad input); returns the :class:`~trackref3d.pipeline.JobSummary`."""
    from trackref3d.pipeline import run_label_job

    with job_progress() as report:
        summary = run_label_job(scenes, config, ray_address=ray_address, summary_uri=summary_uri, progress=report, log=say)
    t = summary.totals()
    assert summary.summary_uri is not None  # run_label_job always sets where it wrote the summary
    fits = f"{t['fitted']} fitted, {t['fit_cached']} fits from the cache; " if config.fit else ""
    err.print(
        f"{t['published']} published, {t['skipped']} skipped, {t['failed']} failed of {t['scenes']} scenes; {fits}"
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


def _label_bulk(values: dict, *, scenes: list[str], ray_address: str | None, summary_uri: str | None) -> None:
    from trackref3d.options import from_dict
    from trackref3d.pipeline import LabelJobConfig, resolve_scenes

    quiet_downloads_off_terminal()
    config = from_dict(LabelJobConfig, values)
    uris: list[str] = []
    for source in scenes:
        for uri in resolve_scenes(source):
            if uri in uris:
                raise ConfigError(source, f"names the scene {uri} again (it is already in this job)")
            uris.append(uri)
    run_label(uris, config, ray_address=ray_address, summary_uri=summary_uri)


def _commands():
    from trackref3d.options import option_fields
    from trackref3d.pipeline.options import LabelJobConfig

    scene = keyword(
        "scene", Annotated[str, typer.Option("--scene", help="Scene directory or file (local path, file:// or s3:// URI).")]
    )
    in_process = keyword(
        "in_process",
        Annotated[
            bool,
            typer.Option(
                "--in-process",
                help="Run every stage in this process, without Ray (and without the per-view cache; a --fit model is cached).",
            ),
        ],
        False,
    )
    label = options_command(
        LabelJobConfig,
        _label,
        name="label",
        extra=[scene, keyword("ray_address", RayAddressOption, None), in_process],
        only=(
            "out",
            "detector",
            "dataset",
            "segmenter",
            "captioner",
            "tracker",
            "support_size",
            "text_encoder",
            "batch_size",
            "device",
            "workers",
            "overwrite",
            "lexicon",
            "fit",
            *(f.name for f in option_fields(LabelJobConfig) if f.path == ("fitting",)),
        ),
        doc="""Label a scene: discovery, tracking, consensus and descriptions, published as a consensus dataset.

    Runs as a Ray job (per-view perception in actor pools, the per-view cache under <out>/<dataset>/_cache)
    unless --in-process. With --fit, a scene without a 3DGS model (posed images only) is fitted first
    (the --fit-* settings; cached by the scene's hash under <out>/<dataset>/_cache/fit).""",
    )
    scenes = keyword(
        "scenes",
        Annotated[
            list[str],
            typer.Option(
                "--scenes",
                help="A scene, a file listing scene URIs (one per line), or a folder / s3:// prefix of scenes; repeatable.",
            ),
        ],
    )
    summary = keyword(
        "summary_uri",
        Annotated[
            Optional[str], typer.Option("--summary", help="Where to write the job summary JSON (default <out>/<dataset>/_jobs/).")
        ],
        None,
    )
    label_bulk = options_command(
        LabelJobConfig,
        _label_bulk,
        name="label-bulk",
        extra=[scenes, keyword("ray_address", RayAddressOption, None), summary],
        doc="Label many scenes in one Ray job: perception in actor pools, tracking + consensus per scene, atomic publish.",
    )
    return label, label_bulk


def register(app: typer.Typer) -> None:
    label, label_bulk = _commands()
    app.command("detect")(detect)
    app.command("label")(label)
    app.command("label-bulk")(label_bulk)
