"""Writing an evaluation: ``report.json``, ``report.md`` and overlay PNGs, published atomically.

Layout of the output folder (any storage URI)::

    <out>/
      report.json          summary.report(): options, every breakdown, every pair
      report.md            the mIoU tables (groups, categories, targets) and the overlays
      overlays/<view>.png  one grid per view: a tile per (view, query)
      _SUCCESS             written last (storage.publish): readers never see a partial report

Overlay tiles: the view with true positives tinted green, false positives red, misses blue;
under it the query text and ``[group] IoU``.
"""

from __future__ import annotations

import textwrap
from collections.abc import Callable

import cv2
import numpy as np

from trackref3d import storage
from trackref3d.eval.referring import Evaluation
from trackref3d.eval.summary import REPORT_FORMAT, REPORT_VERSION, fmt, report, summary

#: Tints of an overlay tile: prediction and ground truth (green), prediction only (red), ground truth only (blue).
TP, FP, FN = (40, 200, 60), (230, 40, 40), (40, 90, 240)
CAPTION_LINES = 3
LINE_PX = 11
#: Overlay tiles per view by default (round-robin over groups and targets); None for all.
DEFAULT_OVERLAYS = 32


def overlay_tile(image: np.ndarray, pred: np.ndarray, gt: np.ndarray, caption: list[str], *, scale: int = 1) -> np.ndarray:
    """(H*scale + caption, W*scale, 3) uint8: the image with TP/FP/FN tinted and the caption lines below."""
    from PIL import Image, ImageDraw

    tinted = image.astype(np.float32).copy()
    for mask, color in ((pred & gt, TP), (pred & ~gt, FP), (~pred & gt, FN)):
        tinted[mask] = 0.45 * tinted[mask] + 0.55 * np.asarray(color, np.float32)
    tile: np.ndarray = tinted.astype(np.uint8)
    if scale > 1:
        tile = cv2.resize(tile, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h, w = tile.shape[:2]
    canvas = Image.new("RGB", (w, h + LINE_PX * len(caption) + 4), (24, 24, 24))
    canvas.paste(Image.fromarray(tile), (0, 0))
    draw = ImageDraw.Draw(canvas)
    for k, line in enumerate(caption):
        draw.text((2, h + 2 + LINE_PX * k), line, fill=(235, 235, 235) if k < len(caption) - 1 else (250, 210, 90))
    return np.asarray(canvas)


def _caption(text: str, group: str, iou: float | None, width_px: int) -> list[str]:
    chars = max(8, width_px // 6)  # the default bitmap font is 6 px per character
    lines = textwrap.wrap(text, chars) or [""]
    if len(lines) > CAPTION_LINES - 1:
        lines = lines[: CAPTION_LINES - 2] + [textwrap.shorten(" ".join(lines[CAPTION_LINES - 2 :]), chars, placeholder="...")]
    lines += [""] * (CAPTION_LINES - 1 - len(lines))
    score = "empty ground truth (skipped)" if iou is None else f"IoU {iou:.3f}"
    return lines + [f"[{group}] {score}"]


def choose_tiles(ev: Evaluation, view_id: str, limit: int | None) -> list[int]:
    """Indices into ``ev.pairs`` of the view's pairs to draw, ``limit`` at most: round-robin over
    (group, target) so that every group and object shows, each in query order; drawn in pair order."""
    idx = [k for k, p in enumerate(ev.pairs) if p.view_id == view_id]
    if limit is None or len(idx) <= limit:
        return idx
    keys: dict[tuple[str, str], list[int]] = {}
    for k in idx:
        q = ev.queries[ev.pairs[k].query]
        keys.setdefault((q.group, q.target or q.label), []).append(k)
    rank = {g: n for n, g in enumerate(ev.groups)}
    queues = [keys[key] for key in sorted(keys, key=lambda key: rank[key[0]])]
    chosen: list[int] = []
    while len(chosen) < limit and any(queues):
        for queue in queues:
            if queue and len(chosen) < limit:
                chosen.append(queue.pop(0))
    return sorted(chosen)


def overlay_grid(
    ev: Evaluation, view_id: str, image: np.ndarray, *, limit: int | None = DEFAULT_OVERLAYS, columns: int = 6
) -> np.ndarray:
    """One view's overlay tiles in a grid under a title line; needs an evaluation with kept masks."""
    from PIL import Image, ImageDraw

    scale = max(1, int(np.ceil(160 / image.shape[1])))
    tiles = []
    for k in choose_tiles(ev, view_id, limit):
        p = ev.pairs[k]
        q = ev.queries[p.query]
        pred, gt = ev.mask_pair(view_id, p.query)
        tiles.append(overlay_tile(image, pred, gt, _caption(q.text, q.group, p.iou, image.shape[1] * scale), scale=scale))
    n_pairs = sum(p.view_id == view_id for p in ev.pairs)
    title = f"view {view_id}: {len(tiles)} of {n_pairs} pairs   green: hit   red: false positive   blue: missed"
    if not tiles:
        canvas = Image.new("RGB", (max(320, image.shape[1]), 16), (0, 0, 0))
        ImageDraw.Draw(canvas).text((2, 2), title, fill=(255, 255, 255))
        return np.asarray(canvas)
    th, tw = tiles[0].shape[:2]
    cols = min(columns, len(tiles))
    rows = -(-len(tiles) // cols)
    grid = np.zeros((16 + rows * (th + 2), max(cols * (tw + 2), 6 * len(title) + 4), 3), np.uint8)
    for n, t in enumerate(tiles):
        y, x = 16 + (n // cols) * (th + 2), (n % cols) * (tw + 2)
        grid[y : y + th, x : x + tw] = t
    canvas = Image.fromarray(grid)
    ImageDraw.Draw(canvas).text((2, 2), title, fill=(255, 255, 255))
    return np.asarray(canvas)


def markdown(ev: Evaluation, overlays: dict[str, str] | None = None) -> str:
    """The report as markdown: headline, the per-group table, per-category and per-target tables, overlays."""
    s = summary(ev)
    meta = ev.meta
    pred = meta.get("predictor", {})
    scene = meta.get("scene", {})
    a = s["all"]
    lines = [
        f"# Evaluation: {ev.protocol}",
        "",
        f"- scene: `{scene.get('id', '?')}` ({scene.get('uri', '?')})",
        f"- predictor: {pred.get('label') or pred.get('name', '?')}",
        f"- views: {len(ev.views)} ({', '.join(ev.views[:12])}{', ...' if len(ev.views) > 12 else ''})",
    ]
    if "background_threshold" in meta:
        lines.append(
            f"- closed set: per-pixel argmax over {len(ev.queries)} classes; background where the "
            f"largest probability < {meta['background_threshold']}; mIoU over views x classes"
        )
    else:
        lines.append(f"- mask: probability >= {ev.threshold}; mIoU = mean IoU over (view, query) pairs")
    lines.append(f"- {a['skipped']} pairs with empty ground truth skipped")
    lines += ["", "| group | queries | pairs | skipped | mIoU |", "| --- | ---: | ---: | ---: | ---: |"]
    for g, c in s["groups"].items():
        lines.append(f"| {g} | {c['queries']} | {c['pairs']} | {c['skipped']} | {fmt(c['miou'])} |")
    lines.append(f"| **all** | {a['queries']} | {a['pairs']} | {a['skipped']} | **{fmt(a['miou'])}** |")
    groups = ev.groups
    for title, key in (("By category", "by_category"), ("By target", "by_target")):
        rows = s[key]
        if not rows or (key == "by_target" and rows.keys() == s["by_category"].keys()):
            continue
        lines += [
            "",
            f"## {title}",
            "",
            "| " + " | ".join([title.split()[-1], *groups, "all"]) + " |",
            "| --- |" + " ---: |" * (len(groups) + 1),
        ]
        for name, row in rows.items():
            cells = [fmt(row[g]["miou"]) if g in row else "" for g in groups]
            lines.append(f"| {name} | " + " | ".join(cells) + f" | {fmt(row['all']['miou'])} |")
    if overlays:
        lines += ["", "## Overlays", "", "Green: predicted and true; red: predicted only; blue: missed.", ""]
        for view_id, rel in overlays.items():
            lines += [f"### view {view_id}", "", f"![view {view_id}]({rel})", ""]
    return "\n".join(lines).rstrip() + "\n"


def write_report(
    ev: Evaluation,
    out_uri: str,
    *,
    load_image: Callable[[str], np.ndarray] | None = None,
    overlays: int | None = DEFAULT_OVERLAYS,
    overwrite: bool = False,
) -> str:
    """Publish ``report.json``, ``report.md`` and ``overlays/<view>.png`` under ``out_uri``, atomically.

    Args:
        ev: the evaluation (overlays need it run with ``keep_masks=True``).
        out_uri: the output folder (local path or storage URI).
        load_image: ``view_id -> (H, W, 3) uint8`` for the overlays; None draws on grey.
        overlays: tiles per view (round-robin over groups and targets); None: every pair; 0: no overlays.
        overwrite: replace an earlier report there.

    Returns:
        The normalised output URI. On any failure nothing is left at ``out_uri`` (an earlier
        report stays as it was) and the staging folder is removed.
    """
    out_uri = storage.normalize(out_uri)
    draw = overlays is None or overlays > 0
    if draw and ev.masks is None:
        raise ValueError("overlays need an evaluation run with keep_masks=True (or pass overlays=0)")
    marker = {"format": REPORT_FORMAT, "version": REPORT_VERSION, "protocol": ev.protocol}
    with storage.publish(out_uri, overwrite=overwrite, marker=marker) as stage:
        written: dict[str, str] = {}
        if draw:
            for view_id in ev.views:
                if load_image is not None:
                    image = np.asarray(load_image(view_id))
                else:
                    h, w = ev.mask_pair(view_id, next(p.query for p in ev.pairs if p.view_id == view_id))[0].shape
                    image = np.full((h, w, 3), 96, np.uint8)
                name = view_id.replace("/", "_").replace("\\", "_") + ".png"
                rel = f"overlays/{name}"
                storage.write_image(stage.path("overlays", name), overlay_grid(ev, view_id, image, limit=overlays))
                written[view_id] = rel
        storage.write_json(stage.path("report.json"), report(ev))
        storage.write_bytes(stage.path("report.md"), markdown(ev, written).encode("utf-8"))
    return out_uri
