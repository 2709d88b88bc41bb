"""Colour names of masked pixels: the nearest colour term of a published survey in CIELAB, robust to shading.

**Vocabulary** (:data:`TERMS`): Berlin and Kay's 11 basic colour terms (black, white, gray, red, orange,
yellow, green, blue, purple, pink, brown) and teal, each with the modifiers "light" and "dark" where the
xkcd colour survey names them ("light blue", "dark green"); each term's colour is the survey's
(``data/xkcd_basic_colours.tsv``: source, licence and selection rule in its header). Teal is there
because the survey names it as plainly as a basic term and SynthRef paints objects teal: without it a
teal object would be blue or green, true of neither. Gray is spelled "gray" (SynthRef's ground truth
and the descriptions say so; the survey spells "grey"). Black, gray and white carry no modifier (below).
:func:`basic_term` gives a name's head term ("light blue" -> "blue"), which is what agrees or not with a
ground truth that has no modifier.

**Rule** of :class:`ColorNamer`:

1. **Pixels.** The mask is eroded by one pixel when enough of it survives (boundary pixels blend
   with the background). When at least ``chromatic_share`` (a quarter) of its pixels (sRGB in [0, 1])
   are chromatic (HSV saturation >= ``achromatic_saturation``, value >= ``black_value``), only those are
   kept: an object is named by its coloured body, not by a metal lid, a cap or page edges. Of the
   pixels kept, the brighter half by value V = max(R, G, B) is kept (shadowed pixels and dark blends
   out); the robust colour is their per-channel median.
2. **CIELAB** (D65) of the robust colour, read as sRGB (:mod:`trackref3d.language.cielab`).
3. **Shading.** A surface turned from the light, or in shadow, reflects a fraction k of the light that
   a lit one does: its linear-light RGB is the lit colour's times k. So each term stands for the curve
   of its colours at k from ``shade_min`` to 1 (``shade_steps`` factors, geometric), and the distance
   to a term is the smallest CIEDE2000 difference to a point of that curve; the nearest term wins.
   Shading lowers lightness and chroma together (above CIELAB's dark linear segment it scales
   (L + 16, a, b) by k^(1/3)), so a dim saturated blue lies on blue's curve and not near a gray, while
   "light blue" (paler than blue in any light) stays apart from blue. This is why the terms are compared
   along curves rather than by hue and chroma within a lightness band: chroma falls with the light too.
   ``shade_min`` = 0.3 of the light (about 0.58 in sRGB-encoded values) covers SynthRef's baked shading
   (0.62 .. 1 of the encoded colour) and the shaded side of an indoor object.
4. **Black, gray and white** have no hue: they are compared on the neutral axis (a* = b* = 0) at the
   survey's lightness (the survey's gray carries a tint, a* = -1.9, b* = +1.7, that is no part of the
   term). They differ in lightness alone, and the lightness a camera records is the surface's times
   the light and the exposure, neither known; only coarse steps survive that. The survey's "light
   grey" lies on white's shading curve (a white surface in 70% of the light is a light grey lit), and no
   surface reflects nothing, so black objects lie nearer "dark grey" (L* 23) than black (L* 0): with
   the two, SynthRef's white objects come out light gray and its black ones dark gray
   (``benchmarks/colour_bench.py``). The default vocabulary (:func:`default_terms`) leaves them out,
   and the three achromatic terms split the lightness axis where their shading curves end
   (white's at L* 62, gray's at L* 36; below about L* 19 black is nearest).

:class:`PaletteColorNamer` names by a fixed palette instead (:data:`BASIC_PALETTE`, the colours SynthRef
paints with) matched in HSV with shading-tolerant value bands: it knows SynthRef's colours and no
others, which makes it the baseline that ``benchmarks/colour_bench.py`` prints beside :class:`ColorNamer`.
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from importlib import resources

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.language.cielab import delta_e_2000, linear_to_lab, srgb_to_lab, srgb_to_linear

#: Berlin and Kay's 11 basic colour terms ("gray" spelled as SynthRef spells it).
BASIC_TERMS = ("black", "white", "gray", "red", "orange", "yellow", "green", "blue", "purple", "pink", "brown")
#: The head terms a colour name may have: the basic terms and teal.
TERMS = (*BASIC_TERMS, "teal")
MODIFIERS = ("light", "dark")
ACHROMATIC = ("black", "white", "gray")
SURVEY_FILE = "xkcd_basic_colours.tsv"

#: The colours SynthRef paints objects with (RGB in [0, 1], fully lit), named by basic colour words;
#: :class:`PaletteColorNamer`'s palette.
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


def basic_term(name: str) -> str:
    """The head term of a colour name: without its "light" / "dark" modifier, "grey" spelled "gray"
    (``"light blue"`` -> ``"blue"``, ``"Dark Grey"`` -> ``"gray"``, ``"teal"`` -> ``"teal"``)."""
    words = name.lower().split()
    if len(words) > 1 and words[0] in MODIFIERS:
        words = words[1:]
    head = " ".join(words)
    return "gray" if head == "grey" else head


@cache
def _survey() -> dict[str, tuple[float, float, float]]:
    text = resources.files("trackref3d.language").joinpath("data", SURVEY_FILE).read_text(encoding="utf-8")
    out: dict[str, tuple[float, float, float]] = {}
    for line in text.splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, hex_rgb = line.split("\t")
        words = ["gray" if w == "grey" else w for w in name.split()]
        r, g, b = (int(hex_rgb[i : i + 2], 16) / 255.0 for i in (1, 3, 5))
        out[" ".join(words)] = (r, g, b)
    return out


def survey_colours() -> dict[str, tuple[float, float, float]]:
    """Every colour term of the survey's file: name ("gray" spelling) -> sRGB in [0, 1]."""
    return dict(_survey())


