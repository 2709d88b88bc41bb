"""The ``trackref3d`` command line.

Errors caused by input (:class:`~trackref3d.errors.TrackRef3DError`) print one line on
stderr and exit with code 2; ``--debug`` prints the traceback as well. Anything else is a
bug: one line, exit code 1 (``--debug`` shows where).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import traceback
from collections.abc import Callable, Iterator
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from trackref3d import __version__
from trackref3d.cli_common import comma_list, optional_spec
from trackref3d.cli_dataset import dataset_app
from trackref3d.cli_demo import demo_command
from trackref3d.cli_eval import eval_command
from trackref3d.cli_field import register as register_field_commands
from trackref3d.cli_pipeline import RayAddressOption, WorkersOption, run_label
from trackref3d.cli_pipeline import register as register_pipeline_commands
from trackref3d.cli_service import register as register_service_commands
from trackref3d.errors import TrackRef3DError

app = typer.Typer(
    name="trackref3d",
    help="Track-then-label referring segmentation for 3D Gaussian Splatting scenes.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
scene_app = typer.Typer(help="Inspect captures (transforms.json, COLMAP, LLFF, 3DGS .ply).", no_args_is_help=True)
app.add_typer(scene_app, name="scene")
synth_app = typer.Typer(help="SynthRef: procedural benchmark scenes with exact ground truth.", no_args_is_help=True)
app.add_typer(synth_app, name="synth")
app.add_typer(dataset_app, name="dataset")
register_field_commands(app)
register_pipeline_commands(app)
register_service_commands(app)
app.command("eval")(eval_command)
app.command("demo")(demo_command)

# `detect` and `label` take the same segmenter option.
SegmenterOption = Annotated[
    Optional[str],
    typer.Option("--segmenter", help="Segmenter spec, e.g. sam2:/models/sam2.1-hiera-large; 'none' keeps the detector's masks."),
]
_state = {"debug": False}
out = Console(soft_wrap=True)
err = Console(stderr=True, soft_wrap=True)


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
    _state["debug"] = debug


@contextlib.contextmanager
def _progress(label: str) -> Iterator[Callable[[int, int], None]]:
    """A transient progress bar on stderr, shown only on a terminal (never in pipes or logs)."""
    if not err.is_terminal:
        yield lambda done, total: None
        return
    with Progress(
        TextColumn(f"[cyan]{label}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
        console=err, transient=True,
    ) as bar:  # fmt: skip
        task = bar.add_task(label, total=None)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        yield advance


@contextlib.contextmanager
def _stage_progress(labels: dict[str, str]) -> Iterator[Callable[[str, int, int], None]]:
    """``report(stage, done, total)`` showing one :func:`_progress` bar per stage, one after another."""
    state: dict = {"stage": None, "bar": None, "advance": None}

    def report(stage: str, done: int, total: int) -> None:
        if state["stage"] != stage:
            if state["bar"] is not None:
                state["bar"].__exit__(None, None, None)
            state["stage"], state["bar"] = stage, _progress(labels.get(stage, stage))
            state["advance"] = state["bar"].__enter__()
        state["advance"](done, total)

    try:
        yield report
    finally:
        if state["bar"] is not None:
            state["bar"].__exit__(None, None, None)


def _fmt_vec(v) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


@scene_app.command("info")
def scene_info(
    uri: Annotated[str, typer.Argument(help="Scene directory or file: local path, file:// or s3:// URI.")],
    format: Annotated[
        Optional[str], typer.Option("--format", "-f", help="Camera source: transforms, colmap, llff or ply.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
    check_images: Annotated[bool, typer.Option("--check-images/--no-check-images", help="Read every image header.")] = True,
) -> None:
    """Summarise a capture: views, resolutions, camera models, Gaussians and warnings."""
    from trackref3d.scene import load_scene
    from trackref3d.scene.summary import summarize

    scene = load_scene(uri, format=format)
    with _progress("checking images") as advance:
        summary = summarize(scene, check_images=check_images, progress=advance)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    _print_summary(summary)


@app.command("detect")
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
    with _progress("detecting") as advance:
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


@app.command("label")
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
    if not err.is_terminal:  # like our own bars: no Hugging Face progress bars in pipes and logs
        os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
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
    with _stage_progress(stages) as report:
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


def _parse_size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    try:
        if not sep:
            raise ValueError
        return int(w), int(h)
    except ValueError:
        raise TrackRef3DError("--size", f"expected WIDTHxHEIGHT such as 160x120, got {text!r}") from None


@synth_app.command("make")
def synth_make(
    out_uri: Annotated[str, typer.Option("--out", help="Scene folder to publish (local path, file:// or s3:// URI).")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed: the scene is a function of it and the options.")] = 0,
    objects: Annotated[int, typer.Option("--objects", help="Objects on the table (1-40).")] = 6,
    views: Annotated[int, typer.Option("--views", help="Cameras along the orbit, in capture order.")] = 48,
    size: Annotated[str, typer.Option("--size", help="Image size WIDTHxHEIGHT.")] = "160x120",
    test_every: Annotated[int, typer.Option("--test-every", help="Every n-th view is a test view (0: none).")] = 8,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a scene already published there.")] = False,
) -> None:
    """Generate a SynthRef tabletop scene: images, cameras, Gaussians and ground truth."""
    from trackref3d.synth.generate import SceneParams, make_scene

    width, height = _parse_size(size)
    params = SceneParams(seed=seed, objects=objects, views=views, width=width, height=height, test_every=test_every)
    with _progress("rendering views") as advance:
        summary = make_scene(out_uri, params, overwrite=overwrite, progress=advance)
    err.print(
        f"wrote {summary['objects']} objects, {summary['views']} views, {summary['gaussians']:,} Gaussians "
        f"to {escape(summary['uri'])} in {summary['seconds']:.1f} s",
        highlight=False,
    )


@synth_app.command("sheet")
def synth_sheet(
    scene: Annotated[str, typer.Option("--scene", help="A SynthRef scene (local path, file:// or s3:// URI).")],
    out_uri: Annotated[str, typer.Option("--out", help="Contact sheet PNG to write.")],
    views: Annotated[
        Optional[str], typer.Option("--views", help="Comma-separated view ids (default: COUNT views spread along the path).")
    ] = None,
    count: Annotated[int, typer.Option("--count", min=1, help="How many views when --views is not given.")] = 4,
    detector: Annotated[
        Optional[str],
        typer.Option(
            "--detector",
            help="Detector spec for the lower row ('simulated?profile=paper-like' uses this scene); 'none': ground truth only.",
        ),
    ] = "simulated?profile=paper-like",
    scale: Annotated[int, typer.Option("--scale", min=1, max=8, help="Upscaling of each view (labels stay legible).")] = 3,
) -> None:
    """Draw views with their ground truth (top) and a detector's output (bottom) into one PNG."""
    from trackref3d import storage
    from trackref3d.perception import load_detector, spec_for_scene
    from trackref3d.synth import load_synthref
    from trackref3d.synth.sheet import contact_sheet

    if not out_uri.lower().endswith(".png"):
        raise TrackRef3DError(out_uri, "--out must name a .png file")
    synth = load_synthref(scene, load_gaussians=False)
    all_ids = synth.view_ids
    if views:
        chosen = comma_list(views)
        unknown = [v for v in chosen if v not in all_ids]
        if unknown:
            raise TrackRef3DError(synth.uri, f"no view(s) {', '.join(unknown)} (views are {all_ids[0]}..{all_ids[-1]})")
    else:
        step = max(1, len(all_ids) // count)
        chosen = all_ids[::step][:count]
    found = None
    if detector and detector != "none":
        det = load_detector(spec_for_scene(detector, synth.uri))
        found = det.detect([synth.scene.load_image(v) for v in chosen], chosen)
    storage.write_image(out_uri, contact_sheet(synth, chosen, found, scale=scale))
    err.print(f"wrote a contact sheet of {len(chosen)} views to {escape(out_uri)}", highlight=False)


def _print_summary(s: dict) -> None:
    t = Table(show_header=False, box=None, pad_edge=False)
    t.add_column(style="bold cyan")
    t.add_column()
    t.add_row("scene", f"{escape(s['scene_id'])}  [dim]{escape(s['uri'])}[/dim]")
    t.add_row("format", s["format"])
    views = f"{s['views']}"
    if s["views_with_images"] != s["views"]:
        views += f" ({s['views_with_images']} with images)"
    if s["views_with_masks"]:
        views += f", {s['views_with_masks']} with masks"
    t.add_row("views", views)
    if s.get("unposed_cameras"):
        t.add_row("unposed cameras", str(s["unposed_cameras"]))
    t.add_row("resolution", ", ".join(f"{r['width']}x{r['height']} ({r['views']})" for r in s["resolutions"]) or "-")
    t.add_row("camera model", ", ".join(f"{m} ({n})" for m, n in s["camera_models"].items()) or "-")
    if "focal_px" in s:
        fx, fy = s["focal_px"]["fx"], s["focal_px"]["fy"]
        t.add_row("focal (px)", f"fx {fx[0]:.1f}-{fx[1]:.1f}, fy {fy[0]:.1f}-{fy[1]:.1f}")
    cap = s.get("capture")
    if cap and "look_at_point" in cap:
        d = cap["distance_to_look_at"]
        t.add_row("cameras look at", f"{_fmt_vec(cap['look_at_point'])} from {d[0]:.3g}-{d[1]:.3g} units")
    g = s.get("gaussians")
    if g and "count" in g:
        t.add_row("gaussians", f"{g['count']:,}, SH degree {g['sh_degree']}")
        t.add_row("bounds", f"{_fmt_vec(g['bounds_min'])} to {_fmt_vec(g['bounds_max'])}")
        if "visible_in_some_view" in g:
            t.add_row("visible", f"{g['visible_in_some_view']:.0%} of Gaussians in some view")
    elif g:
        t.add_row("gaussians", f"{escape(g['uri'])} (not loaded)")
    else:
        t.add_row("gaussians", "none")
    out.print(t)
    for w in s["warnings"]:
        out.print(f"[yellow]warning:[/yellow] {escape(w)}", highlight=False)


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


if __name__ == "__main__":
    main()
