"""Per-pixel contribution lists of a frozen-geometry view, and renders from them.

Geometry is frozen, so compositing a view is a fixed linear map: pixel p's value is
``sum_g w_pg x_g`` with ``w_pg = alpha_pg * T_pg``. :class:`Contributions` keeps that map as a
CSR matrix (row offsets per pixel, Gaussian ids, weights, in compositing order), so any
per-Gaussian quantity renders with one sparse matrix product (:func:`render_cached`),
exactly differentiable w.r.t. the quantity, on the whole image or on sampled pixels.

Lists are complete by default (ended by the compositing rule itself, T <= 1e-4). A cap
``k`` keeps each pixel's ``k`` largest weights (in compositing order) and records the
weight it dropped; ``residual = transmittance + dropped`` is the weight of the pixel that
the kept list does not account for.
"""

from __future__ import annotations

import io
import json
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from ..errors import FormatError
from .composite import Entries
from .csr import offsets_from_counts, rows_of

FORMAT_VERSION = 1


def _csr(offsets: Tensor, cols: Tensor, vals: Tensor, shape: tuple[int, int]) -> Tensor:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta": the ops used here are stable
        return torch.sparse_csr_tensor(offsets, cols, vals, size=shape, check_invariants=False)


class _SparseGather(torch.autograd.Function):
    """``A @ values`` for a constant CSR matrix ``A``; backward ``A^T @ grad``."""

    @staticmethod
    def forward(ctx, values: Tensor, matrix: Tensor, transpose_fn):
        ctx.transpose_fn = transpose_fn
        return matrix @ values

    @staticmethod
    def backward(ctx, grad: Tensor):
        return ctx.transpose_fn(grad.dtype) @ grad.contiguous(), None, None


def weighted_sum(offsets: Tensor, ids: Tensor, weights: Tensor, values: Tensor, num_gaussians: int, transpose=None) -> Tensor:
    """(R, C) ``out[r] = sum_{e in row r} weights[e] * values[ids[e]]`` for (N, C) ``values``.

    Differentiable w.r.t. ``values`` and, when they require grad, ``weights``. ``transpose``
    is an optional cached ``dtype -> (N, R) CSR`` for the backward pass.
    """
    rows = len(offsets) - 1
    if weights.requires_grad and torch.is_grad_enabled():
        out = torch.zeros(rows, values.shape[1], dtype=values.dtype, device=values.device)
        return out.index_add(0, rows_of(offsets), weights[:, None].to(values.dtype) * values[ids])
    w = weights.to(values.dtype)
    matrix = _csr(offsets, ids, w, (rows, num_gaussians))
    if not (values.requires_grad and torch.is_grad_enabled()):
        return matrix @ values
    if transpose is None:

        def transpose(dtype):
            return _transpose_csr(offsets, ids, w.to(dtype), num_gaussians)

    return _SparseGather.apply(values, matrix, transpose)


def _transpose_csr(offsets: Tensor, ids: Tensor, weights: Tensor, num_gaussians: int) -> Tensor:
    order = torch.argsort(ids, stable=True)
    t_offsets = offsets_from_counts(torch.bincount(ids, minlength=num_gaussians))
    return _csr(t_offsets, rows_of(offsets)[order], weights[order], (num_gaussians, len(offsets) - 1))


def _take_rows(offsets: Tensor, pixels: Tensor) -> tuple[Tensor, Tensor]:
    """CSR offsets of the selected rows and the entry indices that make them up."""
    starts, counts = offsets[pixels], offsets[pixels + 1] - offsets[pixels]
    sub = offsets_from_counts(counts)
    row = rows_of(sub)
    return sub, starts[row] + torch.arange(len(row), device=offsets.device) - sub[row]