def default_terms() -> dict[str, tuple[float, float, float]]:
    """:class:`ColorNamer`'s vocabulary: the survey's terms less light / dark black, gray and white."""
    return {n: c for n, c in _survey().items() if not (n.split()[0] in MODIFIERS and basic_term(n) in ACHROMATIC)}


@dataclass(frozen=True, kw_only=True)
class _PixelNamer:
    """The robust colour of pixels (step 1 of the module docstring); subclasses name it.

    Attributes:
        black_value: HSV value below which a pixel is not chromatic.
        achromatic_saturation: HSV saturation below which a pixel is not chromatic.
        chromatic_share: when at least this share of the pixels is chromatic, only those are used: an
            orange can with a metal lid is orange.
        min_pixels: fewer pixels than this name no colour (None).
    """

    black_value: float = 0.2
    achromatic_saturation: float = 0.2
    chromatic_share: float = 0.25
    min_pixels: int = 4

    def name(self, rgb: np.ndarray | tuple[float, float, float]) -> str:
        """The name of one colour (sRGB in [0, 1]); each namer has its rule."""
        raise NotImplementedError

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
            raise ValueError(f"{type(self).__name__}: image {image.shape} and mask {mask.shape} do not match")
        inner = erode(mask)
        use = inner if inner.sum() >= max(self.min_pixels, mask.sum() / 2) else mask
        return self.of_pixels(image[use])


def _check_colours(where: str, colours: Mapping[str, tuple[float, float, float]]) -> dict[str, tuple[float, float, float]]:
    out = dict(colours)
    if not out:
        raise ConfigError(where, "the palette is empty")
    for name, rgb in out.items():
        if len(rgb) != 3 or not all(0.0 <= float(c) <= 1.0 for c in rgb):
            raise ConfigError(where, f"palette colour {name!r} must be 3 numbers in [0, 1], got {rgb}")
    return out


