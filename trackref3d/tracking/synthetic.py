"""Synthetic Gaussian supports with known identities, for tests and benchmarks of the
Gaussian-ID tracker at sizes no rendered scene reaches (1000 views x 20 masks).

The model (:func:`synthetic_supports`), everything drawn from ``seed``:

- ``objects`` objects each own ``gaussians_per_object`` Gaussians (a random subset of the ids),
  placed on a small sphere around the object's centre; the remaining ``background`` Gaussians
  lie on a large ring (the table). Each Gaussian faces a random azimuth.
- The camera orbits, ``views_per_orbit`` views per turn; a Gaussian faces the camera in view t
  when ``cos(azimuth - camera azimuth) > -0.2`` (a bit more than half of each object shows).
- Each object enters and leaves the view as a two-state Markov chain (stays with probability
  ``stay``, in view a share ``in_view`` of the time), so objects leave and re-enter; in view it
  is partly occluded (a random arc of its Gaussians hidden) with probability 0.2.
- A visible object gives a mask (missed with probability ``miss``): its visible Gaussians with
  shares drawn in [0.5, 1], a tenth of them dropped (erosion), plus a few background Gaussians
  with small shares (a dilated boundary). With probability ``duplicate`` the view holds a second
  mask of the object (a sub-part), with probability ``merge`` its mask is merged with the next
  visible object's (the ground truth is the larger part).
- False positives (ground truth 0) fill the view up to ``masks_per_view``: arcs of the visible
  background with shares in [0.3, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from trackref3d.perception.records import ViewDetections
from trackref3d.tracking.records import GaussianSupport
from trackref3d.tracking.supports import ViewSupports


@dataclass
class SyntheticSupports:
    """What :func:`synthetic_supports` makes: the tracker's inputs and the ground truth.

    Attributes:
        view_ids: in capture order.
        detections: view id -> ViewDetections (boxes and masks are placeholders: the supports carry it all).
        supports: view id -> ViewSupports.
        ground_truth: view id -> int64 object id per detection (0 = false positive).
        means: float32 (N, 3) Gaussian means.
        owner: int64 (N,) object id of each Gaussian (0 = background).
    """

    view_ids: list[str]
    detections: dict[str, ViewDetections]
    supports: dict[str, ViewSupports]
    ground_truth: dict[str, np.ndarray]
    means: np.ndarray
    owner: np.ndarray


def _arc(angles: np.ndarray, rng: np.random.Generator, width: float) -> np.ndarray:
    centre = rng.uniform(0, 2 * np.pi)
    return np.cos(angles - centre) > np.cos(width / 2)


def synthetic_supports(
    *,
    objects: int = 20,
    views: int = 250,
    masks_per_view: int = 20,
    gaussians_per_object: int = 300,
    background: int = 6000,
    views_per_orbit: int = 48,
    in_view: float = 0.85,
    stay: float = 0.95,
    miss: float = 0.05,
    duplicate: float = 0.02,
    merge: float = 0.02,
    seed: int = 0,
) -> SyntheticSupports:
    """Supports of ``views`` views with about ``masks_per_view`` masks each (module docstring)."""
    rng = np.random.default_rng(seed)
    n = objects * gaussians_per_object + background
    perm = rng.permutation(n)
    owner = np.zeros(n, np.int64)
    for k in range(objects):
        owner[perm[k * gaussians_per_object : (k + 1) * gaussians_per_object]] = k + 1
    facing = rng.uniform(0, 2 * np.pi, n)
    centres = np.c_[rng.uniform(-1, 1, (objects, 2)), np.zeros(objects)]
    means = np.zeros((n, 3))
    obj = owner > 0
    means[obj] = centres[owner[obj] - 1] + 0.05 * np.c_[np.cos(facing[obj]), np.sin(facing[obj]), rng.uniform(-1, 1, obj.sum())]
    means[~obj] = 2.0 * np.c_[np.cos(facing[~obj]), np.sin(facing[~obj]), np.zeros((~obj).sum())]
    members = [np.flatnonzero(owner == o + 1) for o in range(objects)]
    bg = np.flatnonzero(~obj)
    enter = (1 - stay) * in_view / max(1 - in_view, 1e-9)  # keeps the stationary share at in_view
    state = rng.random(objects) < in_view
    view_ids = [f"{t:05d}" for t in range(views)]
    detections, supports, gt = {}, {}, {}
    for t, vid in enumerate(view_ids):
        if t:
            flip = rng.random(objects)
            state = np.where(state, flip < stay, flip < enter)
        phi = 2 * np.pi * t / views_per_orbit
        faces = np.cos(facing - phi) > -0.2
        visible = faces.copy()
        visible[obj] &= state[owner[obj] - 1]
        masks: list[tuple[np.ndarray, np.ndarray]] = []
        labels: list[int] = []
        for o in np.flatnonzero(state):
            ids = members[o][faces[members[o]]]
            if rng.random() < 0.2:  # partly occluded
                hidden = _arc(facing[ids], rng, rng.uniform(0.5, 2.0))
                visible[ids[hidden]] = False
                ids = ids[~hidden]
            if not len(ids) or rng.random() < miss:
                continue
            keep = ids[rng.random(len(ids)) > 0.1]
            vis_bg = bg[visible[bg]]
            bleed = rng.choice(vis_bg, size=min(len(vis_bg), max(1, len(keep) // 20)), replace=False)
            masks.append((np.r_[keep, bleed], np.r_[rng.uniform(0.5, 1, len(keep)), rng.uniform(0.05, 0.5, len(bleed))]))
            labels.append(int(o) + 1)
            if rng.random() < duplicate:
                part = keep[_arc(facing[keep], rng, 2.5)]
                if len(part):
                    masks.append((part, rng.uniform(0.5, 1, len(part))))
                    labels.append(int(o) + 1)
        for i in range(len(masks) - 1):
            if labels[i] and labels[i + 1] and labels[i] != labels[i + 1] and rng.random() < merge:
                (ia, wa), (ib, wb) = masks[i], masks[i + 1]
                masks[i], labels[i] = (np.r_[ia, ib], np.r_[wa, wb]), labels[i] if len(ia) >= len(ib) else labels[i + 1]
                masks[i + 1], labels[i + 1] = (np.zeros(0, np.int64), np.zeros(0)), -1
        keep_m = [i for i, lab in enumerate(labels) if lab >= 0]
        masks, labels = [masks[i] for i in keep_m], [labels[i] for i in keep_m]
        vis_bg = np.flatnonzero(visible & ~obj)
        while len(masks) < masks_per_view and len(vis_bg):
            sel = vis_bg[_arc(facing[vis_bg], rng, rng.uniform(0.02, 0.06))]
            if len(sel):
                masks.append((sel, rng.uniform(0.3, 1, len(sel))))
                labels.append(0)
        vis_ids = np.flatnonzero(visible)
        sups = []
        for ids, w in masks:
            ids, first = np.unique(ids, return_index=True)
            sups.append(GaussianSupport(ids, w[first]))
        supports[vid] = ViewSupports(vid, tuple(sups), GaussianSupport(vis_ids, np.ones(len(vis_ids))))
        m = len(masks)
        detections[vid] = ViewDetections(vid, (1, 1), np.zeros((m, 4)), ("object",) * m, np.full(m, 0.5))
        gt[vid] = np.asarray(labels, np.int64)
    return SyntheticSupports(view_ids, detections, supports, gt, means.astype(np.float32), owner)
