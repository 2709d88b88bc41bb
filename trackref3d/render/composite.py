"""Tile-based front-to-back alpha compositing that records every contribution.

One pass over a view produces, for every pixel, the list of Gaussians that contribute to it
in compositing order with their blend weights ``w = alpha * T`` (alpha of the Gaussian at the
pixel times the transmittance in front of it). Any per-Gaussian quantity then renders as
``sum_g w_pg x_g`` (see :mod:`.cached`), so colours, depth, features and the cached
renders of later stages all share this one pass.

The compositing rule is that of the 3DGS CUDA rasterizer (and gsplat's): pixel centres at
``(x + 0.5, y + 0.5)``; ``alpha = min(alpha_max, opacity * exp(-sigma))``; a Gaussian with
``sigma < 0`` or ``alpha < 1/255`` is skipped; compositing stops, exclusive of the Gaussian
that triggers it, once the transmittance would fall to ``1e-4`` or below.

Work is vectorised over (tiles x 256 pixels x a chunk of each tile's depth-sorted list);
the Python loop runs over chunks and tile batches only, and tiles whose pixels have all
saturated drop out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .csr import offsets_from_counts, rows_of
from .projection import EXTENT_SIGMAS, Projection

TILE_SIZE = 16
ALPHA_MIN = 1.0 / 255.0
ALPHA_MAX = 0.99
TRANSMITTANCE_MIN = 1e-4
#: Gaussians per tile handled in one vectorised step.
CHUNK = 64
#: Upper bound on (tiles x pixels x chunk) elements per step; bounds peak memory (~40 B each).
STEP_ELEMENTS = 1 << 22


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
        stats: work counters: ``visible`` Gaussians, tile ``intersections``, Gaussian-pixel
            ``evaluations`` (intersections x tile pixels, before early stopping), ``evaluated``
            (what the chunked loop actually computed, padding included), ``steps``.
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


def tile_lists(
    proj: Projection, opacities: Tensor, width: int, height: int, *, tile_size: int = TILE_SIZE, alpha_min: float = ALPHA_MIN
) -> tuple[Tensor, Tensor, Tensor]:
    """Assign Gaussians to the tiles their screen boxes touch, each tile's list sorted by depth.

    The box is the 3.33-sigma box shrunk where the opacity makes alpha fall below ``alpha_min``
    sooner (``sqrt(2 ln(o / alpha_min))`` sigmas); outside it alpha < ``alpha_min`` everywhere,
    so the choice of box never changes the image, only the work.

    Returns ``(gaussian_ids, tile_offsets, tiles_x)``: (M,) int64 ids grouped by tile (row-major
    tiles) and, within a tile, front to back; (T + 1,) int64 offsets into them; tiles per row.
    """
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    n_tiles = tiles_x * tiles_y
    device = proj.means2d.device
    keep = proj.visible & (opacities >= alpha_min)
    ids = torch.nonzero(keep).squeeze(1)
    if len(ids) == 0:
        return ids, torch.zeros(n_tiles + 1, dtype=torch.int64, device=device), tiles_x

    sigmas = torch.sqrt(2.0 * torch.log(opacities[ids] / alpha_min)).clamp(max=EXTENT_SIGMAS)
    radius = torch.ceil(sigmas[:, None] * torch.sqrt(proj.cov2d_diagonal()[ids]))
    centre = proj.means2d[ids]
    lo = torch.floor((centre - radius) / tile_size)
    hi = torch.ceil((centre + radius) / tile_size)
    x0, x1 = lo[:, 0].clamp(0, tiles_x).long(), hi[:, 0].clamp(0, tiles_x).long()
    y0, y1 = lo[:, 1].clamp(0, tiles_y).long(), hi[:, 1].clamp(0, tiles_y).long()
    nx, ny = (x1 - x0).clamp(min=0), (y1 - y0).clamp(min=0)
    per_gaussian = nx * ny

    # Depth rank of each kept Gaussian (stable, so equal depths keep id order).
    rank = torch.empty_like(ids)
    rank[torch.argsort(proj.depths[ids], stable=True)] = torch.arange(len(ids), device=device)

    # One (Gaussian, tile) pair per tile of each box, enumerated row-major within the box.
    starts = offsets_from_counts(per_gaussian)
    owner = rows_of(starts)
    local = torch.arange(len(owner), device=device) - starts[owner]
    tx = x0[owner] + local % nx[owner]
    ty = y0[owner] + local // nx[owner]
    tile = ty * tiles_x + tx
    order = torch.argsort(tile * len(ids) + rank[owner])
    return ids[owner[order]], offsets_from_counts(torch.bincount(tile, minlength=n_tiles)), tiles_x


@torch.no_grad()
def composite(
    proj: Projection,
    opacities: Tensor,
    width: int,
    height: int,
    *,
    tile_size: int = TILE_SIZE,
    alpha_min: float = ALPHA_MIN,
    alpha_max: float = ALPHA_MAX,
    transmittance_min: float = TRANSMITTANCE_MIN,
    chunk: int = CHUNK,
    step_elements: int = STEP_ELEMENTS,
) -> Entries:
    """Composite one view front to back and return every contribution (see :class:`Entries`).

    ``opacities`` is (N,) in [0, 1]; the result is not differentiable (see
    :func:`differentiable_weights` for gradients w.r.t. opacities).
    """
    device, dtype = proj.means2d.device, proj.means2d.dtype
    opacities = opacities.detach().to(dtype)
    sorted_ids, tile_offsets, tiles_x = tile_lists(proj, opacities, width, height, tile_size=tile_size, alpha_min=alpha_min)
    n_tiles = len(tile_offsets) - 1
    tile_counts = tile_offsets[1:] - tile_offsets[:-1]
    n_pix = tile_size * tile_size

    # Pixel grid of every tile: (T, 256) pixel ids (-1 outside the image) and centres.
    tile_ids = torch.arange(n_tiles, device=device)
    local = torch.arange(n_pix, device=device)
    px = (tile_ids % tiles_x)[:, None] * tile_size + local % tile_size
    py = (tile_ids // tiles_x)[:, None] * tile_size + local // tile_size
    inside = (px < width) & (py < height)
    pixel_ids = torch.where(inside, py * width + px, torch.full_like(px, -1))
    centres_x, centres_y = px.to(dtype) + 0.5, py.to(dtype) + 0.5

    means2d = proj.means2d.detach()
    conics = proj.conics.detach()
    transmittance = torch.ones(n_tiles, n_pix, dtype=dtype, device=device)
    done = ~inside
    found: list[tuple[Tensor, Tensor, Tensor, Tensor]] = []
    arange_chunk = torch.arange(chunk, device=device)
    batch = max(1, step_elements // (n_pix * chunk))
    evaluated = steps = 0

    for step in range(0, int(tile_counts.max().item()) if n_tiles else 0, chunk):
        active = torch.nonzero((tile_counts > step) & ~done.all(dim=1)).squeeze(1)
        for part in torch.split(active, batch):
            evaluated += len(part) * n_pix * chunk
            steps += 1
            position = step + arange_chunk  # (C,) position in each tile's list
            listed = position[None, :] < tile_counts[part, None]  # (b, C)
            slot = (tile_offsets[part, None] + position[None, :]).clamp(max=max(len(sorted_ids) - 1, 0))
            gid = sorted_ids[slot]  # (b, C)
            a, b, c = conics[gid].unbind(-1)
            mean = means2d[gid]
            dx = mean[..., 0][:, None, :] - centres_x[part][:, :, None]  # (b, 256, C)
            dy = mean[..., 1][:, None, :] - centres_y[part][:, :, None]
            sigma = dx * (0.5 * a[:, None, :] * dx + b[:, None, :] * dy) + (0.5 * c[:, None, :]) * dy * dy
            falloff = torch.exp(-sigma)
            alpha = (opacities[gid][:, None, :] * falloff).clamp(max=alpha_max)
            live = (sigma >= 0) & (alpha >= alpha_min) & listed[:, None, :] & ~done[part][:, :, None]
            alpha = alpha * live  # skipped Gaussians pass light through untouched
            one_minus = 1.0 - alpha
            t_before = transmittance[part]
            t_after = t_before[:, :, None] * torch.cumprod(one_minus, dim=-1)
            taken = live & (t_after > transmittance_min)
            # Transmittance in front of each Gaussian; 1 - alpha >= 1 - alpha_max, so this divides safely.
            weight = alpha * (t_after / one_minus)
            transmittance[part] = t_before * torch.where(taken, one_minus, 1.0).prod(dim=-1)
            done[part] |= (live & ~taken).any(dim=-1)
            bi, pi, ci = torch.nonzero(taken, as_tuple=True)
            if len(bi):
                found.append((pixel_ids[part][bi, pi], gid[bi, ci], weight[bi, pi, ci], falloff[bi, pi, ci]))

    n_pixels = width * height
    if found:
        pixel, gid, weight, falloff = (torch.cat(column) for column in zip(*found))
        # Entries come out tile batch by tile batch and chunk by chunk: a stable sort by pixel
        # groups them while keeping each pixel's front-to-back order.
        order = torch.argsort(pixel, stable=True)
        pixel, gid, weight, falloff = pixel[order], gid[order], weight[order], falloff[order]
    else:
        pixel = gid = torch.zeros(0, dtype=torch.int64, device=device)
        weight = falloff = torch.zeros(0, dtype=dtype, device=device)
    offsets = offsets_from_counts(torch.bincount(pixel, minlength=n_pixels))
    per_pixel_t = torch.ones(n_pixels, dtype=dtype, device=device)
    per_pixel_t[pixel_ids[inside]] = transmittance[inside]
    stats = {"visible": int((proj.visible & (opacities >= alpha_min)).sum()), "intersections": len(sorted_ids),
             "evaluations": len(sorted_ids) * n_pix, "evaluated": evaluated, "steps": steps}  # fmt: skip
    return Entries(width, height, offsets, gid, weight, falloff, per_pixel_t, stats)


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