@dataclass(frozen=True, eq=False)
class Contributions:
    """Who contributes to every pixel of one view, and how much (CSR, compositing order).

    Attributes:
        width, height: image size in pixels; pixel ``p = y * width + x``.
        num_gaussians: N, the size of the per-Gaussian tensors this view renders.
        offsets: (P + 1,) int64 row offsets, ``P = width * height``.
        ids: (E,) int64 Gaussian ids, front to back within each row.
        weights: (E,) float32 blend weights ``alpha * T``.
        transmittance: (P,) float32 transmittance after the complete list: the background's weight.
        dropped: (P,) float32 weight removed by the cap ``k`` (zeros for complete lists).
        k: the cap per pixel, or None for complete lists.
    """

    width: int
    height: int
    num_gaussians: int
    offsets: Tensor
    ids: Tensor
    weights: Tensor
    transmittance: Tensor
    dropped: Tensor
    k: int | None = None
    _transposes: dict = field(default_factory=dict, repr=False, compare=False)

    # ---- construction
    @classmethod
    def from_entries(cls, entries: Entries, num_gaussians: int, k: int | None = None) -> Contributions:
        """Complete lists, or with ``k`` each pixel's ``k`` largest weights kept in compositing order."""
        offsets, ids, weights = entries.offsets, entries.ids, entries.weights.detach().float()
        dropped = torch.zeros(entries.width * entries.height, dtype=torch.float32, device=offsets.device)
        if k is not None:
            if k < 1:
                raise ValueError(f"k must be a positive number of contributors per pixel or None, got {k}")
            rows = entries.rows
            # Within each row, rank entries by weight (largest first); keep ranks < k.
            by_weight = torch.argsort(weights, descending=True, stable=True)
            by_row = by_weight[torch.argsort(rows[by_weight], stable=True)]
            rank = torch.arange(len(by_row), device=offsets.device) - offsets[rows[by_row]]
            keep = torch.zeros(len(ids), dtype=torch.bool, device=offsets.device)
            keep[by_row[rank < k]] = True
            dropped = dropped.index_add(0, rows[~keep], weights[~keep])
            offsets = offsets_from_counts(torch.bincount(rows[keep], minlength=len(offsets) - 1))
            ids, weights = ids[keep], weights[keep]
        return cls(
            entries.width,
            entries.height,
            int(num_gaussians),
            offsets,
            ids,
            weights,
            entries.transmittance.detach().float(),
            dropped,
            k,
        )

    # ---- derived
    @property
    def num_pixels(self) -> int:
        return self.width * self.height

    @property
    def num_entries(self) -> int:
        return len(self.ids)

    @property
    def counts(self) -> Tensor:
        """(P,) int64 contributors kept per pixel."""
        return self.offsets[1:] - self.offsets[:-1]

    @property
    def residual(self) -> Tensor:
        """(P,) weight not covered by the kept lists: background transmittance plus dropped weight."""
        return self.transmittance + self.dropped

    @property
    def device(self) -> torch.device:
        return self.offsets.device

    def to(self, device) -> Contributions:
        offsets, ids, weights, transmittance, dropped = (
            t.to(device) for t in (self.offsets, self.ids, self.weights, self.transmittance, self.dropped)
        )
        return Contributions(self.width, self.height, self.num_gaussians, offsets, ids, weights, transmittance, dropped, self.k)

    def transpose(self, dtype: torch.dtype) -> Tensor:
        """(N, P) CSR transpose, built once per dtype (the backward pass of :func:`render_cached`)."""
        if dtype not in self._transposes:
            self._transposes[dtype] = _transpose_csr(self.offsets, self.ids, self.weights.to(dtype), self.num_gaussians)
        return self._transposes[dtype]

    def backproject(self, pixel_values: Tensor) -> Tensor:
        """(N,) / (N, C) ``sum_p w_pg v_p``: how much of each Gaussian lands on weighted pixels.

        ``pixel_values`` is (H, W), (H, W, C), (P,) or (P, C) (e.g. a mask as floats); the
        transpose of :func:`render_cached`. With a mask it gives the mask's Gaussian support,
        with ones each Gaussian's total weight in the view.
        """
        if tuple(pixel_values.shape[:2]) == (self.height, self.width):
            channels = tuple(pixel_values.shape[2:])
        elif pixel_values.shape[0] == self.num_pixels:
            channels = tuple(pixel_values.shape[1:])
        else:
            raise ValueError(
                f"pixel_values has shape {tuple(pixel_values.shape)}; expected ({self.height}, {self.width}, ...) or ({self.num_pixels}, ...)"
            )
        flat = pixel_values.reshape(self.num_pixels, -1).to(self.device)
        if not flat.is_floating_point():
            flat = flat.float()
        # One weighted bincount per channel over the entries of the channel's non-zero pixels only:
        # a mask covers a few per cent of a view, so its sums read a few per cent of the entries, and
        # no transpose of the lists (a sort of every entry) is built.
        out = torch.zeros(self.num_gaussians, flat.shape[1], dtype=flat.dtype, device=flat.device)
        rows = None
        for c in range(flat.shape[1]):
            column = flat[:, c]
            pixels = torch.nonzero(column).squeeze(1)
            if len(pixels) == self.num_pixels:
                rows = rows_of(self.offsets) if rows is None else rows
                ids, values = self.ids, self.weights.to(flat.dtype) * column[rows]
            else:
                sub, entries = _take_rows(self.offsets, pixels)
                ids, values = self.ids[entries], self.weights[entries].to(flat.dtype) * column[pixels[rows_of(sub)]]
            out[:, c] = torch.bincount(ids, weights=values, minlength=self.num_gaussians)
        return out.reshape((self.num_gaussians,) + channels)

    def render(self, values: Tensor, *, pixels: Tensor | None = None, background: Tensor | float | None = None) -> Tensor:
        """Shorthand for :func:`render_cached`."""
        return render_cached(self, values, pixels=pixels, background=background)

    # ---- serialisation
    def to_bytes(self) -> bytes:
        """A self-describing ``.npz`` (ids as int32, weights float32): what the cache stores."""
        meta = {
            "format": "trackref3d.contributions",
            "version": FORMAT_VERSION,
            "width": self.width,
            "height": self.height,
            "num_gaussians": self.num_gaussians,
            "k": self.k,
        }
        id_dtype = np.int32 if self.num_gaussians < 2**31 else np.int64
        buf = io.BytesIO()
        np.savez(
            buf,
            meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
            counts=self.counts.cpu().numpy().astype(np.int32),
            ids=self.ids.cpu().numpy().astype(id_dtype),
            weights=self.weights.cpu().numpy().astype(np.float32),
            transmittance=self.transmittance.cpu().numpy().astype(np.float32),
            dropped=self.dropped.cpu().numpy().astype(np.float32),
        )
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes, where: str = "contributions") -> Contributions:
        """Inverse of :meth:`to_bytes`; a malformed file raises :class:`FormatError` naming ``where``."""
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {name: z[name] for name in ("meta", "counts", "ids", "weights", "transmittance", "dropped")}
            meta = json.loads(arrays.pop("meta").tobytes().decode())
        except KeyError as exc:
            raise FormatError(where, f"not a contributions file: missing array {exc}") from None
        except Exception as exc:  # zipfile / numpy / json errors all mean the same thing here
            raise FormatError(where, f"not a contributions file ({type(exc).__name__}: {exc})") from None
        if meta.get("format") != "trackref3d.contributions" or meta.get("version") != FORMAT_VERSION:
            raise FormatError(where, f"unsupported contributions format {meta.get('format')!r} version {meta.get('version')!r}")
        w, h, n = int(meta["width"]), int(meta["height"]), int(meta["num_gaussians"])
        counts, ids = arrays["counts"].astype(np.int64), arrays["ids"].astype(np.int64)
        problems = []
        if counts.shape != (w * h,) or arrays["transmittance"].shape != (w * h,) or arrays["dropped"].shape != (w * h,):
            problems.append(f"per-pixel arrays do not have {w}x{h} = {w * h} entries")
        elif counts.min(initial=0) < 0 or counts.sum() != len(ids) or len(ids) != len(arrays["weights"]):
            problems.append(f"row counts sum to {counts.sum()} but there are {len(ids)} ids and {len(arrays['weights'])} weights")
        elif len(ids) and (ids.min() < 0 or ids.max() >= n):
            problems.append(f"Gaussian ids outside [0, {n})")
        if problems:
            raise FormatError(where, "corrupt contributions: " + "; ".join(problems))
        t = torch.from_numpy
        return cls(
            w,
            h,
            n,
            offsets_from_counts(t(counts)),
            t(ids),
            t(arrays["weights"].astype(np.float32)),
            t(arrays["transmittance"].astype(np.float32)),
            t(arrays["dropped"].astype(np.float32)),
            meta["k"],
        )

    def save(self, uri: str) -> None:
        from .. import storage

        storage.write_bytes(uri, self.to_bytes())

    @classmethod
    def load(cls, uri: str) -> Contributions:
        from .. import storage

        return cls.from_bytes(storage.read_bytes(uri), where=uri)


