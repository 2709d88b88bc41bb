"""The demo's report: ``<out>/report/report.html`` and ``report.md`` with the images beside them.

Sections: what ran (inputs, timings), the scene's objects, the tracks table (least certain first,
:func:`~trackref3d.dataset.certainty.least_certain_first`, with keyframe thumbnails), the example queries (prediction against ground truth) and the mIoU table
by query group and category. Published atomically (:func:`trackref3d.storage.publish`).
"""

from __future__ import annotations

import dataclasses
import html
import textwrap
from collections.abc import Mapping, Sequence

import numpy as np

from trackref3d import storage
from trackref3d.dataset.certainty import FEW_VIEWS, least_certain_first
from trackref3d.eval.report import overlay_tile
from trackref3d.eval.summary import fmt, summary

THUMB_PX = 72
QUERY_SCALE = 2
CSS = """body{font-family:system-ui,sans-serif;margin:2em auto;max-width:1100px;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top;font-size:14px}
th{background:#f3f3f3}.num{text-align:right}.grid{display:flex;flex-wrap:wrap;gap:12px}
figure{margin:0}figcaption{font-size:13px;max-width:330px}small{color:#666}"""


def keyframe_thumbnail(dataset, track, image: np.ndarray, size: int = THUMB_PX) -> np.ndarray | None:
    """A ``(size, size, 3)`` crop of the keyframe around the track's mask (the mask outlined)."""
    import cv2

    from trackref3d.dataset.store import mask_array

    rows = [m for m in dataset.masks if m.view_id == track.keyframe_view and m.track_id == track.track_id]
    if not rows:
        return None
    mask = mask_array(dataset, rows[0])
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return None
    img = image.copy()
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, contours, -1, (255, 220, 0), 1)
    cy, cx = (ys.min() + ys.max()) // 2, (xs.min() + xs.max()) // 2
    half = max(ys.max() - ys.min(), xs.max() - xs.min()) // 2 + 4
    h, w = mask.shape
    y0, y1 = max(0, cy - half), min(h, cy + half + 1)
    x0, x1 = max(0, cx - half), min(w, cx + half + 1)
    return cv2.resize(img[y0:y1, x0:x1], (size, size), interpolation=cv2.INTER_NEAREST)


def _tracks_rows(dataset) -> list:
    return least_certain_first(dataset.tracks)


def _histogram(h: Mapping[str, int], n: int = 4) -> str:
    top = sorted(h.items(), key=lambda kv: (-kv[1], kv[0]))
    text = ", ".join(f"{k} {v}" for k, v in top[:n])
    return text + (f", +{len(top) - n} more" if len(top) > n else "")


