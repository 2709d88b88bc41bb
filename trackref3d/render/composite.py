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
rounded up to a geometric ladder, see :func:`_size_ladder`). The Gaussians are taken front to
back in depth chunks (:func:`_depth_chunks`); a chunk's surviving (pixel, Gaussian) candidates
are sorted by (pixel, depth rank), and each pixel's transmittance is a segmented product taken
as a float64 cumulative sum of ``log(1 - alpha)``, continued from the chunks before. Since T
only falls along a pixel's list, the stopping rule keeps exactly the candidates whose
transmittance after them stays above ``1e-4``: a prefix of each list. A pixel the rule has ended
takes no more candidates, and a Gaussian whose box holds only ended pixels is never evaluated:
behind the first surfaces that is most of the work (the candidates and time it saves on a room-size
scene: ``docs/benchmarks.md#rendering``, "Depth-chunked compositing"; command not recorded).

Precision: sigma, falloff and alpha are computed in the cloud's dtype with the same float
operations as a per-pixel loop would, so the set of candidates is that of the 3DGS rule
evaluated in that dtype; the transmittances are float64 whatever the dtype. On a float32
projection the weights differ from a float64 composite of the same projection by at most
``WEIGHT_ERROR_BOUND``, which the render tests hold (``tests/test_render.py``; the measured errors:
``docs/benchmarks.md#rendering``, "Weight error of the torch compositor"), and a pixel's list can differ
from the float64 one only where a float32 sigma, alpha or transmittance lies within rounding
of a threshold (``sigma = 0``, ``alpha_min``, ``1e-4``). Against a per-pixel float32
product of ``1 - alpha`` (a tile rasterizer's) the sets differ only at such
transmittance ties; the float32 projection itself adds an error of its own (centres carry
~6e-8 relative rounding, i.e. ~6e-5 px at x = 960).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .csr import exclusive_transmittance, offsets_from_counts, rows_of
from .projection import Projection

ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TRANSMITTANCE_MIN = 1e-4
#: Upper bound on the Gaussian-pixel evaluations (and on the sorted candidates) per vectorised step;
#: bounds the temporaries (~40 B each).
STEP_ELEMENTS = 1 << 22
#: Gaussian-pixel evaluations per band of rows (:func:`group_alphas`) or depth chunk (:func:`composite`);
#: bounds the candidates sorted at once (~30 B each).
BAND_ELEMENTS = 1 << 24
#: Gaussian-pixel evaluations per depth chunk of :func:`composite`, per pixel of the image: small enough
#: that most pixels end (T <= 1e-4) after a few chunks, large enough that a chunk's fixed cost (one
#: vectorised step per box size class) stays small.
CHUNK_LAYERS = 4
#: Max abs difference between the weights of a float32 projection and of the same projection in float64.
WEIGHT_ERROR_BOUND = 1e-6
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
            size-class padding included), ``candidates`` (pairs with alpha >= alpha_min at pixels
            not yet ended, before the stopping rule), ``culled`` (Gaussians not evaluated: their
            box held only ended pixels), ``steps`` (vectorised evaluation steps), ``chunks`` (depth chunks).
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
    means2d: Tensor,
    conics: Tensor,
    opacities: Tensor,
    ranks: Tensor,
    boxes: tuple[Tensor, Tensor, Tensor, Tensor],
    width: int,
    *,
    alpha_min: float,
    alpha_max: float,
    step_elements: int,
    ended: Tensor | None = None,
) -> tuple[Tensor, Tensor, dict]:
    """Every (pixel, Gaussian) pair with ``sigma >= 0`` and ``alpha >= alpha_min``, unsorted.

    ``means2d``, ``conics``, ``opacities`` are per Gaussian in depth-rank order (M rows);
    ``ranks`` (B,) picks the Gaussians to evaluate, with their (B,) non-empty pixel boxes; pixels
    flagged in ``ended`` ((P,) bool, optional) are left out.
    Returns ``(keys, falloffs, counters)``: (K,) int64 ``pixel * M + rank`` and (K,) ``exp(-sigma)``.
    """
    dtype, device = means2d.dtype, means2d.device
    n = len(opacities)
    x0, x1, y0, y1 = boxes
    nx, ny = x1 - x0, y1 - y0
    ladder = _size_ladder(max(int(nx.max()), int(ny.max())) if len(ranks) else 1).to(device)
    size_class = torch.bucketize(ny, ladder) * len(ladder) + torch.bucketize(nx, ladder)
    members = torch.argsort(size_class, stable=True)
    classes, class_counts = torch.unique_consecutive(size_class[members], return_counts=True)
    mx, my = means2d[ranks].unbind(-1)
    a, b, c = conics[ranks].unbind(-1)
    # The same float operations, in the same order, as a per-pixel evaluation of
    # dx * (0.5 * a * dx + b * dy) + (0.5 * c) * dy * dy: the candidates do not depend on the batching.
    half_a, half_c = 0.5 * a, 0.5 * c
    opac = opacities[ranks]
    keys, falloffs = [], []
    evaluated = steps = 0
    start = 0
    for cls, count in zip(classes.tolist(), class_counts.tolist()):
        sy, sx = int(ladder[cls // len(ladder)]), int(ladder[cls % len(ladder)])
        for part in torch.split(members[start : start + count], max(1, step_elements // (sx * sy))):
            evaluated += len(part) * sx * sy
            steps += 1
            gx = x0[part, None] + torch.arange(sx, device=device)  # (g, sx) pixel columns
            gy = y0[part, None] + torch.arange(sy, device=device)  # (g, sy) pixel rows
            # Padding columns and rows get an infinite offset: sigma becomes inf or nan there and
            # fails the tests below, so no mask is needed.
            dx = (mx[part, None] - (gx.to(dtype) + 0.5)).masked_fill_(gx >= x1[part, None], math.inf)
            dy = (my[part, None] - (gy.to(dtype) + 0.5)).masked_fill_(gy >= y1[part, None], math.inf)
            sigma = (half_a[part, None] * dx)[:, None, :] + (b[part, None] * dy)[:, :, None]  # (g, sy, sx)
            sigma.mul_(dx[:, None, :]).add_((half_c[part, None] * dy * dy)[:, :, None])
            falloff = torch.exp(-sigma)
            alpha = (opac[part, None, None] * falloff).clamp_(max=alpha_max)
            live = (sigma >= 0).logical_and_(alpha >= alpha_min)
            if ended is not None:  # padding indices are clamped into the image; they are dead already
                pixel = (gy.clamp(max=len(ended) // width - 1) * width)[:, :, None] + gx.clamp(max=width - 1)[:, None, :]
                live.logical_and_(~ended[pixel])
            key = ((gy * width) * n + ranks[part, None])[:, :, None] + (gx * n)[:, None, :]
            keys.append(torch.masked_select(key, live))
            falloffs.append(torch.masked_select(falloff, live))
        start += count
    counters = {"evaluated": evaluated, "steps": steps}
    if not keys:
        return torch.zeros(0, dtype=torch.int64, device=device), torch.zeros(0, dtype=dtype, device=device), counters
    keys_cat = torch.cat(keys)
    keys.clear()
    return keys_cat, torch.cat(falloffs), counters


def _row_bands(boxes: tuple[Tensor, Tensor, Tensor, Tensor], height: int, band_elements: int) -> list[tuple[int, int]]:
    """Row ranges ``[r0, r1)`` splitting the boxes' pixel evaluations into parts of about ``band_elements``."""
    x0, x1, y0, y1 = boxes
    per_row = torch.zeros(height + 1, dtype=torch.int64, device=x0.device)
    per_row.index_add_(0, y0, x1 - x0).index_add_(0, y1, x0 - x1)
    cumulative = torch.cumsum(per_row[:-1], 0).cumsum(0)  # evaluations in rows [0, r]
    total = int(cumulative[-1]) if height else 0
    n_bands = max(1, math.ceil(total / band_elements))
    cuts = torch.searchsorted(cumulative, torch.arange(1, n_bands, device=x0.device) * (total / n_bands)).tolist()
    edges = sorted({0, height, *(min(height, c + 1) for c in cuts)})
    return list(zip(edges[:-1], edges[1:]))


def _reached_boxes(
    proj: Projection, opacities: Tensor, ids: Tensor, width: int, height: int, *, alpha_min: float
) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor]]:
    """``(reached, boxes)``: the (B,) positions in ``ids`` of the Gaussians whose pixel box
    (:func:`pixel_boxes`) is not empty, in ``ids``' order, and those (B,) boxes."""
    x0, x1, y0, y1 = pixel_boxes(proj, opacities, ids, width, height, alpha_min=alpha_min)
    reached = torch.nonzero((x1 > x0) & (y1 > y0)).squeeze(1)
    return reached, (x0[reached], x1[reached], y0[reached], y1[reached])


def _banded(
    reached: Tensor, boxes: tuple[Tensor, Tensor, Tensor, Tensor], height: int, band_elements: int
) -> Iterator[tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor]]]:
    """The boxes of :func:`_reached_boxes` cut into bands of rows for :func:`_candidates`: per band of
    about ``band_elements`` evaluations, ``(ranks, boxes)``, the (B,) positions of the Gaussians whose
    boxes meet the band and those boxes clipped to it."""
    bx0, bx1, by0, by1 = boxes
    for r0, r1 in _row_bands(boxes, height, band_elements) if len(reached) else []:
        in_band = torch.nonzero((by0 < r1) & (by1 > r0)).squeeze(1)
        yield reached[in_band], (bx0[in_band], bx1[in_band], by0[in_band].clamp(min=r0), by1[in_band].clamp(max=r1))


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
    band_elements: int = BAND_ELEMENTS,
    chunk_layers: float = CHUNK_LAYERS,
) -> Entries:
    """Composite one view front to back and return every contribution (see :class:`Entries`).

    ``opacities`` is (N,) in [0, 1]; the result is not differentiable (see
    :func:`differentiable_weights` for gradients w.r.t. opacities).

    The Gaussians are taken in chunks of consecutive depth ranks, each holding about
    ``chunk_layers`` Gaussian-pixel evaluations per pixel of the image and at most ``band_elements``
    (bounding the candidates held and sorted at once), each chunk in steps of at most
    ``step_elements``. Every pixel carries its transmittance from chunk to chunk; once the stopping
    rule has ended a pixel, later candidates there are dropped before the sort, and a Gaussian whose
    whole box lies on ended pixels is not evaluated at all (a summed-area table of the live pixels
    tells). Behind the first surfaces of a scene most Gaussian-pixel pairs are of that kind, so the
    work follows the visible layers rather than the depth complexity. The entries are those of one
    sort of every candidate: the chunks only skip pairs the stopping rule would drop.
    """
    device, dtype = proj.means2d.device, proj.means2d.dtype
    opacities = opacities.detach().to(dtype)
    ids = torch.nonzero(proj.visible & (opacities >= alpha_min)).squeeze(1)
    ids = ids[torch.argsort(proj.depths[ids], stable=True)]  # rank -> Gaussian id, front to back
    n = len(ids)
    opac = opacities[ids]
    means2d, conics = proj.means2d.detach()[ids], proj.conics.detach()[ids]
    reached, (x0, x1, y0, y1) = _reached_boxes(proj, opacities, ids, width, height, alpha_min=alpha_min)  # front to back
    area = (x1 - x0) * (y1 - y0)
    stats = {
        "visible": n,
        "intersections": len(reached),
        "evaluations": int(area.sum()),
        "evaluated": 0,
        "steps": 0,
        "candidates": 0,
        "culled": 0,
        "chunks": 0,
    }

    n_pixels = width * height
    counts = torch.zeros(n_pixels, dtype=torch.int64, device=device)
    log_t = torch.zeros(n_pixels, dtype=torch.float64, device=device)
    ended = torch.zeros(n_pixels, dtype=torch.bool, device=device)
    budget = max(1, int(min(band_elements, chunk_layers * n_pixels)))
    found: list[tuple[Tensor, ...]] = []
    for chunk in _depth_chunks((x0, x1, y0, y1), area, ended, width, height, budget, stats):
        ranks = reached[chunk]
        boxes = (x0[chunk], x1[chunk], y0[chunk], y1[chunk])
        keys, falloffs, counters = _candidates(
            means2d,
            conics,
            opac,
            ranks,
            boxes,
            width,
            alpha_min=alpha_min,
            alpha_max=alpha_max,
            step_elements=step_elements,
            ended=ended,
        )
        for name, value in (*counters.items(), ("candidates", len(keys)), ("chunks", 1)):
            stats[name] += value
        keys, order = torch.sort(keys)
        falloffs = falloffs[order]
        del order
        found += _resolve(
            keys,
            falloffs,
            opac,
            ids,
            counts,
            log_t,
            ended,
            alpha_max=alpha_max,
            transmittance_min=transmittance_min,
            step_elements=step_elements,
        )
    offsets = offsets_from_counts(counts)
    total = int(offsets[-1])
    gid = torch.empty(total, dtype=torch.int64, device=device)
    weight = torch.empty(total, dtype=dtype, device=device)
    falloff = torch.empty(total, dtype=dtype, device=device)
    for pixel, slot, g, w, f in found:  # each pixel's entries at its offset, in rank order
        at = offsets[pixel] + slot
        gid[at], weight[at], falloff[at] = g, w, f
    transmittance = torch.exp(log_t).to(dtype)
    return Entries(width, height, offsets, gid, weight, falloff, transmittance, stats)


def _depth_chunks(
    boxes: tuple[Tensor, Tensor, Tensor, Tensor],
    area: Tensor,
    ended: Tensor,
    width: int,
    height: int,
    budget: int,
    stats: dict,
) -> Iterator[Tensor]:
    """Positions (into the front-to-back ``boxes``) of the Gaussians of each depth chunk of :func:`composite`.

    A chunk is the longest run of the next Gaussians, those whose box holds a pixel not yet
    ``ended`` (read when the chunk is made, i.e. after the chunks before it were resolved), whose
    box areas add up to at most ``budget`` (at least one Gaussian). The others of the run are
    counted in ``stats["culled"]`` and never evaluated.
    """
    x0, x1, y0, y1 = boxes
    cumulative = torch.cumsum(area, 0)
    m, start = len(area), 0
    while start < m:
        # A look-ahead window of a few budgets: culling usually leaves much less than that.
        before = int(cumulative[start - 1]) if start else 0
        stop = max(start + 1, int(torch.searchsorted(cumulative, before + 4 * budget, right=True)))
        window = torch.arange(start, min(stop, m), device=area.device)
        if bool(ended.any()):
            live = (~ended).view(height, width).to(torch.int32)
            table = torch.nn.functional.pad(live.cumsum(0).cumsum(1), (1, 0, 1, 0))  # (H + 1, W + 1) live pixels
            bx0, bx1, by0, by1 = x0[window], x1[window], y0[window], y1[window]
            open_pixels = table[by1, bx1] - table[by0, bx1] - table[by1, bx0] + table[by0, bx0]
            survivors = window[open_pixels > 0]
        else:
            survivors = window
        taken = survivors[: max(1, int(torch.searchsorted(torch.cumsum(area[survivors], 0), budget, right=True)))]
        # The window ends at its last Gaussian when every survivor is taken, else just before the first one left.
        start = int(window[-1]) + 1 if len(taken) == len(survivors) else int(survivors[len(taken)])
        stats["culled"] += int(start - int(window[0])) - len(taken)
        if len(taken):
            yield taken


def _resolve(
    keys: Tensor,
    falloffs: Tensor,
    opac: Tensor,
    ids: Tensor,
    counts: Tensor,
    log_t: Tensor,
    ended: Tensor,
    *,
    alpha_max: float,
    transmittance_min: float,
    step_elements: int,
) -> list[tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """Apply the compositing rule to (K,) sorted candidate keys (``pixel * M + rank``) and their falloffs,
    continuing each pixel from the state the earlier depth chunks left.

    ``counts`` (P,) entries so far, ``log_t`` (P,) float64 log transmittance after them and ``ended``
    (P,) whether the stopping rule has ended the pixel are updated in place. Returns the kept
    ``(pixels, slots, ids, weights, falloffs)`` in parts, ``slot`` being the entry's position in its
    pixel's list.
    """
    n, device, dtype = len(opac), keys.device, falloffs.dtype
    log_t_min = math.log(transmittance_min)
    found = []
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
        # Restart the running sum at each pixel's first candidate, from the transmittance left there so far.
        log_after -= torch.repeat_interleave(log_after[seg_start] - log_through[seg_start] - log_t[seg_pixels], seg_counts)
        # T falls along a pixel's list, so the candidates kept by the stopping rule are a prefix.
        taken = log_after > log_t_min
        segment = torch.repeat_interleave(torch.arange(len(seg_pixels), device=device), seg_counts)
        n_taken = torch.zeros(len(seg_pixels), dtype=torch.int64, device=device)
        n_taken.index_add_(0, segment, taken.long())
        last = (seg_start + n_taken - 1).clamp(min=0)
        slot = torch.arange(len(key), device=device) - seg_start[segment] + counts[seg_pixels][segment]
        log_t[seg_pixels] = torch.where(n_taken > 0, log_after[last], log_t[seg_pixels])
        counts[seg_pixels] += n_taken
        ended[seg_pixels] |= n_taken < seg_counts
        weight = alpha * torch.exp(log_after.sub_(log_through)).to(dtype)
        found.append((pixel[taken], slot[taken], ids[rank[taken]], weight[taken], falloff[taken]))
        start = stop
    return found


def differentiable_weights(entries: Entries, opacities: Tensor, *, alpha_max: float = ALPHA_MAX) -> Tensor:
    """(E,) the entries' weights recomputed so that gradients reach ``opacities``.

    The set and order of contributions are those of the forward pass (they are piecewise
    constant in the opacities); alpha is ``min(alpha_max, o * falloff)`` and the transmittance
    in front of each entry is a segmented exclusive product, taken in log space (float64, so
    a whole image's running sum loses nothing: ``1 - alpha >= 1 - alpha_max`` keeps it finite).
    """
    alpha = (opacities[entries.ids] * entries.falloffs.to(opacities.dtype)).clamp(max=alpha_max)
    return alpha * exclusive_transmittance(alpha, entries.offsets)


@torch.no_grad()
def group_alphas(
    proj: Projection,
    opacities: Tensor,
    groups: Tensor,
    num_groups: int,
    width: int,
    height: int,
    *,
    alpha_min: float = ALPHA_MIN,
    alpha_max: float = ALPHA_MAX,
    step_elements: int = STEP_ELEMENTS,
    band_elements: int = BAND_ELEMENTS,
) -> Tensor:
    """(G, H, W) float32: the accumulated opacity ``1 - prod (1 - alpha)`` that each group of
    Gaussians would have in the view if it were rendered alone (an object's amodal silhouette).

    ``groups`` is (N,) int64, the group of every Gaussian in ``[0, num_groups)`` or -1 for none.
    The product does not depend on the order, so nothing is sorted: one pass over every grouped
    Gaussian's pixels gives all groups at once. It is the ``alpha`` of :func:`composite` of the
    group alone except for the stopping rule, which ends a pixel only once T would fall to 1e-4 or
    below, i.e. while T is at most 1e-2 (``alpha <= alpha_max = 0.99``): any threshold of at most
    0.99 on the two selects the same pixels.
    """
    device, dtype = proj.means2d.device, proj.means2d.dtype
    opacities = opacities.detach().to(dtype)
    n_pixels = width * height
    log_t = torch.zeros(num_groups * n_pixels, dtype=torch.float64, device=device)
    ids = torch.nonzero(proj.visible & (opacities >= alpha_min) & (groups >= 0)).squeeze(1)
    n = len(ids)
    if n:
        opac = opacities[ids]
        means2d, conics = proj.means2d.detach()[ids], proj.conics.detach()[ids]
        base = groups[ids].long() * n_pixels
        reached, boxes = _reached_boxes(proj, opacities, ids, width, height, alpha_min=alpha_min)
        for ranks, band in _banded(reached, boxes, height, band_elements):
            keys, falloffs, _ = _candidates(
                means2d, conics, opac, ranks, band, width, alpha_min=alpha_min, alpha_max=alpha_max, step_elements=step_elements
            )
            pixel = keys // n
            rank = keys - pixel * n
            alpha = (opac[rank] * falloffs).clamp_(max=alpha_max)
            log_t.index_add_(0, base[rank] + pixel, torch.log1p(-alpha.double()))
    return (1.0 - torch.exp(log_t)).to(torch.float32).reshape(num_groups, height, width)
