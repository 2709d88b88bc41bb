"""Simulated perception on SynthRef scenes: a Detector and a Segmenter that read the ground truth
and make the errors real open-vocabulary detectors make.

Spec: ``simulated:<scene uri>?profile=paper-like&seed=0`` (detector or segmenter), plus any
:class:`~trackref3d.synth.noise.NoiseProfile` field as an override (``&label_persistence=0.9``).
``device``, ``dtype`` and ``batch_size`` are accepted and ignored, as by ``precomputed``.
``latency=S`` makes each view cost ``S`` seconds of wall time (a sleep, like a model's compute
time, without its CPU load): the Ray pipeline's tests kill workers and drivers mid-job with it.
It changes no output.

The noise model (parameters: :class:`~trackref3d.synth.noise.NoiseProfile`; views are taken in
capture order ``t = 0 .. T-1``; ``f`` is an object's visible fraction in a view, ``a`` its
visible pixels, both from the scene's ``visibility.json``):

1. **Label distribution.** Each category has a vocabulary (:data:`~trackref3d.synth.noise.VOCABULARY`):
   its canonical name, synonyms and surface variants ("coffee mug", "mugs"), hypernyms
   ("container", "tableware"), confusable categories ("cup" for a mug) and rare wrong labels
   ("pitcher"). The kinds get the profile's weights, shared within a kind as 1, 1/2, 1/3, ...
   Only the canonical name counts as correct for exact-string label accuracy.
2. **Errors correlated along the path.** Per object, the label in view ``t`` is a Markov chain
   over all views in capture order: with probability ``label_persistence`` it is the label of
   view ``t - 1``, else a fresh draw from the distribution. So a wrong label persists for
   ``1 / (1 - label_persistence)`` views on average, and the chain's stationary distribution
   is the label distribution. Chains are drawn once, for the whole path, at construction, and
   run through views where the object is missed.
3. **Misses.** An object is detected with probability
   ``detect_max * L(visibility_slope (f - visibility_midpoint)) * L(area_slope ln(a / area_midpoint))``
   (``L`` the logistic; see :func:`~trackref3d.synth.noise.detection_probability`). Objects with no
   visible pixels, fewer than ``min_visible_pixels`` or ``f < min_visible_fraction`` never are.
4. **Masks** are the object's pixels in the view's instance map (so only its visible part), with
   boundary noise: with probability ``boundary_noise`` an erosion or a dilation (half each) by a
   disc of radius 1..``boundary_max_px`` px (an erosion that would remove more than half the mask
   is skipped). Boxes are the tight boxes of the final masks.
5. **Merges.** For each pair of detected objects whose visible pixels touch (8-connected), with
   probability ``merge_prob`` they come out as one detection: the union of their masks, the label
   and score of the one with more visible pixels. Groups merge transitively.
6. **False positives.** ``Poisson(false_positives)`` per view: an ellipse (semi-axes
   ``fp_min_radius..fp_max_radius`` of the image's short side) centred on a background pixel near
   the objects (inside their joint box grown by half its size: mostly the table), cut to the
   background, labelled with a draw from a random category's label distribution, score
   ``fp_score + N(0, score_noise)``.
7. **Scores**: ``score_base + score_visibility_gain * f + score_label_gain * q + N(0, score_noise)``
   clipped to [0.01, 0.99], with ``q`` = 1 for a canonical or variant label, 0.5 for a hypernym,
   0 otherwise: confident detections are the visible, correctly named ones.

Determinism: everything is a function of ``(seed, scene)``. Each random decision draws from a
generator seeded by ``SeedSequence(seed, spawn_key=...)`` with a key naming what it decides:
``(0, object)`` the object's label chain, ``(1, t, object)`` its detection, mask and score in
view ``t``, ``(2, t)`` the merges and false positives of view ``t``, ``(3, t, object)`` the
segmenter's mask. So results do not depend on the order or batching in which views are asked for.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from trackref3d.errors import ConfigError, SceneFormatError
from trackref3d.perception.base import check_image, mask_box
from trackref3d.perception.records import ViewDetections, check_boxes
from trackref3d.rle import encode
from trackref3d.synth.groundtruth import SynthRef, load_synthref
from trackref3d.synth.noise import (
    LABEL_QUALITY,
    VOCABULARY,
    NoiseProfile,
    detection_probability,
    label_chain,
    label_distribution,
)

_CHAIN, _OBJECT, _VIEW, _SEGMENT = 0, 1, 2, 3  # spawn-key tags (see the module docstring)
_MIN_FP_PIXELS = 4


def _disc(radius: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def boundary_noise(mask: np.ndarray, profile: NoiseProfile, rng: np.random.Generator) -> np.ndarray:
    """``mask`` (bool ``(H, W)``) eroded or dilated by a disc of radius 1..``boundary_max_px`` px
    with probability ``boundary_noise``; an erosion that would remove more than half the mask is
    skipped, and the image border does not erode (a truncated object keeps its edge on the border).
    Draws exactly three numbers from ``rng`` whatever happens."""
    apply, dilate = rng.random() < profile.boundary_noise, rng.random() < 0.5
    radius = int(rng.integers(1, max(1, profile.boundary_max_px) + 1))
    if not apply or profile.boundary_max_px < 1 or not mask.any():
        return mask
    u8 = mask.astype(np.uint8)
    if dilate:
        return cv2.dilate(u8, _disc(radius)).astype(bool)
    eroded = cv2.erode(u8, _disc(radius), borderType=cv2.BORDER_REPLICATE).astype(bool)
    return eroded if 2 * int(eroded.sum()) >= int(mask.sum()) else mask


def ellipse_in_box(box: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Bool ``(H, W)``: the pixels whose centres lie in the ellipse inscribed in ``box`` ``[x1, y1, x2, y2]``."""
    h, w = size
    x1, y1, x2, y2 = (float(v) for v in box)
    a, b = (x2 - x1) / 2, (y2 - y1) / 2
    if a <= 0 or b <= 0:
        return np.zeros((h, w), bool)
    xs = (np.arange(w) + 0.5 - (x1 + a)) / a
    ys = (np.arange(h) + 0.5 - (y1 + b)) / b
    return ys[:, None] ** 2 + xs[None, :] ** 2 <= 1.0