def render_cached(
    contributions: Contributions,
    values: Tensor,
    *,
    pixels: Tensor | None = None,
    background: Tensor | float | None = None,
) -> Tensor:
    """Render any per-Gaussian tensor through cached contribution lists.

    Args:
        contributions: the view's lists.
        values: (N,) or (N, C) per-Gaussian values, on the contributions' device.
        pixels: optional (S,) int64 flat pixel indices ``y * width + x`` to render only those.
        background: optional (C,) or scalar value blended with the background transmittance.

    Returns:
        (H, W) / (H, W, C) for the whole image, or (S,) / (S, C) for ``pixels``;
        differentiable w.r.t. ``values`` (the weights are constants).
    """
    c = contributions
    if values.shape[0] != c.num_gaussians:
        raise ValueError(f"values has {values.shape[0]} rows, the contributions index {c.num_gaussians} Gaussians")
    flat = values.reshape(c.num_gaussians, -1)
    shape: tuple[int, ...]  # (H, W), or (S,) for pixels
    if pixels is None:
        out = weighted_sum(c.offsets, c.ids, c.weights, flat, c.num_gaussians, transpose=c.transpose)
        transmittance, shape = c.transmittance, (c.height, c.width)
    else:
        pixels = torch.as_tensor(pixels, dtype=torch.int64, device=c.device).reshape(-1)
        if len(pixels) and (int(pixels.min()) < 0 or int(pixels.max()) >= c.num_pixels):
            raise ValueError(f"pixel indices must lie in [0, {c.num_pixels})")
        offsets, entries = _take_rows(c.offsets, pixels)
        out = weighted_sum(offsets, c.ids[entries], c.weights[entries], flat, c.num_gaussians)
        transmittance, shape = c.transmittance[pixels], (len(pixels),)
    if background is not None:
        bg = torch.as_tensor(background, dtype=out.dtype, device=out.device).reshape(1, -1)
        out = out + transmittance[:, None].to(out.dtype) * bg
    return out.reshape(shape + values.shape[1:])
