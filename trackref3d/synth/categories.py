"""The SynthRef object grammar: a named colour palette and 13 categories built from primitives.

Each :class:`Category` draws an instance from its own size range (``size`` in [0, 1] picks
where in the range; the other proportions are drawn from ``rng``) and returns its surfels in
the object's local frame: metres, +z up, resting on z = 0, centred on the z axis. Parts that
are not the body (a bottle's cap, an apple's stem, a book's pages) have fixed colours.

| category | shape | size range (m) | colours |
| --- | --- | --- | --- |
| mug | open cylinder, bottom, C-shaped handle | radius 0.035-0.048, height 0.085-0.115 | 8 |
| cup | open truncated cone, wider at the top | base radius 0.026-0.034, height 0.07-0.10 | 7 |
| bowl | open quarter-ellipse of revolution | radius 0.065-0.10, height 0.45-0.55 radius | 7 |
| plate | flat disc with a raised rim | radius 0.09-0.13, height 0.015-0.02 | 5 |
| bottle | cylinder, shoulder, neck, cap | radius 0.028-0.04, height 0.18-0.28 | 6 |
| can | closed cylinder, metal lid | radius 0.032-0.035, height 0.095-0.125 | 6 |
| box | closed cuboid | 0.08-0.18 x 0.08-0.16 x 0.06-0.14 | 6 |
| book | flat cuboid, cream page edges | 0.15-0.20 x 0.21-0.26 x 0.02-0.04 | 7 |
| ball | sphere | radius 0.05-0.085 | 7 |
| apple | squashed sphere, stem | radius 0.035-0.045 | 3 |
| banana | tapered tube along an arc, dark tips | arc radius 0.09-0.12, thickness 0.015-0.02 | 2 |
| vase | bulging body of revolution, narrow neck | radius 0.045-0.07, height 0.16-0.26 | 7 |
| orange | dimpled sphere | radius 0.035-0.045 | 1 |
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from trackref3d.language.colors import BASIC_PALETTE
from trackref3d.synth.surfels import Surfels, box, revolve, tube

#: The colours objects are painted with; the names are the ground-truth colour words.
PALETTE = BASIC_PALETTE

#: Fixed colours of non-body parts, by part index > 0 (per category below).
CAP_GRAY = (0.25, 0.25, 0.27)
METAL = (0.72, 0.72, 0.74)
STEM_BROWN = (0.30, 0.20, 0.08)
PAGES = (0.95, 0.92, 0.82)


@dataclass(frozen=True)
class Model:
    """An object instance in its local frame: surfels and the RGB of each part (index 0 = body)."""

    surfels: Surfels
    part_colors: tuple[tuple[float, float, float], ...]

    def colors(self, rng: np.random.Generator, noise: float = 0.04) -> np.ndarray:
        """(M, 3) per-surfel RGB: the part's colour with a little multiplicative noise."""
        base = np.asarray(self.part_colors, np.float64)[self.surfels.part]
        return np.clip(base * (1.0 + rng.normal(0.0, noise, (len(base), 1))), 0.0, 1.0)


@dataclass(frozen=True)
class Category:
    """A category of the grammar: its canonical name, allowed colours and builder."""

    name: str
    colors: tuple[str, ...]
    build: Callable[[np.random.Generator, float, float, tuple[float, float, float]], Model]

    def make(self, rng: np.random.Generator, size: float, spacing: float, color: str) -> Model:
        if color not in self.colors:
            raise ValueError(f"a {self.name} cannot be {color}; its colours are {', '.join(self.colors)}")
        return self.build(rng, float(np.clip(size, 0.0, 1.0)), spacing, PALETTE[color])


def _lerp(lo: float, hi: float, t: float) -> float:
    return lo + (hi - lo) * t


def _arc(n: int, a0: float, a1: float) -> np.ndarray:
    return np.linspace(a0, a1, n)


def _mug(rng, size, h, rgb) -> Model:
    r, height = _lerp(0.035, 0.048, size), _lerp(0.085, 0.115, size) * rng.uniform(0.95, 1.05)
    body = revolve([(0.0, 0.0), (r, 0.0), (r, height)], h, rng)
    # A C-shaped handle on +x: a half circle in the x-z plane, ends touching the wall.
    a = 0.3 * height
    t = _arc(24, -math.pi / 2, math.pi / 2)
    centre = np.stack([r + 0.6 * a * np.cos(t), np.zeros_like(t), height * 0.5 + a * np.sin(t)], axis=1)
    handle = tube(centre, 0.15 * a, h * 0.7, rng, caps=False)
    return Model(Surfels.concat([body, handle]), (rgb,))


def _cup(rng, size, h, rgb) -> Model:
    r0, height = _lerp(0.026, 0.034, size), _lerp(0.07, 0.10, size)
    return Model(revolve([(0.0, 0.0), (r0, 0.0), (r0 * rng.uniform(1.3, 1.45), height)], h, rng), (rgb,))


def _bowl(rng, size, h, rgb) -> Model:
    big = _lerp(0.065, 0.10, size)
    height = big * rng.uniform(0.45, 0.55)
    foot = 0.45 * big
    t = _arc(16, 0.0, math.pi / 2)
    profile = [(0.0, 0.0)] + [(foot + (big - foot) * math.sin(a), height * (1 - math.cos(a))) for a in t]
    return Model(revolve(profile, h, rng), (rgb,))


def _plate(rng, size, h, rgb) -> Model:
    r, height = _lerp(0.09, 0.13, size), rng.uniform(0.015, 0.02)
    return Model(revolve([(0.0, 0.0), (0.72 * r, 0.0), (r, height)], h, rng), (rgb,))


