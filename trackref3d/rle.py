"""COCO-compatible run-length encoding of binary masks, written without pycocotools.

A mask of ``height x width`` pixels is flattened in **column-major** (Fortran) order, as in
COCO, and stored as the lengths of alternating runs starting with a run of zeros (which may
be empty). ``counts`` of a 3x2 mask ``[[0, 1], [1, 1], [0, 0]]`` (column-major: 0 1 0 1 1 0)
are ``[1, 1, 1, 2, 1]``.

COCO JSON stores counts either as a list of ints (uncompressed RLE, ``iscrowd`` style) or
as the compressed string of ``pycocotools`` (``rleToString``: each count, minus the count
two places before it from the third on, written in 5-bit groups with a continuation bit,
offset by 48 into printable ASCII). Both are read and written here.

Polygons (COCO ``segmentation: [[x0, y0, x1, y1, ...], ...]``, pixel coordinates where pixel
``(u, v)`` covers ``[u, u+1) x [v, v+1)``) are rasterised by sampling pixel centres
``(u + 0.5, v + 0.5)`` with the even-odd rule; the polygons of one object are united.
An axis-aligned box polygon ``x, y, x+w, y+h`` therefore covers exactly ``w * h`` pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from trackref3d.errors import FormatError


@dataclass(frozen=True, eq=False)
class RLE:
    """A run-length encoded binary mask.

    Attributes:
        height, width: mask size in pixels.
        counts: uint32 run lengths (column-major, starting with zeros); they sum to ``height * width``.
    """

    height: int
    width: int
    counts: np.ndarray

    def __post_init__(self) -> None:
        counts = np.asarray(self.counts)
        if counts.ndim != 1:
            raise ValueError(f"RLE counts must be 1-D, got shape {counts.shape}")
        if counts.size and (not np.issubdtype(counts.dtype, np.integer) or counts.min() < 0):
            raise ValueError("RLE counts must be non-negative integers")
        if int(self.height) < 0 or int(self.width) < 0:
            raise ValueError(f"RLE size must be non-negative, got {self.height}x{self.width}")
        total = int(counts.sum(dtype=np.int64))
        if total != int(self.height) * int(self.width):
            raise ValueError(
                f"RLE counts sum to {total}, but the mask is {self.height}x{self.width} = {self.height * self.width} pixels"
            )
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "counts", counts.astype(np.uint32, copy=False))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RLE):
            return NotImplemented
        return (self.height, self.width) == (other.height, other.width) and np.array_equal(
            _canonical(self.counts), _canonical(other.counts)
        )

    def __hash__(self) -> int:
        return hash((self.height, self.width, _canonical(self.counts).tobytes()))

    @property
    def size(self) -> tuple[int, int]:
        """``(height, width)``, as COCO's ``size``."""
        return (self.height, self.width)

    def area(self) -> int:
        """Foreground pixels (the sum of the odd-indexed runs)."""
        return int(self.counts[1::2].sum(dtype=np.int64))

    def bbox(self) -> tuple[int, int, int, int]:
        """Tight box ``(x, y, w, h)`` in pixels, COCO convention; ``(0, 0, 0, 0)`` if empty."""
        return _bbox(self)

    def decode(self) -> np.ndarray:
        """The ``(height, width)`` bool mask."""
        return decode(self)

    def to_coco(self, compressed: bool = True) -> dict:
        """``{"size": [h, w], "counts": str | list[int]}`` as in COCO JSON."""
        counts = compress_counts(self.counts) if compressed else [int(c) for c in self.counts]
        return {"size": [self.height, self.width], "counts": counts}


def _canonical(counts: np.ndarray) -> np.ndarray:
    """Drop empty runs after the first one and merge their neighbours (equal masks, equal counts)."""
    c = np.asarray(counts, dtype=np.int64)
    if c.size <= 1:
        return c
    if not (c[1:] == 0).any():
        return c
    return encode_flat(np.repeat(np.arange(c.size) % 2 == 1, c)).astype(np.int64)


def encode_flat(flat: np.ndarray) -> np.ndarray:
    """Run lengths of a 1-D bool array, starting with the (possibly empty) run of zeros."""
    flat = np.asarray(flat, dtype=bool)
    n = flat.size
    if n == 0:
        return np.zeros(0, dtype=np.uint32)
    change = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    bounds = np.concatenate(([0], change, [n]))
    runs = np.diff(bounds)
    if flat[0]:
        runs = np.concatenate(([0], runs))
    return runs.astype(np.uint32)


def encode(mask: np.ndarray) -> RLE:
    """Encode a ``(height, width)`` mask (bool, or numbers where non-zero is foreground)."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"a mask must be 2-D (height, width), got shape {mask.shape}")
    return RLE(mask.shape[0], mask.shape[1], encode_flat(mask.astype(bool).ravel(order="F")))


def decode(rle: RLE) -> np.ndarray:
    """The ``(height, width)`` bool mask of ``rle``."""
    values = np.arange(rle.counts.size) % 2 == 1
    flat = np.repeat(values, rle.counts.astype(np.int64))
    return flat.reshape((rle.width, rle.height)).T.copy()


def _bbox(rle: RLE) -> tuple[int, int, int, int]:
    if rle.area() == 0:
        return (0, 0, 0, 0)
    c = rle.counts.astype(np.int64)
    ends = np.cumsum(c)
    first, last = (ends - c)[1::2], ends[1::2] - 1  # flat column-major index of each foreground run
    keep = last >= first
    first, last = first[keep], last[keep]
    h = rle.height
    x0, x1 = int((first // h).min()), int((last // h).max())
    if ((last // h) > (first // h)).any():
        # A run crossing into the next column covers row h-1 of one column and row 0 of the next.
        y0, y1 = 0, h - 1
    else:
        y0, y1 = int((first % h).min()), int((last % h).max())
    return (x0, y0, x1 - x0 + 1, y1 - y0 + 1)


# --------------------------------------------------------------------------- COCO strings


def compress_counts(counts: Sequence[int] | np.ndarray) -> str:
    """pycocotools' ``rleToString``: the compressed ASCII form of run lengths."""
    c = [int(v) for v in counts]
    out = []
    for i, value in enumerate(c):
        x = value - c[i - 2] if i > 2 else value
        more = True
        while more:
            ch = x & 0x1F
            x >>= 5
            more = (x != -1) if (ch & 0x10) else (x != 0)
            if more:
                ch |= 0x20
            out.append(chr(ch + 48))
    return "".join(out)


