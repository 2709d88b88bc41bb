"""Colour naming on SynthRef: the survey's terms in CIELAB against SynthRef's own palette, side by side.

    .venv/bin/python benchmarks/colour_bench.py [--seeds 5] [--objects 6] [--views 48] [--size 160x120] [--workdir DIR]

Per seed a SynthRef scene (generated into ``--workdir`` and reused there, or a temporary folder). Each
object's ground-truth visible mask (from the instance maps) is named by three namers, and a name is
right when its head term (:func:`trackref3d.language.colors.basic_term`: "light red" -> "red") is the
object's ground-truth colour:

- ``palette``: :class:`~trackref3d.language.colors.PaletteColorNamer`, SynthRef's 12 colours in HSV (the
  baseline: it knows the colours the scenes are painted with);
- ``survey``: :class:`~trackref3d.language.colors.ColorNamer`, the xkcd survey's basic terms with light /
  dark modifiers in CIELAB (the default);
- ``+grays``: the same with the survey's "light grey" and "dark grey" as well (what leaving them out of
  the default vocabulary is worth).

Two sets of masks: (a) every visible object mask of >= 20 px in every view; (b) one keyframe per object,
picked from its masks of (a) by the consensus's default rule (:func:`trackref3d.consensus.select_keyframe`,
``weighted``). Printed: accuracy overall and per ground-truth colour, and the names the survey namer said.
Exit code 1 when ``survey`` is below ``palette`` overall on (a).
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict

from synthref_scenes import add_scene_arguments, published_scene, scene_root

from trackref3d.consensus import select_keyframe
from trackref3d.language.colors import ColorNamer, PaletteColorNamer, basic_term, survey_colours
from trackref3d.synth import load_synthref

MIN_PIXELS = 20


def namers() -> dict[str, ColorNamer | PaletteColorNamer]:
    return {"palette": PaletteColorNamer(), "survey": ColorNamer(), "+grays": ColorNamer(palette=survey_colours())}


def scene_masks(uri: str, min_pixels: int = MIN_PIXELS) -> tuple[list[tuple[str, int, str, dict]], set[int]]:
    """Every visible object mask (>= ``min_pixels``) of a scene as ``(view, object id, ground-truth colour,
    {namer: name})``, and the indices of the keyframe rows (one per object)."""
    sr = load_synthref(uri, load_gaussians=False)
    by_namer = namers()
    rows: list[tuple[str, int, str, dict]] = []
    areas: defaultdict[int, list[tuple[int, float]]] = defaultdict(list)
    for v in sr.view_ids:
        inst, image = sr.instance_map(v), sr.scene.load_image(v)
        for o in sr.objects:
            mask = inst == o.id
            if mask.sum() >= min_pixels:
                areas[o.id].append((len(rows), float(mask.sum())))
                rows.append((v, o.id, o.color, {k: n.of_mask(image, mask) for k, n in by_namer.items()}))
    keyframes = {entries[select_keyframe([a for _, a in entries], "weighted")][0] for entries in areas.values()}
    return rows, keyframes


def table(title: str, rows: list) -> dict[str, float]:
    """Print accuracy per namer, overall and per ground-truth colour; return the overall accuracies."""
    names = list(namers())
    by_colour: dict[str, list] = defaultdict(list)
    for r in rows:
        by_colour[r[2]].append(r)
    said: dict[str, Counter] = defaultdict(Counter)
    for r in rows:
        said[r[2]][r[3]["survey"]] += 1
    print(f"\n{title}")
    print(f"{'ground truth':>13} {'masks':>6}  " + "  ".join(f"{k:>8}" for k in names) + "  survey said")
    overall = {}
    for colour in [*sorted(by_colour), "all"]:
        group = rows if colour == "all" else by_colour[colour]
        acc = {k: sum(basic_term(r[3][k] or "") == r[2] for r in group) / max(1, len(group)) for k in names}
        if colour == "all":
            overall = acc
        words = "" if colour == "all" else ", ".join(f"{w} {c}" for w, c in said[colour].most_common())
        print(f"{colour:>13} {len(group):>6}  " + "  ".join(f"{acc[k]:>8.3f}" for k in names) + f"  {words}")
    return overall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(ap)
    args = ap.parse_args()
    root = scene_root(args, "colour-bench-")
    every, keyframes = [], []
    for seed in range(args.seeds):
        uri, _ = published_scene(root, seed, args)
        rows, keys = scene_masks(uri)
        every += rows
        keyframes += [r for i, r in enumerate(rows) if i in keys]
    print(f"{args.seeds} SynthRef scenes ({args.objects} objects, {args.views} views, {args.size});", end=" ")
    print("a name is right when its head term is the ground-truth colour")
    a = table(f"(a) every visible object mask >= {MIN_PIXELS} px, every view", every)
    table("(b) one keyframe per object (weighted rule on the ground-truth masks)", keyframes)
    return 0 if a["survey"] >= a["palette"] else 1


if __name__ == "__main__":
    sys.exit(main())