def box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """float64 ``(M,)`` IoU of one box ``[x1, y1, x2, y2]`` with boxes ``(M, 4)``."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    ix = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    iy = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = ix * iy
    union = (box[2] - box[0]) * (box[3] - box[1]) + (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def image_key(image: np.ndarray) -> str:
    """A digest of an image's shape and pixels (how the backends recognise a scene's views)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr(image.shape).encode())
    h.update(np.ascontiguousarray(image).tobytes())
    return h.hexdigest()


@dataclass
class _Candidate:
    object_id: int
    mask: np.ndarray
    label: str
    score: float
    visible_pixels: int
    visible: np.ndarray | None = None  # the object's ground-truth visible pixels (None for a false positive)


class _SimulatedScene:
    """What both backends share: the scene, the profile, the seed, and recognising views."""

    kind = "backend"

    def __init__(
        self,
        scene: str | SynthRef,
        *,
        profile: str | NoiseProfile = "paper-like",
        seed: int = 0,
        where: str | None = None,
        device=None,
        dtype=None,
        batch_size=None,
        latency: float = 0.0,
        **overrides,
    ):
        self.where = where or f"simulated:{scene.uri if isinstance(scene, SynthRef) else scene or ''}"
        if isinstance(latency, bool) or not isinstance(latency, (int, float)) or not 0 <= latency <= 60:
            raise ConfigError(self.where, f"latency must be seconds per view in [0, 60], got {latency!r}")
        self.latency = float(latency)
        if not isinstance(scene, (str, SynthRef)) or (isinstance(scene, str) and not scene.strip()):
            raise ConfigError(self.where, "needs the SynthRef scene: simulated:<scene uri>")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(self.where, f"seed must be a non-negative integer, got {seed!r}")
        if isinstance(profile, NoiseProfile):
            self.profile = profile.replace(where=self.where, **overrides)
        elif isinstance(profile, str):
            self.profile = NoiseProfile.preset(profile, where=self.where, **overrides)
        else:
            raise ConfigError(self.where, f"profile must be a preset name or a NoiseProfile, got {profile!r}")
        self.seed = seed
        self.synthref = scene if isinstance(scene, SynthRef) else load_synthref(scene, load_gaussians=False)
        self.view_index = {vid: t for t, vid in enumerate(self.synthref.view_ids)}
        self._keys: dict[str, str] | None = None  # view id -> image key
        self._by_key: dict[str, list[str]] | None = None
        self._one_key: dict[str, str] = {}  # view id -> image key, filled one view at a time by check_view

    def _rng(self, *key: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=key))

    def _image_keys(self) -> tuple[dict[str, str], dict[str, list[str]]]:
        if self._keys is None or self._by_key is None:
            keys = {}
            for v in self.synthref.scene.views:
                try:
                    keys[v.view_id] = image_key(self.synthref.scene.load_image(v))
                except SceneFormatError:
                    continue  # an unreadable view cannot be the (readable) image being recognised
            by_key: dict[str, list[str]] = {}
            for vid, k in keys.items():
                by_key.setdefault(k, []).append(vid)
            self._keys, self._by_key = keys, by_key
        return self._keys, self._by_key

    def _key_of(self, view_id: str) -> str:
        """One view's image key, reading only that view's image (a corrupt image elsewhere in the
        scene must not fail this view)."""
        if self._keys is not None and view_id in self._keys:
            return self._keys[view_id]
        if view_id not in self._one_key:
            self._one_key[view_id] = image_key(self.synthref.scene.load_image(view_id))
        return self._one_key[view_id]

    def identify(self, image: np.ndarray) -> str:
        """The view id of one of the scene's images (compared by pixels); ConfigError if it is none of them."""
        image = check_image(image, self.where)
        _, by_key = self._image_keys()
        found = by_key.get(image_key(image), [])
        if len(found) == 1:
            return found[0]
        if found:
            raise ConfigError(self.where, f"the image is identical in views {', '.join(found)}: pass view ids")
        h, w = image.shape[:2]
        raise ConfigError(
            self.where,
            f"a {w}x{h} image is not one of the {len(self.view_index)} views of {self.synthref.uri} "
            f"(simulated perception only sees the scene it was built on)",
        )

    def check_view(self, image: np.ndarray, view_id: str) -> str:
        """``view_id`` after checking that ``image`` is that view of the scene (size, then pixels)."""
        view_id = str(view_id)
        image = check_image(image, f"{self.where} view {view_id}")
        if view_id not in self.view_index:
            raise ConfigError(self.where, f"{self.synthref.uri} has no view {view_id!r}")
        cam = self.synthref.scene.view(view_id).camera
        if image.shape[:2] != (cam.height, cam.width):
            raise ConfigError(
                self.where, f"view {view_id} is {cam.width}x{cam.height} but the image is {image.shape[1]}x{image.shape[0]}"
            )
        if image_key(image) != self._key_of(view_id):
            raise ConfigError(self.where, f"the image passed as view {view_id} is not that view of {self.synthref.uri}")
        return view_id


