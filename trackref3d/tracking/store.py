"""Sparse per-track accumulated Gaussian supports (the state of :class:`GaussianIdTracker`).

Gaussians are addressed by a compact index ``0..G-1`` (the Gaussians that appear in any mask's
support). Per track ``k`` the store keeps, sorted by Gaussian, the ids ``g`` it has supported,
``sum_m s_m(g)`` over its masks and ``n_k(g)``, the number of its views in which g was visible;
its support is the mean ``b_k(g) = sum / n_k(g)``. An entry whose mean falls below ``prune_below``
once g has been visible in ``prune_after`` of the track's views is dropped: a Gaussian the
track's masks only graze (a dilated boundary, a merged neighbour once) would otherwise stay in
every long track, slowing each comparison while adding almost nothing to it; should it come
back, it re-enters with its exact count. It also keeps, as packed bits, the Gaussians the
track has **seen** (visible in at least one of its views), each view's visible Gaussians (to
count ``n_k(g)`` exactly when g first enters the track), and an inverted index Gaussian -> tracks
(so a view's masks are only compared with tracks they share Gaussians with). Memory: about
``(tracks + views) * G / 8`` bytes of bits plus 20 bytes per (track, supported Gaussian).
"""

from __future__ import annotations

import numpy as np


def bits(packed: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Bool: bit ``idx`` of each row of ``packed`` (``np.packbits(..., bitorder="little")`` rows);
    ``(len(idx),)`` for one row, ``(rows, len(idx))`` for a 2-d array."""
    return ((packed[..., idx >> 3] >> (idx & 7).astype(np.uint8)) & 1).astype(bool)


def count_bits(packed: np.ndarray, rows: list[int], idx: np.ndarray) -> np.ndarray:
    """float64 ``(len(idx),)``: in how many of ``rows`` of ``packed`` bit ``idx`` is set."""
    if not rows or not len(idx):
        return np.zeros(len(idx))
    sub = packed[np.asarray(rows)[:, None], (idx >> 3)[None, :]]
    return ((sub >> (idx & 7).astype(np.uint8)[None, :]) & 1).sum(0).astype(np.float64)


class SupportStore:
    """Accumulated supports of growing tracks over ``num_gaussians`` compact ids and ``num_views`` views."""

    def __init__(self, num_gaussians: int, num_views: int, *, prune_below: float = 0.0, prune_after: int = 4):
        self.num_gaussians = int(num_gaussians)
        self.prune_below = float(prune_below)
        self.prune_after = int(prune_after)
        self.nbytes = (self.num_gaussians + 7) // 8
        self.view_bits = np.zeros((num_views, self.nbytes), np.uint8)
        self.seen = np.zeros((8, self.nbytes), np.uint8)
        self.ids: list[np.ndarray] = []
        self.sums: list[np.ndarray] = []
        self.counts: list[np.ndarray] = []
        self.views: list[list[int]] = []
        self._visible = np.zeros(self.num_gaussians, bool)
        self._t = -1
        # inverted index: CSR (Gaussian -> tracks) built from all entries so far, plus pending entries
        self._indptr = np.zeros(self.num_gaussians + 1, np.int64)
        self._tracks = np.zeros(0, np.int64)
        self._pend_g: list[np.ndarray] = []
        self._pend_k: list[np.ndarray] = []
        self._pending = 0

    @property
    def n(self) -> int:
        return len(self.ids)

    # ---- views
    def set_view(self, t: int, visible: np.ndarray) -> None:
        """Start view ``t``; ``visible`` are the compact ids visible in it (sorted)."""
        self._visible[:] = False
        self._visible[visible] = True
        self.view_bits[t] = np.packbits(self._visible, bitorder="little")
        self._t = t

    def visible_now(self, ids: np.ndarray) -> np.ndarray:
        return self._visible[ids]

    # ---- tracks
    def new(self) -> int:
        if self.n == len(self.seen):
            self.seen = np.concatenate([self.seen, np.zeros_like(self.seen)])
        self.ids.append(np.zeros(0, np.int64))
        self.sums.append(np.zeros(0))
        self.counts.append(np.zeros(0))
        self.views.append([])
        return self.n - 1

    def mean(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(ids, b_k)``: the track's supported compact ids and its mean support there."""
        return self.ids[k], self.sums[k] / self.counts[k]

    def add(self, k: int, ids: np.ndarray, weights: np.ndarray) -> None:
        """Add a mask of the current view (compact ``ids``, unique and visible; ``weights`` its shares) to track ``k``."""
        t = self._t
        own = self.ids[k]
        self.counts[k] = self.counts[k] + self._visible[own]
        pos, hit = locate(own, ids)
        self.sums[k][pos[hit]] += weights[hit]
        new = ids[~hit]
        if len(new):
            count = 1.0 + count_bits(self.view_bits, self.views[k], new)
            self._insert(k, new, weights[~hit], np.broadcast_to(count, new.shape))
            self._pend_g.append(new)
            self._pend_k.append(np.full(len(new), k, np.int64))
            self._pending += len(new)
        self.seen[k] |= self.view_bits[t]
        self.views[k].append(t)
        if self.prune_below > 0:
            drop = (self.counts[k] >= self.prune_after) & (self.sums[k] < self.prune_below * self.counts[k])
            if drop.any():
                keep = ~drop
                self.ids[k], self.sums[k], self.counts[k] = self.ids[k][keep], self.sums[k][keep], self.counts[k][keep]

    def _insert(self, k: int, ids: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> None:
        all_ids = np.concatenate([self.ids[k], ids])
        order = np.argsort(all_ids, kind="stable")
        self.ids[k] = all_ids[order]
        self.sums[k] = np.concatenate([self.sums[k], sums])[order]
        self.counts[k] = np.concatenate([self.counts[k], counts])[order]

    def seen_by(self, k, ids: np.ndarray) -> np.ndarray:
        """Whether track ``k`` (or each of the tracks ``k``, an array: one row each) has seen ``ids``."""
        return bits(self.seen[k], ids)

    def absorb(self, k: int, other: int) -> None:
        """Merge track ``other`` into ``k``; ``other`` is emptied. In the views both hold (the caller keeps
        ``k``'s mask there and drops ``other``'s), ``n(g)`` counts the view once; ``other``'s shares of those
        views stay in the sums (the store does not keep single masks), a bias of at most one mask per
        shared view."""
        ka, kb = self.ids[k], self.ids[other]
        va, vb = self.views[k], self.views[other]
        shared = sorted(set(va).intersection(vb))
        pos, hit = locate(ka, kb)
        only_a = np.ones(len(ka), bool)
        only_a[pos[hit]] = False
        # n(g) over the union of views: each side's count plus the other side's views where g was visible
        self.counts[k] = self.counts[k] + count_bits(self.view_bits, vb, ka) * only_a
        self.counts[k][pos[hit]] += self.counts[other][hit]
        self.sums[k][pos[hit]] += self.sums[other][hit]
        extra = count_bits(self.view_bits, va, kb[~hit])
        self._insert(k, kb[~hit], self.sums[other][~hit], self.counts[other][~hit] + extra)
        if shared:  # both sides counted the shared views
            self.counts[k] = self.counts[k] - count_bits(self.view_bits, shared, self.ids[k])
        self.seen[k] |= self.seen[other]
        self.views[k] = sorted(set(va).union(vb))
        self.ids[other], self.sums[other], self.counts[other] = np.zeros(0, np.int64), np.zeros(0), np.zeros(0)
        self.views[other] = []
        self.seen[other] = 0

    # ---- inverted index
    def candidates(self, rows: list[tuple[np.ndarray, np.ndarray]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per mask ``(compact ids, weights)``: ``(tracks, shared)``, the sorted tracks that support at
        least one of its Gaussians and the mask's summed weight on those shared Gaussians."""
        if self._pending > max(4096, len(self._tracks) // 8):
            self._rebuild()
        pend_g = np.concatenate(self._pend_g) if self._pend_g else np.zeros(0, np.int64)
        pend_k = np.concatenate(self._pend_k) if self._pend_k else np.zeros(0, np.int64)
        self._pend_g, self._pend_k = ([pend_g], [pend_k]) if len(pend_g) else ([], [])
        if len(pend_g) and rows:
            near = np.isin(pend_g, np.concatenate([ids for ids, _ in rows]))
            pend_g, pend_k = pend_g[near], pend_k[near]
        if not rows:
            return []
        sizes = np.array([len(ids) for ids, _ in rows])
        ids, weights = np.concatenate([i for i, _ in rows]), np.concatenate([w for _, w in rows])
        mask = np.repeat(np.arange(len(rows)), sizes)
        found, owner, w = _expand(self._indptr[ids], self._indptr[ids + 1], self._tracks, mask, weights)
        if len(pend_g):  # pending entries (g, k): every mask entry holding g
            order = np.argsort(ids, kind="stable")
            lo, hi = np.searchsorted(ids[order], pend_g, "left"), np.searchsorted(ids[order], pend_g, "right")
            entry, k_rep, _ = _expand(lo, hi, order, pend_k, np.zeros(len(pend_k)))
            found, owner, w = np.r_[found, k_rep], np.r_[owner, mask[entry]], np.r_[w, weights[entry]]
        key, inverse = np.unique(owner * (self.n + 1) + found, return_inverse=True)
        shared = np.bincount(inverse.reshape(-1), weights=w, minlength=len(key))
        cuts = np.searchsorted(key // (self.n + 1), np.arange(len(rows) + 1))
        return [(key[a:b] % (self.n + 1), shared[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]

    def _rebuild(self) -> None:
        g = np.concatenate(self.ids) if self.ids else np.zeros(0, np.int64)
        k = np.repeat(np.arange(self.n), [len(i) for i in self.ids])
        order = np.argsort(g, kind="stable")
        self._tracks = k[order]
        self._indptr = np.concatenate([[0], np.cumsum(np.bincount(g, minlength=self.num_gaussians))])
        self._pend_g, self._pend_k, self._pending = [], [], 0


def _expand(starts: np.ndarray, stops: np.ndarray, values: np.ndarray, tag: np.ndarray, weights: np.ndarray):
    """For ranges ``[starts[i], stops[i])`` of ``values``: the values in them, and ``tag[i]`` and
    ``weights[i]`` repeated alongside (CSR row expansion)."""
    lens = stops - starts
    idx = np.repeat(starts - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))
    return values[idx], np.repeat(tag, lens), np.repeat(weights, lens)


def sorted_unique(values: np.ndarray) -> np.ndarray:
    """The sorted distinct values of an int array (``np.unique`` without its hashing overhead on small arrays)."""
    v = np.sort(values)
    return v[np.r_[True, v[1:] != v[:-1]]] if len(v) else v


def locate(sorted_ids: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pos, hit)``: where each of ``ids`` sits in ``sorted_ids`` and whether it is there."""
    pos = np.searchsorted(sorted_ids, ids)
    if not len(sorted_ids):
        return pos, np.zeros(len(ids), bool)
    return pos, sorted_ids[np.minimum(pos, len(sorted_ids) - 1)] == ids