def decompress_counts(text: str, where: str = "RLE counts") -> np.ndarray:
    """pycocotools' ``rleFrString``: run lengths from the compressed ASCII form."""
    counts: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise FormatError(where, "compressed RLE string ends in the middle of a count")
            ch = ord(text[p]) - 48
            if not 0 <= ch < 64:
                raise FormatError(where, f"compressed RLE string has an invalid character {text[p]!r} at {p}")
            x |= (ch & 0x1F) << (5 * k)
            more = bool(ch & 0x20)
            p += 1
            k += 1
            if not more and (ch & 0x10):
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    arr = np.asarray(counts, dtype=np.int64)
    if arr.size and arr.min() < 0:
        raise FormatError(where, "compressed RLE string decodes to a negative run length")
    return arr


def from_coco(obj: object, where: str = "segmentation") -> RLE:
    """An RLE from COCO's ``{"size": [h, w], "counts": list | str}``; FormatError if malformed."""
    if not isinstance(obj, dict) or "size" not in obj or "counts" not in obj:
        raise FormatError(where, "an RLE segmentation needs 'size' [height, width] and 'counts'")
    size = obj["size"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v >= 0 for v in size)):
        raise FormatError(where, f"RLE 'size' must be [height, width] non-negative ints, got {size!r}")
    counts = obj["counts"]
    if isinstance(counts, bytes):
        counts = counts.decode("ascii", errors="replace")
    if isinstance(counts, str):
        arr = decompress_counts(counts, where)
    elif isinstance(counts, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in counts):
        arr = np.asarray(counts, dtype=np.int64)
        if arr.size and arr.min() < 0:
            raise FormatError(where, "RLE counts must be non-negative")
    else:
        raise FormatError(where, "RLE 'counts' must be a list of ints or a compressed string")
    try:
        return RLE(size[0], size[1], arr)
    except ValueError as exc:
        raise FormatError(where, str(exc)) from exc


# --------------------------------------------------------------------------- polygons


def polygons_to_mask(polygons: Sequence[Sequence[float]], height: int, width: int) -> np.ndarray:
    """Rasterise COCO polygons ``[[x0, y0, x1, y1, ...], ...]`` into a ``(height, width)`` bool mask.

    A pixel is inside when its centre ``(u + 0.5, v + 0.5)`` is inside a polygon (even-odd
    rule per polygon, union over polygons). Vectorised over rows and edges.
    """
    mask = np.zeros((height, width), dtype=bool)
    for poly in polygons:
        pts = np.asarray(poly, dtype=np.float64)
        if pts.ndim != 1 or pts.size < 6 or pts.size % 2:
            raise ValueError(f"a polygon needs at least 3 (x, y) points as a flat list, got {pts.size} numbers")
        if not np.isfinite(pts).all():
            raise ValueError("a polygon has non-finite coordinates")
        mask |= _fill_polygon(pts.reshape(-1, 2), height, width)
    return mask


def _fill_polygon(xy: np.ndarray, height: int, width: int) -> np.ndarray:
    x0, y0 = xy[:, 0], xy[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    cy = np.arange(height, dtype=np.float64) + 0.5  # row centres
    # Edge e crosses row centre y when min(y0, y1) <= y < max(y0, y1) (half-open: vertices count once).
    lo, hi = np.minimum(y0, y1), np.maximum(y0, y1)
    crosses = (cy[:, None] >= lo[None, :]) & (cy[:, None] < hi[None, :])  # (H, E)
    dy = np.where(y1 != y0, y1 - y0, 1.0)
    xs = x0[None, :] + (cy[:, None] - y0[None, :]) * ((x1 - x0) / dy)[None, :]  # (H, E)
    xs = np.where(crosses, xs, np.inf)
    xs.sort(axis=1)
    n_cross = crosses.sum(axis=1)
    # Pairs (xs[2k], xs[2k+1]) bound the inside spans; pixel u is inside when xa <= u + 0.5 < xb.
    diff = np.zeros((height, width + 1), dtype=np.int32)
    max_pairs = int(n_cross.max(initial=0)) // 2
    rows = np.arange(height)
    for k in range(max_pairs):
        valid = n_cross >= 2 * k + 2
        if not valid.any():
            break
        xa, xb = xs[valid, 2 * k], xs[valid, 2 * k + 1]
        start = np.clip(np.ceil(xa - 0.5), 0, width).astype(np.int64)
        stop = np.clip(np.ceil(xb - 0.5), 0, width).astype(np.int64)
        r = rows[valid]
        np.add.at(diff, (r, start), 1)
        np.add.at(diff, (r, stop), -1)
    return np.cumsum(diff[:, :width], axis=1) > 0
