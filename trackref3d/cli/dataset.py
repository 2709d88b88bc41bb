"""``trackref3d dataset show`` and ``dataset export``: inspect consensus datasets, export them for other tools."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from trackref3d.cli._ui import out

if TYPE_CHECKING:
    from rich.console import JustifyMethod

dataset_app = typer.Typer(help="Consensus datasets written by `trackref3d label`.", no_args_is_help=True)


def _clip(text: str, n: int) -> str:
    return text if len(text) <= n else text[: n - 1] + "…"


def _backend(b) -> str:
    if isinstance(b, dict):
        return str(b.get("name") or b.get("path") or b)
    return "-" if b in (None, "") else str(b)


@dataset_app.command("show")
def show(
    uri: Annotated[str, typer.Argument(help="A published scene (<root>/<dataset>/<scene>) or a dataset folder; local or s3://.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")] = False,
    descriptions: Annotated[int, typer.Option("--descriptions", min=0, help="Descriptions shown per track.")] = 2,
) -> None:
    """Summarise a consensus dataset: tracks (least certain first), counts and backends."""
    from trackref3d import storage
    from trackref3d.dataset import list_scenes, read_dataset, read_manifest
    from trackref3d.dataset.store import is_dataset_scene
    from trackref3d.dataset.summary import summarize
    from trackref3d.errors import StorageError

    uri = storage.normalize(uri)
    if not is_dataset_scene(uri) and storage.is_dir(uri) and not storage.exists(storage.join(uri, "manifest.json")):
        scenes = list_scenes(uri)
        if not scenes:
            raise StorageError(uri, "holds no published scene (expected <root>/<dataset>/<scene>/ with a _SUCCESS marker)")
        if len(scenes) > 1:
            _show_scenes(uri, scenes, as_json)
            return
        uri = storage.join(uri, scenes[0])
    summary = summarize(read_dataset(uri), read_manifest(uri), uri)
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    _print(summary, descriptions)


@dataset_app.command("export")
def export(
    uri: Annotated[
        str, typer.Argument(help="A published scene (<root>/<dataset>/<scene>) or a dataset folder with one; local or s3://.")
    ],
    fmt: Annotated[str, typer.Option("--format", help="coco (one JSON file) or ref-lerf (a folder).")],
    destination: Annotated[
        str, typer.Option("--out", help="Where to publish it: the JSON file (coco) or the folder (ref-lerf).")
    ],
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace an existing output (a ref-lerf folder only if it holds an export).")
    ] = False,
    summary: Annotated[
        Optional[str], typer.Option("--summary", help="Also write what was exported (format, where, counts) as JSON here.")
    ] = None,
) -> None:
    """Export a consensus dataset's scene as COCO instances or in the Ref-LERF layout, published atomically."""
    from trackref3d import storage
    from trackref3d.dataset.export import export_dataset

    result = export_dataset(uri, fmt, destination, overwrite=overwrite)
    c = result.counts
    what = (
        f"{c['images']} images, {c['annotations']} annotations, {c['categories']} categories"
        if result.format == "coco"
        else f"{c['frames']} frames, {c['objects']} object masks, {c['categories']} categories"
    )
    line = f"exported {escape(result.scene_id)} as {result.format} to {escape(result.uri)}: {what}"
    if summary is not None:
        summary_uri = storage.normalize(summary)
        storage.write_json(summary_uri, result.to_dict())
        line += f"; summary: {escape(summary_uri)}"
    out.print(line, highlight=False)


