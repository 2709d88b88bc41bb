"""``trackref3d eval``: score a referring field (or the rendering ceiling) on a scene's views.

The command is a thin shell over :func:`~trackref3d.eval.plan.plan_eval` and
:func:`~trackref3d.eval.plan.run_eval`, which take any :class:`~trackref3d.eval.MaskPredictor`;
the field behind ``--field`` is loaded by :func:`load_field_predictor` (``trackref3d.field`` is
imported only there).
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated, Optional

import typer
from rich.markup import escape
from rich.table import Table

from trackref3d.cli._ui import CalibrationOption, LexiconOption, NearestTextOption, comma_list, err, out, progress
from trackref3d.errors import ConfigError

if TYPE_CHECKING:
    from trackref3d.synth import SynthRef


def load_field_predictor(
    field_uri: str,
    scene_uri: str | None = None,
    device: str | None = None,
    lexicon: str | None = None,
    nearest_text: bool = True,
    calibration: str | None = None,
):
    """The trained referring field at ``field_uri`` as a MaskPredictor (``trackref3d.field.load_predictor``;
    ``lexicon``: its query-time lexical back-off, None for the default; ``nearest_text``: its nearest-text
    back-off; ``calibration``: its logits' calibration, None for the default)."""
    from trackref3d.field.postprocess import DEFAULT_CALIBRATION
    from trackref3d.field.predict import DEFAULT_BACKOFF, load_predictor

    return load_predictor(
        field_uri,
        scene_uri=scene_uri,
        device=device,
        nearest_text=nearest_text,
        lexicon=lexicon or DEFAULT_BACKOFF,
        calibration=calibration or DEFAULT_CALIBRATION,
    )


def available_memory() -> int:
    """Bytes of memory available to this process without swapping (``MemAvailable`` of ``/proc/meminfo``;
    elsewhere the free pages ``os.sysconf`` reports)."""
    import os

    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))


