"""Contact sheets: views with their ground-truth overlay, and the same views with detections.

``contact_sheet`` draws, for each chosen view, the image with the ground-truth instances
(tinted, outlined, labelled ``id category``) above the same image with a detector's output
(each detection's mask tinted, its box, ``label score``). Detections come from any
:class:`~trackref3d.perception.base.Detector`, for example the ``simulated`` backend.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from trackref3d.perception.base import mask_box
from trackref3d.perception.records import ViewDetections
from trackref3d.synth.groundtruth import SynthRef

#: Distinct overlay colours, indexed by instance id (or detection index) modulo the length.
OVERLAY = np.array(
    [
        (230, 25, 75),
        (60, 180, 75),
        (255, 225, 25),
        (0, 130, 200),
        (245, 130, 48),
        (145, 30, 180),
        (70, 240, 240),
        (240, 50, 230),
        (210, 245, 60),
        (250, 190, 212),
        (0, 128, 128),
        (170, 110, 40),
        (128, 0, 0),
        (0, 0, 128),
    ],
    np.uint8,
)


def _tint(image: np.ndarray, mask: np.ndarray, color: np.ndarray, strength: float = 0.55) -> None:
    image[mask] = (image[mask] * (1 - strength) + color * strength).astype(np.uint8)
    edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    image[edge] = color


def _label(image: np.ndarray, text: str, xy: tuple[int, int], color: np.ndarray) -> None:
    from PIL import Image, ImageDraw

    pil = Image.fromarray(image)
    draw = ImageDraw.Draw(pil)
    x, y = max(0, xy[0]), max(0, xy[1])
    box = draw.textbbox((x, y), text)
    draw.rectangle((box[0] - 1, box[1] - 1, box[2] + 1, box[3] + 1), fill=(0, 0, 0))
    draw.text((x, y), text, fill=tuple(int(c) for c in color))
    image[:] = np.asarray(pil)


def ground_truth_overlay(synth: SynthRef, view_id: str, scale: int = 3) -> np.ndarray:
    """(H*scale, W*scale, 3) uint8: the view with each object's visible pixels tinted and labelled."""
    image = synth.scene.load_image(view_id)
    inst = synth.instance_map(view_id)
    big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    inst_big = cv2.resize(inst, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    for o in synth.objects:
        m = inst_big == o.id
        box = mask_box(m)
        if box is None:  # not visible in this view
            continue
        color = OVERLAY[o.id % len(OVERLAY)]
        _tint(big, m, color)
        x1, y1, _, _ = box
        _label(big, f"{o.id} {o.category}", (int(x1), int(y1) - 11), color)
    return big


def detections_overlay(image: np.ndarray, det: ViewDetections, scale: int = 3) -> np.ndarray:
    """(H*scale, W*scale, 3) uint8: the image with each detection's mask, box and ``label score``."""
    big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    masks = det.mask_array() if det.masks is not None else None
    for i in range(len(det)):
        color = OVERLAY[(i + 1) % len(OVERLAY)]
        if masks is not None:
            m = cv2.resize(masks[i].astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST).astype(bool)
            _tint(big, m, color, 0.45)
        x1, y1, x2, y2 = (int(round(v * scale)) for v in det.boxes[i])
        cv2.rectangle(big, (x1, y1), (max(x1, x2 - 1), max(y1, y2 - 1)), tuple(int(c) for c in color), 1)
        _label(big, f"{det.labels[i]} {det.scores[i]:.2f}", (x1, y1 - 11), color)
    return big


def contact_sheet(
    synth: SynthRef, view_ids: Sequence[str], detections: Sequence[ViewDetections] | None = None, *, scale: int = 3
) -> np.ndarray:
    """One column per view: ground truth on top and, if given, the detections below (uint8 RGB)."""
    columns = []
    for k, view_id in enumerate(view_ids):
        cells = [ground_truth_overlay(synth, view_id, scale)]
        if detections is not None:
            cells.append(detections_overlay(synth.scene.load_image(view_id), detections[k], scale))
        col = np.concatenate([np.pad(c, ((2, 2), (2, 2), (0, 0)), constant_values=255) for c in cells], axis=0)
        columns.append(col)
    return np.concatenate(columns, axis=1)