class SimulatedDetector(_SimulatedScene):
    """A :class:`~trackref3d.perception.base.Detector` whose detections come from a SynthRef scene's
    ground truth through the noise model of the module docstring; masks included (RLE).

    Args:
        scene: the SynthRef scene (URI, or a loaded :class:`~trackref3d.synth.groundtruth.SynthRef`).
        profile: a preset name (``clean``, ``paper-like``, ``hard``) or a NoiseProfile.
        seed: non-negative integer; equal seeds give equal detections.
        **overrides: NoiseProfile fields replacing the profile's.
    """

    def __init__(self, scene: str | SynthRef, **kwargs):
        super().__init__(scene, **kwargs)
        self._chains: dict[int, tuple[tuple[str, ...], tuple[str, ...], np.ndarray]] = {}
        n = len(self.view_index)
        for obj in self.synthref.objects:
            labels, kinds, p = label_distribution(obj.category, self.profile)
            self._chains[obj.id] = (labels, kinds, label_chain(p, n, self.profile.label_persistence, self._rng(_CHAIN, obj.id)))
        self._fp_categories = sorted(VOCABULARY)

    def label_path(self, object_id: int) -> list[str]:
        """The object's label in every view, in capture order (whether or not it is detected there)."""
        labels, _, chain = self._chains[object_id]
        return [labels[i] for i in chain]

    def detect(self, images: Sequence[np.ndarray], view_ids: Sequence[str] | None = None) -> list[ViewDetections]:
        """One ViewDetections (with masks) per image. ``view_ids`` name the scene's views; without
        them each image is recognised by its pixels. ConfigError for an image that is not the view."""
        if view_ids is None:
            ids = [self.identify(im) for im in images]
        else:
            if len(view_ids) != len(images):
                raise ValueError(f"{self.where}: {len(images)} images but {len(view_ids)} view ids")
            ids = [self.check_view(im, vid) for im, vid in zip(images, view_ids)]
        if self.latency:
            time.sleep(self.latency * len(ids))
        return [self.detect_view(vid) for vid in ids]

    __call__ = detect

    def detect_view(self, view_id: str) -> ViewDetections:
        """The detections of one view by id, without reading its image."""
        if view_id not in self.view_index:
            raise ConfigError(self.where, f"{self.synthref.uri} has no view {view_id!r}")
        t = self.view_index[view_id]
        inst = self.synthref.instance_map(view_id)
        size = (int(inst.shape[0]), int(inst.shape[1]))
        prof = self.profile
        cands: list[_Candidate] = []
        for obj in self.synthref.objects:
            vis = self.synthref.visibility[view_id].get(obj.id)
            if vis is None or vis.visible_pixels <= 0:
                continue
            rng = self._rng(_OBJECT, t, obj.id)
            hit = rng.random() < detection_probability(prof, vis.visible_fraction, vis.visible_pixels)
            gt = inst == obj.id
            if not hit or not gt.any():
                continue
            mask = boundary_noise(gt, prof, rng)
            labels, kinds, chain = self._chains[obj.id]
            q = LABEL_QUALITY[kinds[chain[t]]]
            score = prof.score_base + prof.score_visibility_gain * vis.visible_fraction + prof.score_label_gain * q
            score += prof.score_noise * rng.standard_normal()
            cands.append(_Candidate(obj.id, mask, labels[chain[t]], float(np.clip(score, 0.01, 0.99)), int(gt.sum()), gt))
        view_rng = self._rng(_VIEW, t)
        dets = self._merge(cands, view_rng) + self._false_positives(inst, view_rng)
        dets.sort(key=lambda d: (-d.score, d.object_id))
        boxes = np.array([mask_box(d.mask) for d in dets], dtype=np.float32).reshape(-1, 4)
        return ViewDetections(
            view_id,
            size,
            boxes,
            tuple(d.label for d in dets),
            np.array([d.score for d in dets], dtype=np.float32),
            tuple(encode(d.mask) for d in dets),
        )

    def _merge(self, cands: list[_Candidate], rng: np.random.Generator) -> list[_Candidate]:
        """Merge touching detected objects (one draw per touching pair, in object-id order)."""
        if self.profile.merge_prob <= 0 or len(cands) < 2:
            return cands
        kernel = np.ones((3, 3), np.uint8)
        parent = list(range(len(cands)))

        def root(i: int) -> int:
            while parent[i] != i:
                i = parent[i]
            return i

        visible: list[np.ndarray] = []
        for c in cands:
            if c.visible is None:
                raise ValueError(f"object {c.object_id}: a detected object's candidate needs its visible pixels")
            visible.append(c.visible)
        grown = [cv2.dilate(v.astype(np.uint8), kernel).astype(bool) for v in visible]
        for i in range(len(cands)):
            for j in range(i + 1, len(cands)):
                if (grown[i] & visible[j]).any() and rng.random() < self.profile.merge_prob:
                    parent[root(j)] = root(i)
        groups: dict[int, list[_Candidate]] = {}
        for i, c in enumerate(cands):
            groups.setdefault(root(i), []).append(c)
        out = []
        for members in groups.values():
            lead = max(members, key=lambda c: (c.visible_pixels, -c.object_id))
            if len(members) > 1:
                union = np.logical_or.reduce([c.mask for c in members])
                lead = _Candidate(lead.object_id, union, lead.label, lead.score, lead.visible_pixels, lead.visible)
            out.append(lead)
        return out

    def _false_positives(self, inst: np.ndarray, rng: np.random.Generator) -> list[_Candidate]:
        prof = self.profile
        n = int(rng.poisson(prof.false_positives)) if prof.false_positives > 0 else 0
        if n == 0:
            return []
        h, w = inst.shape
        background = inst == 0
        region = np.zeros_like(background)
        box = mask_box(~background)
        if box is None:
            region[:] = True
        else:
            x1, y1, x2, y2 = box
            gx, gy = (x2 - x1) / 4, (y2 - y1) / 4  # grow by half the size: a quarter on each side
            rows = slice(max(0, int(y1 - gy)), min(h, int(np.ceil(y2 + gy))))
            region[rows, max(0, int(x1 - gx)) : min(w, int(np.ceil(x2 + gx)))] = True
        ys, xs = np.nonzero(background & region)
        out: list[_Candidate] = []
        short = min(h, w)
        for _ in range(n):
            k = int(rng.integers(0, max(1, ys.size)))
            rx, ry = (short * rng.uniform(prof.fp_min_radius, prof.fp_max_radius, size=2)).tolist()
            angle = float(rng.uniform(0, 180))
            category = self._fp_categories[int(rng.integers(0, len(self._fp_categories)))]
            labels, _, p = label_distribution(category, prof)
            label = labels[int(rng.choice(len(labels), p=p))]
            score = float(np.clip(prof.fp_score + prof.score_noise * rng.standard_normal(), 0.01, 0.99))
            if ys.size == 0:
                continue
            blob = np.zeros((h, w), np.uint8)
            axes = (max(1, round(rx)), max(1, round(ry)))
            cv2.ellipse(blob, (int(xs[k]), int(ys[k])), axes, angle, 0, 360, 1, thickness=-1)
            mask = blob.astype(bool) & background
            if int(mask.sum()) >= _MIN_FP_PIXELS:
                out.append(_Candidate(0, mask, label, score, 0))
        return out