def keep_field_responses(predictor, plan, views: list[str] | None) -> None:
    """Before a field's evaluation of several views (``views``: the evaluation's, None for each query's
    own): every Gaussian's final responses to the plan's texts computed once and kept
    (:meth:`~trackref3d.field.FieldPredictor.keep_responses`, within half the available memory), so that
    each view only gathers and renders them."""
    keep = getattr(predictor, "keep_responses", None)  # a predictor standing in for the field may not keep any
    if keep is None:
        return
    queries = plan.queries or ()
    try:
        views = sorted({v for q in queries for v in q.views_in(views)})
    except ConfigError:
        return  # the evaluation itself says what is wrong with the queries' views
    texts = list(dict.fromkeys(q.text for q in queries))
    if len(views) < 2 or not texts:
        return
    err.print(f"computing every Gaussian's responses to {len(texts)} texts once for {len(views)} views", highlight=False)
    keep(texts, max_bytes=available_memory() // 2)


def _overlays(text: str) -> int | None:
    if text == "all":
        return None
    if text == "none":
        return 0
    try:
        n = int(text)
    except ValueError:
        n = -1
    if n < 0:
        raise ConfigError("--overlays", f"expected a number of tiles per view, 'all' or 'none', got {text!r}")
    return n


def print_tables(ev, title: str) -> None:
    """The per-group mIoU table and, with categories, the per-category table (rich, stdout)."""
    from trackref3d.eval import summary
    from trackref3d.eval.summary import fmt

    s = summary(ev)
    t = Table(title=title, title_justify="left")
    for col in ("group", "queries", "pairs", "skipped", "mIoU"):
        t.add_column(col, justify="left" if col == "group" else "right")
    for g, c in s["groups"].items():
        t.add_row(escape(g), str(c["queries"]), str(c["pairs"]), str(c["skipped"]), fmt(c["miou"]))
    a = s["all"]
    t.add_row("[bold]all[/bold]", str(a["queries"]), str(a["pairs"]), str(a["skipped"]), f"[bold]{fmt(a['miou'])}[/bold]")
    out.print(t)
    if s["by_category"] and len(ev.groups) > 0:
        c = Table(title="mIoU by category", title_justify="left")
        c.add_column("category")
        for g in (*ev.groups, "all"):
            c.add_column(g, justify="right")
        for name, row in s["by_category"].items():
            c.add_row(escape(name), *(fmt(row[g]["miou"]) if g in row else "" for g in (*ev.groups, "all")))
        out.print(c)


def evaluate(
    scene: Annotated[Optional[str], typer.Option("--scene", help="The scene (default: the field's own scene).")] = None,
    field: Annotated[Optional[str], typer.Option("--field", help="A trained referring field (local path or s3:// URI).")] = None,
    oracle: Annotated[
        bool, typer.Option("--oracle", help="Evaluate the rendering ceiling instead of a field (SynthRef: true object labels).")
    ] = False,
    queries: Annotated[Optional[str], typer.Option("--queries", help="Query file (JSON, see docs/eval.md).")] = None,
    protocol: Annotated[str, typer.Option("--protocol", help="referring, lerf-ovs or 3d-ovs.")] = "referring",
    gt: Annotated[
        Optional[str], typer.Option("--gt", help="Ground truth: LERF-OVS frame JSON folder or 3D-OVS segmentations folder.")
    ] = None,
    views: Annotated[Optional[list[str]], typer.Option("--views", help="View ids (comma-separated or repeated).")] = None,
    groups: Annotated[str, typer.Option("--groups", help="SynthRef query groups.")] = "category,description,paraphrase",
    out_uri: Annotated[Optional[str], typer.Option("--out", help="Report folder: report.json, report.md, overlays/.")] = None,
    overlays: Annotated[str, typer.Option("--overlays", help="Overlay tiles per view: a number, 'all' or 'none'.")] = "32",
    threshold: Annotated[float, typer.Option("--threshold", help="Mask = probability >= this.")] = 0.5,
    background_threshold: Annotated[
        float, typer.Option("--background-threshold", help="3d-ovs: background where the best class is below this.")
    ] = 0.5,
    device: Annotated[Optional[str], typer.Option("--device", help="cpu, cuda, cuda:N (default: CUDA if available).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON instead of tables.")] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a report already written there.")] = False,
    lexicon: LexiconOption = None,
    nearest_text: NearestTextOption = True,
    calibration: CalibrationOption = None,
) -> None:
    """Evaluate referring segmentation: SynthRef test views and their ground-truth texts by default."""
    from trackref3d.eval import GaussianLabelPredictor, summary
    from trackref3d.eval.plan import EvalOptions, plan_eval, run_eval
    from trackref3d.synth import is_synthref, load_synthref

    if oracle == (field is not None):
        raise ConfigError("--field / --oracle", "give exactly one: --field URI (a trained field) or --oracle (the ceiling)")
    opts = EvalOptions(
        protocol=protocol,
        queries=queries,
        gt=gt,
        views=comma_list(*views) if views else None,
        out=out_uri,
        groups=tuple(comma_list(groups)),
        threshold=threshold,
        background_threshold=background_threshold,
        overlays=_overlays(overlays),
        overwrite=overwrite,
    )
    synth: SynthRef | None
    if oracle:
        if scene is None or not is_synthref(scene):
            raise ConfigError("--oracle", "the rendering ceiling needs --scene, a SynthRef scene (it reads the true labels)")
        synth = load_synthref(scene)
        plan = plan_eval(opts, synth.scene, synth)
        if any(q.masks is not None for q in plan.queries or ()):
            raise ConfigError("--oracle", "the ceiling answers SynthRef object targets only, not masks or polygons")
        predictor = GaussianLabelPredictor.from_synthref(synth, extra=plan.object_targets(), device=device)
        title = "mIoU: rendering ceiling (true object per Gaussian), not a method"
    else:
        assert field is not None  # exactly one of --field and --oracle, checked above
        predictor = load_field_predictor(
            field, scene, device, nearest_text=nearest_text, calibration=calibration, **({"lexicon": lexicon} if lexicon else {})
        )
        uri = scene or predictor.scene.uri
        synth = load_synthref(uri, load_gaussians=False) if is_synthref(uri) else None
        plan = plan_eval(opts, predictor.scene, synth)
        if plan.protocol != "3d-ovs":
            keep_field_responses(predictor, plan, opts.views or None)
        title = f"mIoU: {field}"
    with progress("evaluating views") as advance:
        ev, written = run_eval(predictor, plan, opts, synth=synth, progress=advance)
    if as_json:
        print(json.dumps({"protocol": ev.protocol, **ev.meta, "views": ev.views, "summary": summary(ev)}, indent=2))
    else:
        print_tables(ev, f"{title} ({ev.protocol}, {len(ev.views)} views)")
    secs = ev.meta["seconds"]
    note = f"; wrote {escape(written)}" if written else ""
    err.print(f"evaluated {len(ev.pairs)} (view, query) pairs in {secs['total']:.1f} s{note}", highlight=False)


def register(app: typer.Typer) -> None:
    app.command("eval")(evaluate)