def _bottle(rng, size, h, rgb) -> Model:
    r, height = _lerp(0.028, 0.04, size), _lerp(0.18, 0.28, size)
    neck = 0.38 * r
    body = revolve([(0.0, 0.0), (r, 0.0), (r, 0.62 * height), (neck, 0.82 * height), (neck, 0.93 * height)], h, rng)
    cap = revolve([(neck * 1.1, 0.93 * height), (neck * 1.1, height), (0.0, height)], h, rng, part=1)
    return Model(Surfels.concat([body, cap]), (rgb, CAP_GRAY))


def _can(rng, size, h, rgb) -> Model:
    r, height = _lerp(0.032, 0.035, size), _lerp(0.095, 0.125, size)
    side = revolve([(0.0, 0.0), (r, 0.0), (r, 0.97 * height)], h, rng)
    lid = revolve([(r, 0.97 * height), (0.92 * r, height), (0.0, height)], h, rng, part=1)
    return Model(Surfels.concat([side, lid]), (rgb, METAL))


def _box(rng, size, h, rgb) -> Model:
    dims = (_lerp(0.08, 0.18, size), _lerp(0.08, 0.16, rng.uniform(0.2, 1.0) * size + 0.1), _lerp(0.06, 0.14, size))
    return Model(box(dims, h, rng), (rgb,))


def _book(rng, size, h, rgb) -> Model:
    dims = (_lerp(0.15, 0.20, size), _lerp(0.21, 0.26, size), rng.uniform(0.02, 0.04))
    # Covers on top and bottom, spine on -x; the other three edges show the pages.
    return Model(box(dims, h, rng, parts={"+x": 1, "-y": 1, "+y": 1}), (rgb, PAGES))


def _sphere_profile(r: float, squash: float = 1.0, n: int = 24) -> list[tuple[float, float]]:
    t = _arc(n, 0.0, math.pi)
    return [(r * math.sin(a), squash * r * (1 - math.cos(a))) for a in t]


def _ball(rng, size, h, rgb) -> Model:
    return Model(revolve(_sphere_profile(_lerp(0.05, 0.085, size)), h, rng), (rgb,))


def _apple(rng, size, h, rgb) -> Model:
    r = _lerp(0.035, 0.045, size)
    body = revolve(_sphere_profile(r, 0.88), h, rng)
    top = 2 * 0.88 * r
    stem = tube([(0.0, 0.0, top - 0.004), (0.002, 0.0, top + 0.008), (0.005, 0.0, top + 0.014)], 0.0025, h * 0.5, rng, part=1)
    return Model(Surfels.concat([body, stem]), (rgb, STEM_BROWN))


def _banana(rng, size, h, rgb) -> Model:
    arc_r, thick = _lerp(0.09, 0.12, size), _lerp(0.015, 0.02, size)
    t = _arc(32, -0.95, 0.95)  # about 110 degrees of arc, lying on the table
    centre = np.stack([arc_r * np.sin(t), arc_r * (1 - np.cos(t)) - 0.5 * arc_r * (1 - math.cos(0.95)), np.zeros_like(t)], 1)
    radius = thick * (0.35 + 0.65 * np.cos(t / 0.95 * math.pi / 2) ** 0.6)
    centre[:, 2] = radius.max()  # resting on the table
    body = tube(centre, radius, h, rng)
    # Dark tips: the last few millimetres of each end.
    part = (np.abs(body.points[:, 0]) > 0.9 * np.abs(centre[:, 0]).max()).astype(np.int8)
    return Model(Surfels(body.points, body.normals, body.spacing, part), (rgb, STEM_BROWN))


def _vase(rng, size, h, rgb) -> Model:
    r, height = _lerp(0.045, 0.07, size), _lerp(0.16, 0.26, size)
    neck = rng.uniform(0.38, 0.5)
    profile = [
        (0.0, 0.0),
        (0.62 * r, 0.0),
        (r, 0.3 * height),
        (0.9 * r, 0.55 * height),
        (neck * r, 0.82 * height),
        (neck * r * 1.25, height),
    ]
    return Model(revolve(profile, h, rng), (rgb,))


def _orange(rng, size, h, rgb) -> Model:
    body = revolve(_sphere_profile(_lerp(0.035, 0.045, size), 0.95), h, rng)
    return Model(body, (rgb,))


CATEGORIES: dict[str, Category] = {
    c.name: c
    for c in (
        Category("mug", ("red", "blue", "white", "green", "yellow", "black", "teal", "pink"), _mug),
        Category("cup", ("white", "red", "blue", "green", "yellow", "pink", "teal"), _cup),
        Category("bowl", ("white", "blue", "red", "green", "yellow", "orange", "teal"), _bowl),
        Category("plate", ("white", "blue", "gray", "green", "yellow"), _plate),
        Category("bottle", ("green", "blue", "teal", "gray", "white", "red"), _bottle),
        Category("can", ("red", "blue", "green", "yellow", "gray", "orange"), _can),
        Category("box", ("brown", "red", "blue", "green", "yellow", "white"), _box),
        Category("book", ("red", "blue", "green", "yellow", "black", "purple", "orange"), _book),
        Category("ball", ("red", "blue", "green", "yellow", "orange", "purple", "pink"), _ball),
        Category("apple", ("red", "green", "yellow"), _apple),
        Category("banana", ("yellow", "green"), _banana),
        Category("vase", ("blue", "white", "teal", "purple", "pink", "red", "green"), _vase),
        Category("orange", ("orange",), _orange),
    )
}
