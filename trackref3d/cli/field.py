"""``trackref3d train``, ``train-bulk``, ``query`` and ``select``: the referring field.

``train``'s and ``train-bulk``'s training options are :class:`~trackref3d.field.config.TrainConfig`'s,
derived from its declaration (:mod:`trackref3d.cli._options`): none is written here.
``train-bulk`` trains one field per published scene of a dataset as Ray tasks (``jobs/train_fields.py``).
"""

from __future__ import annotations

import posixpath
import time
from typing import Annotated, Any, Optional

import typer
from rich.markup import escape

from trackref3d.cli._options import keyword, options_command
from trackref3d.cli._ui import (
    CalibrationOption,
    LexiconOption,
    NearestTextOption,
    RayAddressOption,
    comma_list,
    err,
    say,
    training_progress,
)
from trackref3d.errors import ConfigError, FormatError, StorageError


def _train(
    values: dict[str, Any],
    *,
    dataset: str,
    out_uri: str,
    scene: str | None,
    views: str | None,
    cache: str | None,
    device: str | None,
    resume: bool,
    overwrite: bool,
) -> None:
    from trackref3d import storage
    from trackref3d.field import train_field
    from trackref3d.field.config import TrainConfig
    from trackref3d.field.publish import FieldPaths
    from trackref3d.options import from_dict

    if resume and overwrite:
        raise ConfigError("--resume", "and --overwrite exclude each other (continue the run, or start over)")
    paths = FieldPaths.of(out_uri)
    if not (resume or overwrite):
        if storage.exists(out_uri):
            raise StorageError(out_uri, "a field is already there (pass --resume to continue it or --overwrite to replace it)")
        if storage.exists(paths.staging):
            raise StorageError(
                paths.staging,
                "an interrupted run of this field is staged here (pass --resume to continue it or --overwrite to start over)",
            )
    config = from_dict(TrainConfig, values)
    chosen = comma_list(views) if views else None
    t0 = time.perf_counter()
    with training_progress() as report:
        trainer = train_field(
            dataset,
            out_uri,
            config,
            scene_uri=scene,
            views=chosen,
            device=device,
            cache_uri=cache,
            resume=resume,
            progress=report,
        )
    last = trainer.history[-1] if trainer.history else {}
    err.print(
        f"trained {trainer.config.objective} on {len(trainer.view_ids)} views, {len(trainer.data.texts)} texts "
        f"({trainer.data.num_pairs} pairs/epoch): {trainer.step} steps, final loss {last.get('loss', float('nan')):.4f} "
        f"in {time.perf_counter() - t0:.1f} s; published {escape(out_uri)}",
        highlight=False,
    )


def _train_command():
    """``trackref3d train``: where to read and write, then every option of :class:`TrainConfig`."""
    from trackref3d.field.config import TrainConfig

    extra = [
        keyword(
            "dataset",
            Annotated[str, typer.Option("--dataset", help="A published consensus dataset scene (<root>/<dataset>/<scene>).")],
        ),
        keyword("out_uri", Annotated[str, typer.Option("--out", help="Checkpoint to write (e.g. field.pt; local or s3://).")]),
        keyword(
            "scene",
            Annotated[Optional[str], typer.Option("--scene", help="The scene (default: where the dataset says it is).")],
            None,
        ),
        keyword(
            "views",
            Annotated[Optional[str], typer.Option("--views", help="Comma-separated training views (default: non-test views).")],
            None,
        ),
        keyword(
            "cache",
            Annotated[Optional[str], typer.Option("--cache", help="Folder to keep per-view contribution lists across runs.")],
            None,
        ),
        keyword(
            "device",
            Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")],
            None,
        ),
        keyword(
            "resume",
            Annotated[
                bool,
                typer.Option(
                    "--resume",
                    help="Continue the interrupted run staged beside --out, else the field at --out (same settings).",
                ),
            ],
            False,
        ),
        keyword(
            "overwrite",
            Annotated[
                bool,
                typer.Option("--overwrite", help="Train afresh and replace the field at --out once the new one is published."),
            ],
            False,
        ),
    ]
    return options_command(
        TrainConfig,
        _train,
        name="train",
        extra=extra,
        doc="Train a referring field on a consensus dataset (HTS by default) and publish it at --out.\n\n"
        "Checkpoints go to a staging folder beside --out after every epoch; the finished field is "
        "published at --out with its manifest and _SUCCESS marker.",
    )