def _miou_rows(ev) -> tuple[list[str], list[list[str]]]:
    s = summary(ev)
    groups = list(s["groups"])
    header = ["mIoU", *groups, "all"]
    rows = [["all objects", *(fmt(s["groups"][g]["miou"]) for g in groups), fmt(s["all"]["miou"])]]
    rows.append(["(view, query) pairs", *(str(s["groups"][g]["pairs"]) for g in groups), str(s["all"]["pairs"])])
    for cat, row in sorted(s["by_category"].items(), key=lambda kv: str(kv[0])):
        rows.append([cat, *(fmt(row[g]["miou"]) if g in row else "" for g in groups), fmt(row["all"]["miou"])])
    return header, rows


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    esc = [[str(c).replace("|", "\\|") for c in r] for r in [header, *rows]]
    lines = ["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in esc[1:]])


def _html_table(header: Sequence[str], rows: Sequence[Sequence[str]], raw_cols: Sequence[int] = ()) -> str:
    def cell(i: int, v: str, tag: str) -> str:
        body = v if i in raw_cols else html.escape(str(v))
        return f"<{tag}>{body}</{tag}>"

    head = "".join(cell(-1, h, "th") for h in header)
    body = "".join("<tr>" + "".join(cell(i, v, "td") for i, v in enumerate(r)) + "</tr>" for r in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def write_demo_report(
    out: str,
    *,
    synth,
    dataset,
    examples,
    evaluation,
    config,
    train_config,
    timings: Mapping[str, float],
    links: Mapping[str, str],
) -> tuple[str, str]:
    """Publish ``<out>/report/`` and return the URIs of ``report.html`` and ``report.md``."""
    dest = storage.join(out, "report")
    images: dict[str, np.ndarray] = {}
    frames: dict[str, np.ndarray] = {}

    def frame(view_id: str) -> np.ndarray:
        if view_id not in frames:
            frames[view_id] = synth.scene.load_image(view_id)
        return frames[view_id]

    track_rows_md, track_rows_html = [], []
    for t in _tracks_rows(dataset):
        thumb = keyframe_thumbnail(dataset, t, frame(t.keyframe_view))
        name = f"tracks/track_{t.track_id:03d}.png"
        if thumb is not None:
            images[name] = thumb
        descriptions = list(t.descriptions)
        shown = descriptions[:3] + ([f"(+{len(descriptions) - 3} more)"] if len(descriptions) > 3 else [])
        common = [
            str(t.track_id),
            t.canonical_label,
            str(t.n_views),
            f"{t.agreement:.2f}",
            _histogram(t.label_histogram),
            ", ".join(t.aliases) or "-",
            t.sense.line() if t.sense is not None else "-",
            t.keyframe_view,
        ]
        track_rows_md.append([*common, "; ".join(shown)])
        img = f'<img src="{name}" width="{THUMB_PX}">' if thumb is not None else ""
        desc_html = "<br>".join(html.escape(d) for d in shown)
        track_rows_html.append([img, *map(html.escape, common), desc_html])
    track_header = [
        "track",
        "canonical label",
        "views",
        "agreement",
        "label histogram",
        "aliases",
        "sense (WordNet)",
        "keyframe",
        "descriptions",
    ]

    order_note = (
        f"Tracks seen in fewer than {FEW_VIEWS} views come first, fewest views first (mostly false detections: "
        "one view always agrees with itself), then the others by ascending agreement."
    )
    figures = []
    for i, q in enumerate(examples):
        iou = q.iou
        width_chars = max(8, synth.scene.view(q.view_id).camera.width * QUERY_SCALE // 6)  # PIL's bitmap font: 6 px a character
        caption = textwrap.wrap(q.text, width_chars)[:3] or [""]
        caption.append(f"[{q.kind}] view {q.view_id}  IoU {'-' if iou is None else f'{iou:.3f}'}")
        name = f"queries/query_{i:02d}.png"
        images[name] = overlay_tile(frame(q.view_id), q.pred, q.gt, caption, scale=QUERY_SCALE)
        figures.append((name, q, iou))

    miou_header, miou_rows = _miou_rows(evaluation)
    c = dataset.counts()
    run_rows = [[k, f"{v:.1f} s"] for k, v in timings.items()]
    objects = [[str(o.id), o.name, o.category] for o in synth.objects]
    intro = (
        f"SynthRef scene seed {config.seed}: {len(synth.objects)} objects, {len(synth.scene.views)} views "
        f"({len(synth.split.get('train', ()))} train, {len(synth.split.get('test', ()))} test) at "
        f"{config.width}x{config.height}; simulated `{config.profile}` perception; "
        f"{c['detections']} masks became {c['tracks']} tracks with {c['canonical_labels']} canonical labels and "
        f"{c['descriptions']} descriptions; the field was trained with `{train_config.objective}` for "
        f"{train_config.epochs} epochs on the training views and evaluated on the test views."
    )
    legend = "Overlays: green = predicted and true, red = predicted only, blue = missed."

    md = [
        "# trackref3d demo",
        "",
        intro,
        "",
        "## Where things are",
        "",
        *(f"- {k}: `{v}`" for k, v in links.items()),
        "",
        "## mIoU on the test views",
        "",
        _md_table(miou_header, miou_rows),
        "",
        "Groups: `category` = short category names (ground truth: every instance), `description` = the scene's "
        "ground-truth descriptions, `paraphrase` = held-out phrasings no training text uses.",
        "",
        "## Example queries",
        "",
        legend,
        "",
        *(f"![{q.text.replace('[', '(').replace(']', ')')}]({name})" for name, q, _ in figures),
        "",
        "## Tracks (least certain first)",
        "",
        order_note,
        "",
        _md_table(track_header, track_rows_md),
        "",
        "## Scene objects (ground truth)",
        "",
        _md_table(["id", "name", "category"], objects),
        "",
        "## Timings",
        "",
        _md_table(["stage", "time"], run_rows),
        "",
        "## Configuration",
        "",
        "```json",
        _json(dataclasses.asdict(config)),
        _json(train_config.to_dict()),
        "```",
        "",
    ]
    fig_html = "".join(
        f'<figure><img src="{name}"><figcaption>{html.escape(q.text)}<br><small>{q.kind} query, view '
        f"{html.escape(q.view_id)}, IoU {'-' if iou is None else f'{iou:.3f}'}</small></figcaption></figure>"
        for name, q, iou in figures
    )
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>trackref3d demo</title><style>{CSS}</style></head><body>
<h1>trackref3d demo</h1><p>{html.escape(intro).replace("`", "")}</p>
<h2>mIoU on the test views</h2>{_html_table(miou_header, miou_rows)}
<p><small>category = short category names (ground truth: every instance); description = the scene's ground-truth
descriptions; paraphrase = held-out phrasings no training text uses.</small></p>
<h2>Example queries</h2><p><small>{legend}</small></p><div class="grid">{fig_html}</div>
<h2>Tracks (least certain first)</h2><p><small>{html.escape(order_note)}</small></p>{_html_table(["", *track_header], track_rows_html, raw_cols=(0, 9))}
<h2>Scene objects (ground truth)</h2>{_html_table(["id", "name", "category"], objects)}
<h2>Timings</h2>{_html_table(["stage", "time"], run_rows)}
<h2>Where things are</h2><ul>{"".join(f"<li>{html.escape(k)}: <code>{html.escape(v)}</code></li>" for k, v in links.items())}</ul>
</body></html>"""
    with storage.publish(dest, overwrite=True) as stage:
        for name, arr in images.items():
            storage.write_image(stage.path(name), arr)
        storage.write_bytes(stage.path("report.md"), "\n".join(md).encode())
        storage.write_bytes(stage.path("report.html"), page.encode())
    return storage.join(dest, "report.html"), storage.join(dest, "report.md")


def _json(obj) -> str:
    import json

    return json.dumps(obj, indent=2, sort_keys=True)