def _show_scenes(uri: str, scenes: list[str], as_json: bool) -> None:
    from trackref3d import storage
    from trackref3d.dataset import read_manifest

    rows = []
    for name in scenes:
        m = read_manifest(storage.join(uri, name))
        rows.append(
            {"scene": name, "uri": storage.join(uri, name), "counts": m.get("counts", {}), "content_hash": m["content_hash"]}
        )
    if as_json:
        print(json.dumps({"uri": uri, "scenes": rows}, indent=2))
        return
    t = Table(title=f"{len(rows)} scenes in {escape(uri)}", title_justify="left")
    for col in ("scene", "views", "masks", "tracks", "labels", "content"):
        t.add_column(col, justify="right" if col in ("views", "masks", "tracks", "labels") else "left")
    for r in rows:
        c = r["counts"]
        t.add_row(
            escape(r["scene"]),
            str(c.get("views", "")),
            str(c.get("detections", "")),
            str(c.get("tracks", "")),
            str(c.get("canonical_labels", "")),
            r["content_hash"][:12],
        )
    out.print(t)


def _print(s: dict, n_desc: int) -> None:
    head = Table(show_header=False, box=None, pad_edge=False)
    head.add_column(style="bold cyan")
    head.add_column()
    head.add_row("scene", f"{escape(s['scene']['id'])}  [dim]{escape(s['uri'])}[/dim]")
    head.add_row("dataset", f"{escape(s['dataset'])} (schema {s['schema_version']}, trackref3d {s['trackref3d_version']})")
    head.add_row("content", f"{s['content_hash'][:16]}  [dim]scene {s['scene']['content_hash'][:16]}[/dim]")
    c = s["counts"]
    head.add_row(
        "counts",
        f"{c['views']} views ({c['views_with_detections']} with detections), {c['detections']} masks "
        f"({c['untracked_masks']} untracked), {c['tracks']} tracks, {c['canonical_labels']} labels "
        f"from {c['raw_labels']} raw, {c['descriptions']} descriptions, {c['aliases']} aliases",
    )
    if s["mean_agreement"] is not None:
        head.add_row("agreement", f"mean {s['mean_agreement']:.2f}")
    head.add_row("few views", f"{s['few_view_tracks']} tracks seen in fewer than {s['few_views_below']} views")
    b = s["backends"]
    for key in ("detector", "segmenter", "captioner", "describer", "text_encoder"):
        if key in b:
            head.add_row(key.replace("_", " "), escape(_backend(b[key])))
    head.add_row("tracker", escape(str(s["tracker"] or b.get("tracker") or "-")))
    cfg = {k: v for k, v in s["consensus"].items() if not isinstance(v, (dict, list))}
    if cfg:
        head.add_row("consensus", escape(", ".join(f"{k}={v}" for k, v in cfg.items())))
    if s["timings"]:
        head.add_row("timings", ", ".join(f"{k} {v:.1f} s" for k, v in s["timings"].items() if isinstance(v, (int, float))))
    out.print(head)
    few = s["few_views_below"]
    t = Table(
        title=f"tracks, least certain first (seen in fewer than {few} views first, then by agreement)", title_justify="left"
    )
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("track", "right"),
        ("label", "left"),
        ("views", "right"),
        ("agreement", "right"),
        ("keyframe", "left"),
        ("aliases", "left"),
        ("sense", "left"),
        ("descriptions", "left"),
    )
    for col, just in columns:
        t.add_column(col, justify=just)
    for r in s["tracks"]:
        desc = " | ".join(_clip(d, 48) for d in r["descriptions"][:n_desc])
        more = len(r["descriptions"]) - n_desc
        t.add_row(
            str(r["track_id"]),
            escape(r["canonical_label"]),
            f"[yellow]{r['n_views']}[/yellow]" if r["few_views"] else str(r["n_views"]),
            f"{r['agreement']:.2f}",
            escape(r["keyframe_view"]),
            escape(", ".join(r["aliases"]) or "-"),
            escape(_sense(r["sense"])),
            escape(desc + (f" (+{more})" if more > 0 else "")),
        )
    out.print(t)


def _sense(sense: dict | None) -> str:
    """A track's sense, its synonyms and hypernyms, for the table."""
    if sense is None:
        return "-"
    words = [*sense["synonyms"], *sense["hypernyms"]]
    return sense["name"] + (f" ({', '.join(words)})" if words else "")


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")