def _camera(uri: str):
    from trackref3d import storage
    from trackref3d.scene.camera import Camera

    obj = storage.read_json(uri)
    if not isinstance(obj, dict):
        raise FormatError(uri, "a camera file must hold one JSON object (fx, fy, cx, cy, width, height, world_to_camera)")
    return Camera.from_dict(obj, where=uri)


def _stem(out_uri: str) -> str:
    if not out_uri.lower().endswith(".png"):
        raise ConfigError(out_uri, "--out must name a .png file")
    return out_uri[: -len(".png")]


def query(
    field: Annotated[str, typer.Option("--field", help="A field checkpoint written by `trackref3d train`.")],
    text: Annotated[list[str], typer.Option("--text", help="A query; repeat for several.")],
    out_uri: Annotated[
        str,
        typer.Option(
            "--out",
            help="mask.png: writes mask.png and mask-prob.png (one view, one text), "
            "else mask-<view>-<k>.png and ...-prob.png, and mask.json listing them.",
        ),
    ],
    view: Annotated[Optional[list[str]], typer.Option("--view", help="A view id of the scene; repeat for several.")] = None,
    camera: Annotated[Optional[list[str]], typer.Option("--camera", help="A camera JSON (Camera.to_dict); repeatable.")] = None,
    scene: Annotated[
        Optional[str], typer.Option("--scene", help="The scene (default: the one the field was trained on).")
    ] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    lexicon: LexiconOption = None,
    nearest_text: NearestTextOption = True,
    calibration: CalibrationOption = None,
) -> None:
    """Render the probability map and binary mask (probability >= 0.5) of each text in each view or camera."""
    import numpy as np

    from trackref3d import storage
    from trackref3d.cli.eval import load_field_predictor

    texts = [t for t in text]
    if not texts or any(not t.strip() for t in texts):
        raise ConfigError("--text", "give at least one non-empty query")
    if not view and not camera:
        raise ConfigError("query", "pass --view ID or --camera camera.json (repeatable)")
    stem = _stem(out_uri)
    files = [(posixpath.splitext(posixpath.basename(c))[0], _camera(c)) for c in camera or []]
    predictor = load_field_predictor(field, scene, device, lexicon, nearest_text, calibration)
    if predictor.calibration == "field":
        source = "the field's calibration"
    else:
        source = "the constant" if calibration == "constant" else "the constant: the field records no calibration"
    err.print(f"logit offset {predictor.logit_offset:+.3f} ({source})", highlight=False)
    known = {v.view_id: v for v in predictor.scene.views}
    cameras = []
    for vid in view or []:
        if vid not in known:
            ids = sorted(known)
            raise ConfigError(
                f"--view {vid}",
                f"the scene {predictor.scene.scene_id!r} has no such view ({len(ids)} views: {', '.join(ids[:3])} ... {ids[-1]})",
            )
        cameras.append((vid, known[vid].camera))
    cameras += files
    single = len(cameras) == 1 and len(texts) == 1
    resolved = {r.query: r for r in predictor.resolve(texts)}
    listing = []
    for name, cam in cameras:
        probs = predictor.predict(cam, texts)
        for k, (t, p) in enumerate(zip(texts, probs)):
            base = stem if single else f"{stem}-{name}-{k}"
            mask = p >= 0.5
            storage.write_image(f"{base}.png", mask)
            storage.write_image(f"{base}-prob.png", np.round(p * 255).astype(np.uint8))
            listing.append(
                {
                    "view": name,
                    "text": t,
                    "mask": f"{base}.png",
                    "probability": f"{base}-prob.png",
                    "pixels": int(mask.sum()),
                    "max_probability": float(p.max()),
                    "resolved": _resolution(resolved[t]),
                }
            )
            how = resolved[t].how + (f": {resolved[t].rule}" if resolved[t].rule else "")
            err.print(
                f"{escape(name)} {escape(t)!r} ({escape(how)}): {int(mask.sum())} px -> {escape(base)}.png", highlight=False
            )
    if not single:
        storage.write_json(f"{stem}.json", listing)


