"""Per-view contribution lists restricted to the Gaussians visible in the view.

The field's forward pass (MLPs, attention) is the expensive part of a training step, and only
the Gaussians that contribute to a view's pixels matter for its render. :class:`ViewCache`
keeps, per view, the complete contribution lists (:func:`trackref3d.render.contributions`)
re-indexed to that view's visible Gaussians, so a step embeds only those.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import torch
from torch import Tensor

from trackref3d import storage
from trackref3d.errors import FormatError
from trackref3d.render import Contributions, contributions
from trackref3d.render.csr import offsets_from_counts, rows_of
from trackref3d.scene.camera import Camera
from trackref3d.scene.gaussians import GaussianCloud


@dataclass
class VisibleView:
    """One view's contributions over its visible Gaussians.

    Attributes:
        visible: (n,) int64 ids (into the scene's cloud) of the Gaussians with any weight in the view, ascending.
        local: the view's :class:`Contributions` with ids re-indexed into ``visible`` (``num_gaussians == n``).
    """

    visible: Tensor
    local: Contributions

    @property
    def width(self) -> int:
        return self.local.width

    @property
    def height(self) -> int:
        return self.local.height

    def render(self, values: Tensor, pixels: Tensor | None = None) -> Tensor:
        """(n, T) per-visible-Gaussian values -> (T, H*W) (or (T, S) at ``pixels``), no background term."""
        out = self.local.render(values, pixels=pixels)
        return out.reshape(-1, values.shape[1]).T

    @classmethod
    def from_contributions(cls, c: Contributions, weight_share: float = 1.0) -> VisibleView:
        """Re-index ``c`` to its visible Gaussians.

        ``weight_share < 1`` keeps only the fewest Gaussians that hold that share of the view's
        total blend weight (heaviest first) and drops the other Gaussians' entries: a training
        approximation (0.999 leaves about a fifth of a SynthRef view's Gaussians out, their
        weight is 0.1 % of the image's).
        """
        if not 0 < weight_share <= 1:
            raise ValueError(f"weight_share must be in (0, 1], got {weight_share}")
        ids, weights, offsets = c.ids, c.weights, c.offsets
        if weight_share < 1 and len(ids):
            total = torch.zeros(c.num_gaussians, dtype=torch.float64, device=ids.device).index_add_(0, ids, weights.double())
            order = torch.argsort(total, descending=True)
            cum = torch.cumsum(total[order], 0)
            n_keep = int(torch.searchsorted(cum, weight_share * cum[-1])) + 1
            keep_g = torch.zeros(c.num_gaussians, dtype=torch.bool, device=ids.device)
            keep_g[order[:n_keep]] = True
            keep = keep_g[ids]
            rows = rows_of(offsets)[keep]
            offsets = offsets_from_counts(torch.bincount(rows, minlength=c.num_pixels))
            ids, weights = ids[keep], weights[keep]
        visible, local_ids = torch.unique(ids, sorted=True, return_inverse=True)
        local = Contributions(c.width, c.height, int(len(visible)), offsets, local_ids.to(torch.int64), weights,
                              c.transmittance, c.dropped, c.k)  # fmt: skip
        return cls(visible, local)


def camera_key(camera: Camera) -> str:
    """A short hash of a camera's intrinsics, size and pose (keys the on-disk cache)."""
    return hashlib.sha256(json.dumps(camera.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


class ViewCache:
    """Contributions of cameras of one frozen cloud, computed once per camera.

    Args:
        gaussians: the scene's cloud (its device is where lists are computed and kept).
        cache_uri: optional folder (any storage URI) where lists are stored as
            ``<gaussians hash[:16]>/<camera hash>.npz`` and reused across runs.
        weight_share: see :meth:`VisibleView.from_contributions` (1: complete lists).
    """

    def __init__(self, gaussians: GaussianCloud, cache_uri: str | None = None, weight_share: float = 1.0) -> None:
        self.gaussians = gaussians
        self.cache_uri = cache_uri
        self.weight_share = float(weight_share)
        self._views: dict[str, VisibleView] = {}
        self._cloud_key: str | None = None

    def _disk_uri(self, key: str) -> str | None:
        if self.cache_uri is None:
            return None
        if self._cloud_key is None:
            self._cloud_key = self.gaussians.content_hash()[:16]
        return storage.join(self.cache_uri, self._cloud_key, f"{key}.npz")

    def get(self, camera: Camera) -> VisibleView:
        key = camera_key(camera)
        if key not in self._views:
            uri = self._disk_uri(key)
            c = None
            if uri is not None and storage.exists(uri):
                try:
                    c = Contributions.load(uri).to(self.gaussians.device)
                except FormatError:
                    c = None  # a damaged cache entry is recomputed and rewritten
                if c is not None and (
                    c.num_gaussians != len(self.gaussians) or (c.width, c.height) != (camera.width, camera.height)
                ):
                    c = None
            if c is None:
                c = contributions(self.gaussians, camera)
                if uri is not None:
                    c.save(uri)
            self._views[key] = VisibleView.from_contributions(c, self.weight_share)
        return self._views[key]

    def __len__(self) -> int:
        return len(self._views)