@dataclass(frozen=True, kw_only=True)
class ColorNamer(_PixelNamer):
    """Names the colour of pixels by the nearest survey term in CIELAB (see the module docstring).

    Attributes:
        palette: colour name -> sRGB in [0, 1] of a fully lit surface (default :func:`default_terms`).
        shade_min: darkest shading expected on a visible surface, a fraction of the light (0 < shade_min <= 1).
        shade_steps: shading factors each term is compared at, geometric from ``shade_min`` to 1.
    """

    palette: Mapping[str, tuple[float, float, float]] | None = None
    shade_min: float = 0.3
    shade_steps: int = 16
    _names: tuple[str, ...] = field(init=False, repr=False, compare=False)
    _curves: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        palette = _check_colours("colour namer", default_terms() if self.palette is None else self.palette)
        if not 0.0 < self.shade_min <= 1.0:
            raise ConfigError("colour namer", f"shade_min must be in (0, 1], got {self.shade_min}")
        if isinstance(self.shade_steps, bool) or not isinstance(self.shade_steps, int) or self.shade_steps < 1:
            raise ConfigError("colour namer", f"shade_steps must be a whole number >= 1, got {self.shade_steps!r}")
        names = tuple(sorted(palette))
        shades = np.geomspace(self.shade_min, 1.0, self.shade_steps) if self.shade_min < 1.0 else np.ones(1)
        linear = srgb_to_linear(np.array([palette[n] for n in names]))
        object.__setattr__(self, "palette", palette)
        object.__setattr__(self, "_names", names)
        curves = linear_to_lab(linear[:, None, :] * shades[None, :, None])  # (terms, shades, 3)
        curves[[basic_term(n) in ACHROMATIC for n in names], :, 1:] = 0.0  # black, gray, white have no hue
        object.__setattr__(self, "_curves", curves)

    def _distances(self, rgb: np.ndarray | tuple[float, float, float]) -> np.ndarray:
        lab = srgb_to_lab(np.asarray(rgb, np.float64).reshape(3))
        return delta_e_2000(lab[None, None, :], self._curves).min(axis=1)

    def distances(self, rgb: np.ndarray | tuple[float, float, float]) -> dict[str, float]:
        """CIEDE2000 distance of one colour (sRGB in [0, 1]) to each term's shading curve."""
        return dict(zip(self._names, self._distances(rgb).tolist(), strict=True))

    def name(self, rgb: np.ndarray | tuple[float, float, float]) -> str:
        """The term nearest one colour (sRGB in [0, 1]), e.g. ``"blue"`` or ``"light blue"``."""
        return self._names[int(np.argmin(self._distances(rgb)))]


@dataclass(frozen=True, kw_only=True)
class PaletteColorNamer(_PixelNamer):
    """Names the colour of pixels by the nearest entry of a fixed palette in HSV.

    Shading multiplies a surface's encoded colour by a factor, which leaves hue and saturation unchanged
    and scales the value, so after the robust colour (its HSV: hue h in degrees, saturation s, value v):
    v < ``black_value`` is black whatever the hue; s < ``achromatic_saturation`` picks the achromatic
    palette entry (s < 0.15) whose *value band* ``[shade_min * v_p, v_p]`` is nearest in log-value (a
    surface in shade may be up to ``1 / shade_min`` darker than its colour, never brighter); otherwise
    the smallest ``(dh / hue_scale)^2 + (ds / saturation_scale)^2 + (dv / value_scale)^2`` among the
    chromatic entries, with dh the circular hue difference, ds the saturation difference and dv the
    log-value distance to the band (this separates brown from orange and pink from red).

    Attributes:
        palette: colour name -> RGB in [0, 1] of a fully lit surface (default :data:`BASIC_PALETTE`).
        shade_min: darkest shading factor of the encoded value (0 < shade_min <= 1).
        hue_scale, saturation_scale, value_scale: units of the chromatic distance's terms.
    """

    palette: Mapping[str, tuple[float, float, float]] | None = None
    shade_min: float = 0.6
    hue_scale: float = 30.0
    saturation_scale: float = 0.25
    value_scale: float = 0.35
    _hsv: dict[str, tuple[float, float, float]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        palette = _check_colours("palette colour namer", BASIC_PALETTE if self.palette is None else self.palette)
        if not 0.0 < self.shade_min <= 1.0:
            raise ConfigError("palette colour namer", f"shade_min must be in (0, 1], got {self.shade_min}")
        for name in ("hue_scale", "saturation_scale", "value_scale"):
            if not getattr(self, name) > 0:
                raise ConfigError("palette colour namer", f"{name} must be > 0")
        object.__setattr__(self, "palette", palette)
        object.__setattr__(self, "_hsv", {n: _hsv(np.asarray(c, np.float64)) for n, c in palette.items()})

    def _value_distance(self, v: float, vp: float) -> float:
        lo, hi = max(self.shade_min * vp, 1e-3), max(vp, 1e-3)
        v = max(v, 1e-3)
        return max(0.0, math.log(lo / v), math.log(v / hi))

    def name(self, rgb: np.ndarray | tuple[float, float, float]) -> str:
        """The palette name of one colour (RGB in [0, 1])."""
        h, s, v = _hsv(np.asarray(rgb, np.float64))
        table = self._hsv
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


def color_name(image: np.ndarray, mask: np.ndarray, namer: _PixelNamer | None = None) -> str | None:
    """The colour name of ``image`` under ``mask`` (default :class:`ColorNamer`)."""
    return (namer or ColorNamer()).of_mask(image, mask)
