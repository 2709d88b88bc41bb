"""Front-to-back alpha compositing that records every contribution.

One pass over a view produces, for every pixel, the list of Gaussians that contribute to it
in compositing order with their blend weights ``w = alpha * T`` (alpha of the Gaussian at the
pixel times the transmittance in front of it). Any per-Gaussian quantity then renders as
``sum_g w_pg x_g`` (see :mod:`.cached`), so colours, depth, features and the cached
renders of later stages all share this one pass.

The compositing rule is that of the 3DGS CUDA rasterizer (and gsplat's): pixel centres at
``(x + 0.5, y + 0.5)``; ``alpha = min(alpha_max, opacity * exp(-sigma))``; a Gaussian with
``sigma < 0`` or ``alpha < 1/255`` is skipped; compositing stops, exclusive of the Gaussian
that triggers it, once the transmittance would fall to ``1e-4`` or below. A pixel's
Gaussians are taken in depth order (stable: equal depths keep id order), as in the tile
lists of those rasterizers.

The work is Gaussian-major rather than tile-major: each Gaussian is evaluated only at the
pixel centres inside the bounding box of its ellipse ``{sigma <= ln(opacity / alpha_min)}``
(outside it alpha < alpha_min), vectorised over Gaussians of the same box size (sizes
rounded up to a geometric ladder, see :func:`_size_ladder`). The surviving
(pixel, Gaussian) candidates are sorted by (pixel, depth rank), and each pixel's
transmittance is a segmented product taken as a float64 cumulative sum of ``log(1 - alpha)``.
Since T only falls along a pixel's list, the stopping rule keeps exactly the candidates
whose transmittance after them stays above ``1e-4``: a prefix of each list.

Precision: sigma, falloff and alpha are computed in the cloud's dtype with the same float
operations as a per-pixel loop would, so the set of candidates is that of the 3DGS rule
evaluated in that dtype; the transmittances are float64 whatever the dtype. With float32
clouds the weights differ from a float64 run of the same cloud by at most
``WEIGHT_ERROR_BOUND`` (measured below 1e-6 on dense test scenes; the tests hold it), and a
pixel's list can differ from the float64 one only where a float32 sigma, alpha or
transmittance lies within rounding of a threshold (``alpha_min``, ``1e-4``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .csr import offsets_from_counts, rows_of
from .projection import Projection

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TRANSMITTANCE_MIN = 1e-4
#: Upper bound on the Gaussian-pixel evaluations (and on the sorted candidates) per vectorised step;
#: bounds the temporaries (~40 B each).
STEP_ELEMENTS = 1 << 22
#: Max abs difference between the weights of a float32 cloud and of the same cloud in float64.
WEIGHT_ERROR_BOUND = 2e-6
#: Box half-extents are widened by this relative and absolute margin (pixels) so that rounding
#: in the box never drops a pixel centre where alpha reaches alpha_min.
_BOX_MARGIN = (1e-4, 1e-3)


@dataclass(frozen=True)
class Entries:
    """Every (pixel, Gaussian) contribution of one view, grouped by pixel in compositing order.

    Attributes:
        offsets: (P + 1,) int64 CSR row offsets, ``P = height * width``, pixel ``p = y * width + x``.
        ids: (E,) int64 Gaussian ids.
        weights: (E,) blend weights ``alpha * T``.
        falloffs: (E,) ``exp(-sigma)``: with the opacity ``o`` it gives ``alpha = min(alpha_max, o * falloff)``,
            which lets the weights be recomputed differentiably w.r.t. opacities.
        transmittance: (P,) transmittance left after the pixel's last contribution.
        stats: work counters: ``visible`` Gaussians (not culled, opacity >= alpha_min),
            ``intersections`` (those whose box holds at least one pixel centre), Gaussian-pixel
            ``evaluations`` (pixel centres inside the boxes), ``evaluated`` (what was computed,
            size-class padding included), ``candidates`` (pairs with alpha >= alpha_min, before
            the stopping rule), ``steps`` (vectorised evaluation steps).
    """

    width: int
    height: int
    offsets: Tensor
    ids: Tensor
    weights: Tensor
    falloffs: Tensor
    transmittance: Tensor
    stats: dict = field(default_factory=dict, compare=False)

    @property
    def rows(self) -> Tensor:
        """(E,) int64 pixel index of every entry."""
        return rows_of(self.offsets)


def _size_ladder(limit: int) -> Tensor:
    """(S,) int64 box sizes 1..4 then growing by 50%, up to at least ``limit``.

    Coarser rungs mean fewer, larger vectorised steps (each step has a fixed cost of some
    tens of small tensor ops) at the price of more padding (at most 2.25x in area).
    """
    sizes = [1, 2, 3, 4]
    while sizes[-1] < limit:
        sizes.append(math.ceil(sizes[-1] * 1.5))
    return torch.tensor(sizes)


def pixel_boxes(
    proj: Projection, opacities: Tensor, ids: Tensor, width: int, height: int, *, alpha_min: float = ALPHA_MIN
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(x0, x1, y0, y1)``: (M,) int64 half-open pixel ranges whose centres may see Gaussians ``ids``.

    The box bounds the ellipse ``sigma <= ln(o / alpha_min)`` (half extents
    ``sqrt(2 ln(o / alpha_min) var)`` per axis), widened by ``_BOX_MARGIN`` and clipped to the
    image; every pixel centre outside it has alpha < ``alpha_min``. Empty boxes have ``x1 <= x0``
    or ``y1 <= y0``.
    """
    rel, abs_ = _BOX_MARGIN
    half = torch.sqrt(2.0 * torch.log(opacities[ids] / alpha_min)[:, None] * proj.cov2d_diagonal()[ids]) * (1 + rel) + abs_
    centre = proj.means2d[ids] - 0.5  # pixel x covers centre x + 0.5
    lo = torch.ceil(centre - half)
    hi = torch.floor(centre + half) + 1
    x0, x1 = lo[:, 0].clamp(0, width).long(), hi[:, 0].clamp(0, width).long()
    y0, y1 = lo[:, 1].clamp(0, height).long(), hi[:, 1].clamp(0, height).long()
    return x0, x1, y0, y1


