"""A DEVA-style tracker for captures without usable geometry: masks propagated frame to frame
with optical flow and matched by IoU (METHOD.md, Stage 2, step 1).

Rules, views taken in capture order (every view is a detection round):

1. **Propagation.** Every open track holds a mask in the previous view; it is warped into the
   current view with dense optical flow (OpenCV DIS, :func:`cv2.DISOpticalFlow_create`, computed
   from the current grey image back to the previous one, so the warp is a backward lookup with
   bilinear interpolation, thresholded at 0.5). Views without detections still propagate.
2. **Matching.** The current detections are matched to the propagated masks by the Hungarian
   algorithm (:func:`scipy.optimize.linear_sum_assignment`) on mask IoU; a pair joins when
   ``IoU > iou_threshold`` (0.5). A matched track's mask becomes the detection's mask.
3. **New tracks.** An unmatched, non-empty detection opens a track; empty masks stay UNTRACKED.
4. **Closing.** A track unmatched in a view counts a miss (its mask keeps propagating); after more
   than ``max_missed`` (10) consecutive misses it is closed and never matched again.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from trackref3d.perception.records import ViewDetections
from trackref3d.tracking.records import UNTRACKED, TrackSet

PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


def warp_masks(masks: np.ndarray, flow_back: np.ndarray) -> np.ndarray:
    """Bool ``(K, H, W)`` masks of the previous view moved into the current one.

    ``flow_back`` is float32 ``(H, W, 2)``: pixel (x, y) of the current view shows what pixel
    (x + fx, y + fy) of the previous view showed. Outside the previous image is empty.
    """
    h, w = flow_back.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    map_x, map_y = gx + flow_back[..., 0], gy + flow_back[..., 1]
    out = np.zeros((len(masks), h, w), bool)
    for i, m in enumerate(masks):
        warped = cv2.remap(m.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        out[i] = warped >= 0.5
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """float64 ``(M, K)`` IoU between bool masks ``a`` ``(M, H, W)`` and ``b`` ``(K, H, W)`` (0 for two empty masks)."""
    fa = a.reshape(len(a), -1).astype(np.float32)
    fb = b.reshape(len(b), -1).astype(np.float32)
    inter = fa @ fb.T
    union = fa.sum(1)[:, None] + fb.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0).astype(np.float64)


class FlowTracker:
    """DEVA-like mask tracking by optical-flow propagation and IoU matching (module docstring).

    Args:
        iou_threshold: a detection joins a propagated track when their IoU exceeds this (DEVA: 0.5).
        max_missed: a track is closed after more than this many consecutive views without a match (DEVA: 10).
        preset: DIS optical flow preset, ``"ultrafast"``, ``"fast"`` or ``"medium"``.
    """

    def __init__(self, *, iou_threshold: float = 0.5, max_missed: int = 10, preset: str = "medium"):
        if not 0.0 <= float(iou_threshold) < 1.0:
            raise ValueError(f"FlowTracker: iou_threshold must lie in [0, 1), got {iou_threshold}")
        if isinstance(max_missed, bool) or not isinstance(max_missed, int) or max_missed < 0:
            raise ValueError(f"FlowTracker: max_missed must be a non-negative integer, got {max_missed!r}")
        if preset not in PRESETS:
            raise ValueError(f"FlowTracker: preset must be one of {', '.join(PRESETS)}, got {preset!r}")
        self.iou_threshold = float(iou_threshold)
        self.max_missed = max_missed
        self.preset = preset

    def params(self) -> dict:
        return {"iou_threshold": self.iou_threshold, "max_missed": self.max_missed, "preset": self.preset}

    def track(
        self,
        view_ids: Sequence[str],
        detections: Mapping[str, ViewDetections],
        images: Callable[[str], np.ndarray],
    ) -> TrackSet:
        """Tracks of ``detections`` (with masks) over ``view_ids`` (capture order).

        ``images`` gives a view's RGB uint8 ``(H, W, 3)`` image: a callable ``view_id -> array``
        or a :class:`~trackref3d.scene.Scene` (its ``load_image``). Every view's image is read
        once, in order; all must have the same size, that of the detections.
        """
        t0 = time.perf_counter()
        load = images.load_image if hasattr(images, "load_image") else images
        if not callable(load):
            raise TypeError(f"images must be a callable view_id -> RGB array or a Scene, got {type(images).__name__}")
        view_ids = [str(v) for v in view_ids]
        if len(set(view_ids)) != len(view_ids):
            raise ValueError("view_ids must be unique")
        unknown = sorted(v for v in detections if v not in set(view_ids))
        if unknown:
            raise ValueError(f"detections of views the scene lacks: {unknown[:5]}")
        dis = cv2.DISOpticalFlow.create(PRESETS[self.preset])
        assignment: dict[str, np.ndarray] = {}
        masks: np.ndarray | None = None  # (K, H, W) open tracks' masks in the previous view
        ids: list[int] = []  # their track ids
        missed: list[int] = []  # their consecutive misses
        prev_gray, next_id, closed = None, 0, 0
        for vid in view_ids:
            gray = _gray(load(vid), vid)
            det = detections.get(vid)
            size = f"{gray.shape[1]}x{gray.shape[0]}"
            if det is not None and det.image_size != gray.shape:
                raise ValueError(f"view {vid!r}: detections are {det.width}x{det.height}, the image is {size}")
            if prev_gray is not None and prev_gray.shape != gray.shape:
                raise ValueError(f"view {vid!r}: image is {size}, the previous one {prev_gray.shape[1]}x{prev_gray.shape[0]}")
            if masks is None:
                masks = np.zeros((0, *gray.shape), bool)
            if ids and prev_gray is not None:  # open tracks come from a previous view
                # cv2's stubs require the output flow; None (let calc allocate it) is valid.
                masks = warp_masks(masks, dis.calc(gray, prev_gray, None))  # type: ignore[call-overload]
            n = len(det) if det is not None else 0
            a = np.full(n, UNTRACKED, np.int64)
            missed = [m + 1 for m in missed]
            if det is not None and n:
                if det.masks is None:
                    raise ValueError(f"view {vid!r}: detections have no masks (run a segmenter before tracking)")
                dm = det.mask_array()
                live = np.flatnonzero(dm.reshape(n, -1).any(1))
                if ids and len(live):
                    iou = mask_iou(dm[live], masks)
                    for i, k in zip(*linear_sum_assignment(-iou)):
                        if iou[i, k] > self.iou_threshold:
                            a[live[i]], masks[k], missed[k] = ids[k], dm[live[i]], 0
                new = [int(d) for d in live if a[d] == UNTRACKED]
                a[new] = np.arange(next_id, next_id + len(new))
                ids += a[new].tolist()
                missed += [0] * len(new)
                masks = np.concatenate([masks, dm[new]])
                next_id += len(new)
            keep = [k for k, m in enumerate(missed) if m <= self.max_missed]
            closed += len(missed) - len(keep)
            masks, ids, missed = masks[keep], [ids[k] for k in keep], [missed[k] for k in keep]
            assignment[vid] = a
            prev_gray = gray
        out = TrackSet.from_assignment(view_ids, assignment, "flow")
        out.stats.update(opened=next_id, closed=closed, seconds=time.perf_counter() - t0, params=self.params())
        return out


def _gray(image: np.ndarray, vid: str) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"view {vid!r}: image must be RGB uint8 (H, W, 3), got {img.dtype} {img.shape}")
    return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