class SimulatedSegmenter(_SimulatedScene):
    """A :class:`~trackref3d.perception.base.Segmenter` on a SynthRef scene: per box, the visible
    ground-truth mask of the object whose visible box overlaps it best (IoU at least
    ``min_box_iou``), with the profile's boundary noise; an ellipse inscribed in the box when no
    object matches. Views are recognised by their pixels. Arguments as :class:`SimulatedDetector`,
    plus ``min_box_iou`` (default 0.1)."""

    def __init__(self, scene: str | SynthRef, *, min_box_iou: float = 0.1, **kwargs):
        super().__init__(scene, **kwargs)
        if isinstance(min_box_iou, bool) or not isinstance(min_box_iou, (int, float)) or not 0 <= min_box_iou <= 1:
            raise ConfigError(self.where, f"min_box_iou must be a number in [0, 1], got {min_box_iou!r}")
        self.min_box_iou = float(min_box_iou)

    def segment(self, image: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """Bool masks ``(N, H, W)`` for float boxes ``(N, 4)`` in pixels of ``image`` (one of the scene's views)."""
        return self.segment_view(self.identify(image), boxes)

    def segment_batch(self, images: Sequence[np.ndarray], boxes: Sequence[np.ndarray]) -> list[np.ndarray]:
        if len(images) != len(boxes):
            raise ValueError(f"{self.where}: {len(images)} images but {len(boxes)} box arrays")
        if self.latency:
            time.sleep(self.latency * len(images))
        return [self.segment_view(self.identify(im), b) for im, b in zip(images, boxes)]

    __call__ = segment_batch

    def segment_view(self, view_id: str, boxes: np.ndarray) -> np.ndarray:
        """:meth:`segment` for a view given by id."""
        if view_id not in self.view_index:
            raise ConfigError(self.where, f"{self.synthref.uri} has no view {view_id!r}")
        boxes = check_boxes(boxes, f"{self.where} view {view_id}")
        inst = self.synthref.instance_map(view_id)
        size = (int(inst.shape[0]), int(inst.shape[1]))
        t = self.view_index[view_id]
        visible = [(oid, v.bbox) for oid, v in sorted(self.synthref.visibility[view_id].items()) if v.bbox is not None]
        ids = [oid for oid, _ in visible]
        gt_boxes = np.array([b for _, b in visible], dtype=np.float64).reshape(-1, 4)
        out = np.zeros((len(boxes), *size), bool)
        for i, box in enumerate(boxes.astype(np.float64)):
            iou = box_iou(box, gt_boxes)
            if iou.size and iou.max() >= self.min_box_iou and iou.max() > 0:
                oid = ids[int(np.argmax(iou))]
                gt = inst == oid
                if gt.any():
                    out[i] = boundary_noise(gt, self.profile, self._rng(_SEGMENT, t, oid))
                    continue
            out[i] = ellipse_in_box(box, size)
        return out