def _candidates(
    means2d: Tensor, conics: Tensor, opacities: Tensor, boxes: tuple[Tensor, Tensor, Tensor, Tensor], width: int, *,
    alpha_min: float, alpha_max: float, step_elements: int,
) -> tuple[Tensor, Tensor, dict]:
    """Every (pixel, Gaussian) pair with ``sigma >= 0`` and ``alpha >= alpha_min``, unsorted.

    Inputs are per Gaussian in depth-rank order (M rows). Returns ``(keys, falloffs, counters)``:
    (K,) int64 ``pixel * M + rank`` and (K,) ``exp(-sigma)``.
    """
    dtype = means2d.dtype
    n = len(opacities)
    x0, x1, y0, y1 = boxes
    nx, ny = (x1 - x0).clamp(min=0), (y1 - y0).clamp(min=0)
    reached = (nx > 0) & (ny > 0)
    ladder = _size_ladder(int(max(int(nx.max()), int(ny.max()))) if n else 1).to(means2d.device)
    members = torch.nonzero(reached).squeeze(1)
    size_class = torch.bucketize(ny[members], ladder) * len(ladder) + torch.bucketize(nx[members], ladder)
    order = torch.argsort(size_class, stable=True)
    members, size_class = members[order], size_class[order]
    classes, class_counts = torch.unique_consecutive(size_class, return_counts=True)
    mx, my = means2d.unbind(-1)
    a, b, c = conics.unbind(-1)
    # The same float operations, in the same order, as a per-pixel evaluation of
    # dx * (0.5 * a * dx + b * dy) + (0.5 * c) * dy * dy: the candidates do not depend on the batching.
    half_a, half_c = 0.5 * a, 0.5 * c
    keys, falloffs = [], []
    evaluated = steps = 0
    start = 0
    for cls, count in zip(classes.tolist(), class_counts.tolist()):
        sy, sx = int(ladder[cls // len(ladder)]), int(ladder[cls % len(ladder)])
        per_step = max(1, step_elements // (sx * sy))
        for part in torch.split(members[start : start + count], per_step):
            evaluated += len(part) * sx * sy
            steps += 1
            gx = x0[part, None] + torch.arange(sx, device=part.device)  # (g, sx) pixel columns
            gy = y0[part, None] + torch.arange(sy, device=part.device)  # (g, sy) pixel rows
            # Padding columns and rows get an infinite offset: sigma becomes inf or nan there and
            # fails the tests below, so no mask is needed.
            dx = (mx[part, None] - (gx.to(dtype) + 0.5)).masked_fill_(gx >= x1[part, None], math.inf)
            dy = (my[part, None] - (gy.to(dtype) + 0.5)).masked_fill_(gy >= y1[part, None], math.inf)
            sigma = (half_a[part, None] * dx)[:, None, :] + (b[part, None] * dy)[:, :, None]  # (g, sy, sx)
            sigma.mul_(dx[:, None, :]).add_((half_c[part, None] * dy * dy)[:, :, None])
            falloff = torch.exp(-sigma)
            alpha = (opacities[part, None, None] * falloff).clamp_(max=alpha_max)
            live = (sigma >= 0).logical_and_(alpha >= alpha_min)
            key = ((gy * width) * n + part[:, None])[:, :, None] + (gx * n)[:, None, :]
            keys.append(torch.masked_select(key, live))
            falloffs.append(torch.masked_select(falloff, live))
        start += count
    counters = {"intersections": len(members), "evaluations": int((nx * ny).sum()), "evaluated": evaluated, "steps": steps}
    if not keys:
        return torch.zeros(0, dtype=torch.int64, device=means2d.device), torch.zeros(0, dtype=dtype, device=means2d.device), counters
    return torch.cat(keys), torch.cat(falloffs), counters


@torch.no_grad()
def composite(
    proj: Projection,
    opacities: Tensor,
    width: int,
    height: int,
    *,
    alpha_min: float = ALPHA_MIN,
    alpha_max: float = ALPHA_MAX,
    transmittance_min: float = TRANSMITTANCE_MIN,
    step_elements: int = STEP_ELEMENTS,
) -> Entries:
    """Composite one view front to back and return every contribution (see :class:`Entries`).

    ``opacities`` is (N,) in [0, 1]; the result is not differentiable (see
    :func:`differentiable_weights` for gradients w.r.t. opacities).
    """
    device, dtype = proj.means2d.device, proj.means2d.dtype
    opacities = opacities.detach().to(dtype)
    ids = torch.nonzero(proj.visible & (opacities >= alpha_min)).squeeze(1)
    ids = ids[torch.argsort(proj.depths[ids], stable=True)]  # rank -> Gaussian id, front to back
    n = len(ids)
    opac = opacities[ids]
    boxes = pixel_boxes(proj, opacities, ids, width, height, alpha_min=alpha_min)
    keys, falloffs, stats = _candidates(proj.means2d.detach()[ids], proj.conics.detach()[ids], opac, boxes, width,
                                        alpha_min=alpha_min, alpha_max=alpha_max, step_elements=step_elements)  # fmt: skip
    stats = {"visible": n, **stats, "candidates": len(keys)}
    keys, order = torch.sort(keys)
    falloffs = falloffs[order]
    del order

    n_pixels = width * height
    counts = torch.zeros(n_pixels, dtype=torch.int64, device=device)
    transmittance = torch.ones(n_pixels, dtype=dtype, device=device)
    found: list[tuple[Tensor, Tensor, Tensor]] = []
    log_t_min = math.log(transmittance_min)
    start = 0
    while start < len(keys):
        # A slice of whole pixels: end it at the first candidate of the pixel it would cut.
        stop = min(start + step_elements, len(keys))
        if stop < len(keys):
            cut = int(torch.searchsorted(keys, (keys[stop] // n) * n))
            stop = cut if cut > start else int(torch.searchsorted(keys, (keys[start] // n + 1) * n))
        key = keys[start:stop]
        pixel = key // n
        rank = key - pixel * n
        falloff = falloffs[start:stop]
        alpha = (opac[rank] * falloff).clamp_(max=alpha_max)
        log_through = torch.log1p(-alpha.double())
        log_after = torch.cumsum(log_through, 0)
        seg_pixels, seg_counts = torch.unique_consecutive(pixel, return_counts=True)
        seg_start = offsets_from_counts(seg_counts)[:-1]
        # Exclusive prefix at each pixel's first candidate: subtracting it restarts the product per pixel.
        log_after -= torch.repeat_interleave(log_after[seg_start] - log_through[seg_start], seg_counts)
        # T falls along a pixel's list, so the candidates kept by the stopping rule are a prefix.
        taken = log_after > log_t_min
        n_taken = torch.zeros(len(seg_pixels), dtype=torch.int64, device=device)
        n_taken.index_add_(0, torch.repeat_interleave(torch.arange(len(seg_pixels), device=device), seg_counts), taken.long())
        last = (seg_start + n_taken - 1).clamp(min=0)
        transmittance[seg_pixels] = torch.where(n_taken > 0, torch.exp(log_after[last]), 1.0).to(dtype)
        counts[seg_pixels] = n_taken
        weight = alpha * torch.exp(log_after.sub_(log_through)).to(dtype)
        found.append((ids[rank[taken]], weight[taken], falloff[taken]))
        start = stop
    del keys, falloffs
    if found:
        gid, weight, falloff = (torch.cat(column) for column in zip(*found))
    else:
        gid = torch.zeros(0, dtype=torch.int64, device=device)
        weight = falloff = torch.zeros(0, dtype=dtype, device=device)
    return Entries(width, height, offsets_from_counts(counts), gid, weight, falloff, transmittance, stats)


def differentiable_weights(entries: Entries, opacities: Tensor, *, alpha_max: float = ALPHA_MAX) -> Tensor:
    """(E,) the entries' weights recomputed so that gradients reach ``opacities``.

    The set and order of contributions are those of the forward pass (they are piecewise
    constant in the opacities); alpha is ``min(alpha_max, o * falloff)`` and the transmittance
    in front of each entry is a segmented exclusive product, taken in log space (float64, so
    a whole image's running sum loses nothing: ``1 - alpha >= 1 - alpha_max`` keeps it finite).
    """
    alpha = (opacities[entries.ids] * entries.falloffs.to(opacities.dtype)).clamp(max=alpha_max)
    log_through = torch.log1p(-alpha.double())
    exclusive = torch.cumsum(log_through, 0) - log_through
    rows = entries.rows
    row_start = entries.offsets[:-1][rows]
    log_t = exclusive - exclusive[row_start]
    return alpha * torch.exp(log_t).to(alpha.dtype)
