"""A tiny hand-made SynthRef scene, written in the documented layout (see
:mod:`trackref3d.synth.groundtruth`) without the generator: flat 2D shapes that move across
the views, so that visibility, occlusion, truncation and touching neighbours all vary.

Objects (back to front): 2 a bowl (static rectangle), 4 a book (a 3x3 px speck), 3 an apple
(a disc leaving the frame on the right), 1 a mug (an ellipse sliding over the bowl).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from trackref3d import storage
from trackref3d.synth.groundtruth import SynthObject, Visibility

MARGIN = 40  # the amodal canvas extends this far past every image border

CATEGORIES = {1: "mug", 2: "bowl", 3: "apple", 4: "book"}
COLOURS = {1: (200, 40, 40), 2: (40, 60, 200), 3: (60, 190, 60), 4: (230, 200, 40)}
DRAW_ORDER = (2, 4, 3, 1)


def _unit_rgb(rgb: tuple[int, int, int]) -> tuple[float, float, float]:
    """An 8-bit colour as floats in [0, 1]."""
    r, g, b = rgb
    return r / 255, g / 255, b / 255


def _shape(oid: int, t: int, height: int, width: int) -> np.ndarray:
    """Bool mask of object ``oid`` in view ``t`` on the canvas extended by MARGIN on every side."""
    ys, xs = np.mgrid[-MARGIN : height + MARGIN, -MARGIN : width + MARGIN] + 0.5
    sx, sy = width / 64, height / 48
    if oid == 1:
        cx, cy = (12 + 2.5 * t) * sx, 26 * sy
        return ((xs - cx) / (8 * sx)) ** 2 + ((ys - cy) / (10 * sy)) ** 2 <= 1
    if oid == 2:
        return (xs >= 22 * sx) & (xs < 40 * sx) & (ys >= 14 * sy) & (ys < 36 * sy)
    if oid == 3:
        cx, cy = (48 + 1.7 * t) * sx, 9 * sy
        return (xs - cx) ** 2 + (ys - cy) ** 2 <= (6 * sx) ** 2
    x0, y0 = round(4 * sx), round(41 * sy)
    return (xs >= x0) & (xs < x0 + 3) & (ys >= y0) & (ys < y0 + 3)


def make_tiny_synthref(root: Path, *, views: int = 12, width: int = 64, height: int = 48) -> Path:
    """Write a 4-object SynthRef scene of ``views`` views (``width x height``) under ``root``; returns ``root``."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    (root / "synthref" / "instances").mkdir(parents=True, exist_ok=True)
    crop = (slice(MARGIN, MARGIN + height), slice(MARGIN, MARGIN + width))
    frames, visibility = [], {}
    rng = np.random.default_rng(1234)
    ids = [f"{t:04d}" for t in range(views)]
    for t, vid in enumerate(ids):
        inst = np.zeros((height, width), np.uint16)
        image = np.empty((height, width, 3), np.uint8)
        image[:] = (120 + (t * 7) % 40, 110, 100)  # a per-view tint: every view's pixels differ
        image += rng.integers(0, 6, size=image.shape, dtype=np.uint8)
        amodal = {}
        for oid in DRAW_ORDER:
            full = _shape(oid, t, height, width)
            amodal[oid] = int(full.sum())
            inside = full[crop]
            inst[inside] = oid
            image[inside] = COLOURS[oid]
        per_view = {}
        for oid in CATEGORIES:
            m = inst == oid
            n = int(m.sum())
            box = None
            if n:
                r, c = np.flatnonzero(m.any(axis=1)), np.flatnonzero(m.any(axis=0))
                box = (float(c[0]), float(r[0]), float(c[-1] + 1), float(r[-1] + 1))
            per_view[str(oid)] = Visibility(n, amodal[oid], n / amodal[oid] if amodal[oid] else 0.0, box).to_dict()
        visibility[vid] = per_view
        storage.write_image(str(root / "images" / f"{vid}.png"), image)
        storage.write_image(str(root / "synthref" / "instances" / f"{vid}.png"), inst)
        angle = 2 * np.pi * t / views
        c2w = np.eye(4)
        c2w[:3, 3] = (np.cos(angle), np.sin(angle), 0.5)
        frames.append(
            {
                "file_path": f"images/{vid}.png",
                "fl_x": float(width),
                "fl_y": float(width),
                "cx": width / 2,
                "cy": height / 2,
                "w": width,
                "h": height,
                "transform_matrix": c2w.tolist(),
                "synthref_split": "test" if t % 8 == 7 else "train",
            }
        )
    (root / "transforms.json").write_text(json.dumps({"camera_model": "OPENCV", "frames": frames}))
    objects = [
        SynthObject(
            id=oid,
            category=cat,
            color="red",
            rgb=_unit_rgb(COLOURS[oid]),
            centroid=(0.0, 0.0, 0.05),
            size=(0.1, 0.1, 0.1),
            bbox_min=(-0.05, -0.05, 0.0),
            bbox_max=(0.05, 0.05, 0.1),
            yaw_deg=0.0,
            gaussians=(0, 0),
            descriptions=(f"the {cat}",),
        ).to_dict()
        for oid, cat in CATEGORIES.items()
    ]
    meta = {
        "format": "synthref",
        "version": 1,
        "seed": 0,
        "instance_threshold": 0.5,
        "objects": objects,
        "split": {"train": [v for t, v in enumerate(ids) if t % 8 != 7], "test": [v for t, v in enumerate(ids) if t % 8 == 7]},
        "params": {"objects": len(objects), "views": views, "width": width, "height": height},
    }
    (root / "synthref" / "scene.json").write_text(json.dumps(meta))
    (root / "synthref" / "visibility.json").write_text(json.dumps({"views": visibility}))
    (root / "_SUCCESS").write_text("{}")
    return root
