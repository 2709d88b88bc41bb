"""``trackref3d synth make`` and ``synth sheet``: SynthRef benchmark scenes."""

from __future__ import annotations

from typing import Annotated, Optional

import typer
from rich.markup import escape

from trackref3d.cli._ui import comma_list, err, parse_size, progress
from trackref3d.errors import TrackRef3DError

synth_app = typer.Typer(help="SynthRef: procedural benchmark scenes with exact ground truth.", no_args_is_help=True)


@synth_app.command("make")
def synth_make(
    out_uri: Annotated[str, typer.Option("--out", help="Scene folder to publish (local path, file:// or s3:// URI).")],
    seed: Annotated[int, typer.Option("--seed", help="Random seed: the scene is a function of it and the options.")] = 0,
    profile: Annotated[
        str,
        typer.Option(
            "--profile",
            help="small: 6 objects, 48 views at 160x120, ~31k Gaussians. tiny: small with coarser surfels, "
            "about a quarter of its Gaussians (quick trials and tests, not quality figures). large: 12 objects, "
            "200 views at 960x720, 1.0-1.1M Gaussians (a room-scale capture). Options below override it.",
        ),
    ] = "small",
    objects: Annotated[Optional[int], typer.Option("--objects", help="Objects on the table (1-40).")] = None,
    views: Annotated[Optional[int], typer.Option("--views", help="Cameras along the orbit, in capture order.")] = None,
    size: Annotated[Optional[str], typer.Option("--size", help="Image size WIDTHxHEIGHT.")] = None,
    spacing: Annotated[
        Optional[float], typer.Option("--spacing", help="Surfel spacing on objects in metres (0.0005-0.05; small: 0.005).")
    ] = None,
    background_spacing_scale: Annotated[
        Optional[float],
        typer.Option("--background-spacing-scale", help="Multiplies the table's and room's surfel spacings (0.05-4)."),
    ] = None,
    test_every: Annotated[int, typer.Option("--test-every", help="Every n-th view is a test view (0: none).")] = 8,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a scene already published there.")] = False,
    jobs: Annotated[
        int, typer.Option("--jobs", min=1, help="Render views in this many processes (same output; memory per process).")
    ] = 1,
) -> None:
    """Generate a SynthRef tabletop scene: images, cameras, Gaussians and ground truth.

    Views are rendered and written one at a time in each process, so memory follows one view
    and the cloud per process.
    """
    from trackref3d.synth.generate import SceneParams, make_scene

    width, height = parse_size(size) if size is not None else (None, None)
    params = SceneParams.profile(
        profile,
        seed=seed,
        objects=objects,
        views=views,
        width=width,
        height=height,
        spacing=spacing,
        background_spacing_scale=background_spacing_scale,
        test_every=test_every,
    )
    with progress("rendering views") as advance:
        summary = make_scene(out_uri, params, overwrite=overwrite, jobs=jobs, progress=advance)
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


def register(app: typer.Typer) -> None:
    app.add_typer(synth_app, name="synth")
