"""``trackref3d scene info``: what a capture holds."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Optional, cast

import typer
from rich.markup import escape
from rich.table import Table

from trackref3d.cli._ui import out, progress

if TYPE_CHECKING:
    from trackref3d.scene.scene import SceneFormat

scene_app = typer.Typer(help="Inspect captures (transforms.json, COLMAP, LLFF, 3DGS .ply).", no_args_is_help=True)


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

    # load_scene checks the word against FORMATS and raises ConfigError for any other.
    scene = load_scene(uri, format=cast("SceneFormat | None", format))
    with progress("checking images") as advance:
        summary = summarize(scene, check_images=check_images, progress=advance)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    print_summary(summary)


def _fmt_vec(v) -> str:
    return "(" + ", ".join(f"{x:.3g}" for x in v) + ")"


def print_summary(s: dict) -> None:
    """The rich table of :func:`trackref3d.scene.summary.summarize`'s result, then its warnings."""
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


def register(app: typer.Typer) -> None:
    app.add_typer(scene_app, name="scene")