def _resolution(r) -> dict:
    """How a query was resolved (:class:`~trackref3d.field.resolve.Resolution`), as ``mask.json`` lists it."""
    return {"how": r.how, "answers": list(r.answers), "tracks": list(r.tracks), "rule": r.rule}


def select(
    field: Annotated[str, typer.Option("--field", help="A field checkpoint written by `trackref3d train`.")],
    text: Annotated[str, typer.Option("--text", help="The query.")],
    out_uri: Annotated[str, typer.Option("--out", help="The 3DGS .ply to write (the selected Gaussians).")],
    threshold: Annotated[float, typer.Option("--threshold", help="Select Gaussians with sigmoid(r_g) >= this.")] = 0.5,
    scene: Annotated[
        Optional[str], typer.Option("--scene", help="The scene (default: the one the field was trained on).")
    ] = None,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    lexicon: LexiconOption = None,
    nearest_text: NearestTextOption = True,
) -> None:
    """Export the Gaussians a query selects (sigmoid of their response >= --threshold, among those
    the training views reached) as a standard 3DGS .ply."""
    from trackref3d.cli.eval import load_field_predictor
    from trackref3d.scene.ply import write_ply

    if not text.strip():
        raise ConfigError("--text", "the query is empty")
    if not out_uri.lower().endswith(".ply"):
        raise ConfigError(out_uri, "--out must name a .ply file")
    predictor = load_field_predictor(field, scene, device, lexicon, nearest_text)
    chosen = predictor.select(text, threshold=threshold)
    n = int(chosen.sum())
    if n == 0:
        raise ConfigError(f"--text {text!r}", f"selects no Gaussians at threshold {threshold} (nothing written)")
    cloud = predictor.scene.gaussians.subset(chosen.cpu())
    write_ply(out_uri, cloud)
    err.print(f"{text!r} selects {n:,} of {len(chosen):,} Gaussians; wrote {escape(out_uri)}", highlight=False)


def _train_bulk(values: dict, *, datasets: list[str], ray_address: str | None, summary_uri: str | None) -> None:
    from trackref3d.options import from_dict
    from trackref3d.pipeline.options import TrainJobConfig
    from trackref3d.pipeline.train_job import run_train_job

    summary = run_train_job(
        datasets, from_dict(TrainJobConfig, values), ray_address=ray_address, summary_uri=summary_uri, log=say
    )
    totals = summary.to_dict()["totals"]
    assert summary.summary_uri is not None  # run_train_job always sets where it wrote the summary
    err.print(
        f"{totals['published']} trained, {totals['skipped']} skipped, {totals['failed']} failed of {totals['fields']} scenes "
        f"in {summary.seconds:.1f} s; fields under {escape(summary.out)}; summary: {escape(summary.summary_uri)}",
        highlight=False,
    )
    if not summary.ok:
        raise typer.Exit(1)


def _train_bulk_command():
    from trackref3d.pipeline.options import TrainJobConfig

    datasets = keyword(
        "datasets",
        Annotated[
            list[str], typer.Option("--datasets", help="A dataset <root>/<dataset>: one field per published scene; repeatable.")
        ],
    )
    summary = keyword(
        "summary_uri", Annotated[Optional[str], typer.Option("--summary", help="Where to write the job summary JSON.")], None
    )
    return options_command(
        TrainJobConfig,
        _train_bulk,
        name="train-bulk",
        extra=[datasets, keyword("ray_address", RayAddressOption, None), summary],
        doc="Train one referring field per published scene of a dataset, as parallel Ray tasks.",
    )


def register(app: typer.Typer) -> None:
    app.command("train")(_train_command())
    app.command("train-bulk")(_train_bulk_command())
    app.command("query")(query)
    app.command("select")(select)
