"""Colour names of masked pixels: the nearest basic colour term, robust to shading.

The palette is :data:`BASIC_PALETTE` (12 names: red, orange, yellow, green, blue, purple, pink,
white, black, gray, brown, teal; SynthRef paints its objects with these colours) unless another is given. Shading multiplies a
surface's colour by a factor (SynthRef bakes ``0.62 .. 1``), which leaves hue and saturation
unchanged and scales the value, so:

1. **Pixels.** The mask is eroded by one pixel when enough of it survives (boundary pixels blend
   with the background). When at least ``chromatic_share`` (a quarter) of its pixels (RGB in [0, 1])
   are chromatic (saturation >= ``achromatic_saturation``, value >= ``black_value``), only those are
   kept: an object is named by its coloured body, not by a metal lid, a cap or page edges. Of the
   pixels kept, the brighter half by value V = max(R, G, B) is kept (shadowed pixels and dark blends
   out); the robust colour is their per-channel median.
2. **HSV** of the robust colour: hue h (degrees), saturation s, value v.
3. **Black, white, gray** are handled apart: v < ``black_value`` is black whatever the hue;
   s < ``achromatic_saturation`` picks the achromatic palette entry (s < 0.15) whose *value band*
   ``[shade_min * v_p, v_p]`` is nearest in log-value (a surface in shade may be up to
   ``1 / shade_min`` darker than its colour, never brighter).
4. **Chromatic** colours (the rest of the palette): the smallest
   ``(dh / hue_scale)^2 + (ds / saturation_scale)^2 + (dv / value_scale)^2``, with dh the circular hue
   difference in degrees, ds the saturation difference and dv the log-value distance to the band
   (this separates brown from orange and pink from red).

Measured on SynthRef objects against their ground-truth colour: see ``benchmarks/consensus_bench.py``.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from trackref3d.errors import ConfigError

#: Named colours (RGB in [0, 1], the colour of a fully lit surface); the names are basic colour words.
BASIC_PALETTE: dict[str, tuple[float, float, float]] = {
    "red": (0.80, 0.12, 0.12),
    "orange": (0.95, 0.50, 0.08),
    "yellow": (0.95, 0.82, 0.15),
    "green": (0.20, 0.60, 0.22),
    "blue": (0.15, 0.33, 0.80),
    "purple": (0.50, 0.22, 0.65),
    "pink": (0.95, 0.55, 0.72),
    "white": (0.93, 0.93, 0.91),
    "black": (0.10, 0.10, 0.11),
    "gray": (0.52, 0.52, 0.54),
    "brown": (0.45, 0.27, 0.13),
    "teal": (0.08, 0.55, 0.55),
}


@dataclass(frozen=True)
class ColorNamer:
    """Names the colour of pixels (see the module docstring for the rule and its parameters).

    Attributes:
        palette: colour name -> RGB in [0, 1] (the colour of a fully lit surface).
        shade_min: darkest shading factor expected on a visible surface (0 < shade_min <= 1).
        black_value: value below which a colour is black.
        achromatic_saturation: saturation below which a colour is white, gray or black.
        hue_scale, saturation_scale, value_scale: units of the chromatic distance's terms.
        chromatic_share: when at least this share of the pixels is chromatic (saturation and value above
            the thresholds), only those are used: an orange can with a metal lid is orange.
        min_pixels: fewer pixels than this name no colour (None).
    """

    palette: Mapping[str, tuple[float, float, float]] | None = None
    shade_min: float = 0.6
    black_value: float = 0.2
    achromatic_saturation: float = 0.2
    hue_scale: float = 30.0
    saturation_scale: float = 0.25
    value_scale: float = 0.35
    chromatic_share: float = 0.25
    min_pixels: int = 4

    def __post_init__(self) -> None:
        palette = dict(BASIC_PALETTE if self.palette is None else self.palette)
        if not palette:
            raise ConfigError("colour namer", "the palette is empty")
        for name, rgb in palette.items():
            if len(rgb) != 3 or not all(0.0 <= float(c) <= 1.0 for c in rgb):
                raise ConfigError("colour namer", f"palette colour {name!r} must be 3 numbers in [0, 1], got {rgb}")
        if not 0.0 < self.shade_min <= 1.0:
            raise ConfigError("colour namer", f"shade_min must be in (0, 1], got {self.shade_min}")
        for name in ("hue_scale", "saturation_scale", "value_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError("colour namer", f"{name} must be > 0")
        object.__setattr__(self, "palette", palette)
        hsv = {n: _hsv(np.asarray(c, np.float64)) for n, c in palette.items()}
        object.__setattr__(self, "_hsv", hsv)

    def _value_distance(self, v: float, vp: float) -> float:
        lo, hi = max(self.shade_min * vp, 1e-3), max(vp, 1e-3)
        v = max(v, 1e-3)
        return max(0.0, math.log(lo / v), math.log(v / hi))

    def name(self, rgb: np.ndarray | tuple[float, float, float]) -> str:
        """The palette name of one colour (RGB in [0, 1])."""
        h, s, v = _hsv(np.asarray(rgb, np.float64))
        table: dict[str, tuple[float, float, float]] = self._hsv  # type: ignore[attr-defined]
        achromatic = {n for n, (_, sp, _) in table.items() if sp < 0.15}
        if v < self.black_value and "black" in table:
            return "black"
        if s < self.achromatic_saturation and achromatic:
            return min(sorted(achromatic), key=lambda n: self._value_distance(v, table[n][2]))
        pool = sorted(set(table) - achromatic) or sorted(table)

        def distance(n: str) -> float:
            hp, sp, vp = table[n]
            dh = abs(h - hp) % 360.0
            dh = min(dh, 360.0 - dh)
            return (
                (dh / self.hue_scale) ** 2
                + ((s - sp) / self.saturation_scale) ** 2
                + (self._value_distance(v, vp) / self.value_scale) ** 2
            )

        return min(pool, key=distance)

    def robust_color(self, pixels: np.ndarray) -> np.ndarray | None:
        """float64 (3,) robust colour of ``pixels`` (N, 3) (uint8, or floats in [0, 1]); None if too few."""
        px = np.asarray(pixels)
        px = px.astype(np.float64) / 255.0 if px.dtype == np.uint8 else px.astype(np.float64)
        px = px.reshape(-1, 3)
        if px.shape[0] < max(1, self.min_pixels):
            return None
        value = px.max(axis=1)
        saturation = (value - px.min(axis=1)) / np.maximum(value, 1e-6)
        chromatic = (saturation >= self.achromatic_saturation) & (value >= self.black_value)
        if chromatic.mean() >= self.chromatic_share:  # a coloured body with a metal lid, a cap, page edges
            px, value = px[chromatic], value[chromatic]
        bright = px[value >= np.median(value)]
        return np.median(bright, axis=0)

    def of_pixels(self, pixels: np.ndarray) -> str | None:
        """The colour name of ``pixels`` (N, 3); None when fewer than ``min_pixels``."""
        c = self.robust_color(pixels)
        return None if c is None else self.name(c)

    def of_mask(self, image: np.ndarray, mask: np.ndarray) -> str | None:
        """The colour name of ``image`` (H, W, 3) under ``mask`` (H, W) bool, eroded by one pixel when at
        least ``min_pixels`` and half the mask survive; None for a mask under ``min_pixels``."""
        mask = np.asarray(mask, dtype=bool)
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[:2] != mask.shape:
            raise ValueError(f"ColorNamer: image {image.shape} and mask {mask.shape} do not match")
        inner = erode(mask)
        use = inner if inner.sum() >= max(self.min_pixels, mask.sum() / 2) else mask
        return self.of_pixels(image[use])


def erode(mask: np.ndarray) -> np.ndarray:
    """The mask eroded by one pixel (4-neighbourhood; pixels on the image border are kept if set)."""
    m = np.asarray(mask, dtype=bool)
    out = m.copy()
    out[1:, :] &= m[:-1, :]
    out[:-1, :] &= m[1:, :]
    out[:, 1:] &= m[:, :-1]
    out[:, :-1] &= m[:, 1:]
    return out


def _hsv(rgb: np.ndarray) -> tuple[float, float, float]:
    r, g, b = (float(np.clip(c, 0.0, 1.0)) for c in rgb)
    h, s, v = colorsys.rgb_to_hsv(r, g, b)
    return (h * 360.0, s, v)


def color_name(image: np.ndarray, mask: np.ndarray, namer: ColorNamer | None = None) -> str | None:
    """The palette colour name of ``image`` under ``mask`` with the default :class:`ColorNamer`."""
    return (namer or ColorNamer()).of_mask(image, mask)
