"""Gaussian-ID association: masks of any two views compared through the Gaussians that render
into them (ARCHITECTURE.md, "Gaussian-ID association").

The rules, with ``s_m`` a mask's support (:mod:`trackref3d.tracking.supports`, shares in [0, 1]
over the view's visible Gaussians) and ``V_t`` the Gaussians visible in view ``t``:

1. **Accumulated support.** A track ``k`` keeps, per Gaussian g, the sum of its masks' supports
   and the number ``n_k(g)`` of its views in which g was visible. Its support is the mean over
   those views, ``b_k(g) = sum s_m(g) / n_k(g)``: a Gaussian hidden in some of the track's views
   is not diluted by them. g is **seen** by the track when ``n_k(g) > 0``.
2. **Similarity** of mask m (view t) and track k: a weighted Jaccard index restricted to the
   Gaussians visible in both, i.e. ``D = V_t`` intersected with those seen by k:
   ``J = sum_D min(s_m, b_k) / sum_D max(s_m, b_k)``. Parts of the object hidden or out of frame
   in either view do not count against the match, so any two views compare (re-entry after an
   occlusion or after leaving the frame keeps the identity). When less than ``min_common`` of
   the mask's support mass lies in ``D`` (the track never saw most of what the mask shows), the
   evidence is too thin and ``J = 0``.
3. **Assignment.** Views are taken in capture order; first, **duplicates** are set aside: a mask
   whose support has ``J >= duplicate_threshold`` with a mask of the same view that scores higher
   (then: has the lower det_id) and is kept stays :data:`UNTRACKED` (detectors box one object twice,
   and a merge gives two objects' detections the same mask; matched alone, the twin would open a
   second track of the object that then co-occurs with the first, so rule 4 could never join them).
   Then each view's masks are matched against every open track (not only the previous view's)
   by the Hungarian algorithm (:func:`scipy.optimize.linear_sum_assignment`) on ``J``, pairs with
   ``J >= match_threshold`` kept: at most one mask per track per view. An unmatched mask that lies
   **within** a track matched in the same view, ``sum_D min(s_m, b_k) / sum_D s_m >= part_threshold``
   (the share of the mask's own mass the track explains; a part of the object, or a second box on
   it, scores near 1 however small it is, where ``J`` is small), stays :data:`UNTRACKED` as well:
   opened, it would become a second track of the object that co-occurs with the first. A mask
   that **spans two tracks** is not matched and stays :data:`UNTRACKED` too: the second of the
   two tracks explaining most of its mass (``sum min(s_m, b_k) / sum s_m`` over the mask's
   Gaussians) adds at least ``merged_share`` of it that the first does not, and the two were seen
   together in more than ``merge_overlap`` views (two objects, not two fragments of one that rule
   4 may still merge). It is a detector's merge of two objects: in whichever track it went it
   would be a detection of one object in the other's track (the longer the capture, the more
   objects have one) and put the other's Gaussians into the track's support. Other unmatched
   masks open tracks; masks with an empty support (empty masks, or masks over pixels no Gaussian
   renders) stay :data:`UNTRACKED`.
   Only tracks a mask shares Gaussians with can score ``J > 0``: candidates come from an inverted
   index (Gaussian -> tracks), those the bound ``J <= shared / (min_common * mask mass)`` rules
   out are skipped, and at most ``max_candidates`` (those sharing the most weight) are compared.
4. **Merging.** Tracks that co-occur in at most ``merge_overlap`` views and whose accumulated
   supports agree (the same ``J`` between ``b_k`` and ``b_l`` on the Gaussians both have seen,
   ``>= merge_threshold``, with at least ``min_common`` of each support's mass in that common
   domain) are merged, most similar pairs first, repeated until nothing merges. In a view both
   held, the longer track's mask stays and the shorter one's becomes :data:`UNTRACKED` (one mask
   per track per view). One shared view, a second mask of the object that took the other track,
   would otherwise keep two fragments of one object apart for good, and the longer the capture
   the likelier such a view is; two different objects' supports do not agree, however rarely
   they share a view.

Each track reports its support (Gaussian ids and ``b_k`` above ``min_support``), its centroid
(support-weighted mean of the Gaussian means) and its extent (weighted 5th to 95th percentile
per axis). The state is sparse (:mod:`~trackref3d.tracking.store`): time and memory grow with
the number of masks and the size of their supports, not with tracks x Gaussians.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Mapping, Sequence

import numpy as np
from scipy import sparse
from scipy.optimize import linear_sum_assignment

from trackref3d.perception.records import ViewDetections
from trackref3d.tracking.records import UNTRACKED, GaussianSupport, TrackSet, support_geometry
from trackref3d.tracking.store import SupportStore, locate, sorted_unique
from trackref3d.tracking.supports import MIN_VISIBLE, MIN_WEIGHT, ViewSupports, iter_scene_supports

_INFEASIBLE = 1e6


def _optional_share(name: str, value: float | None, high: float) -> float | None:
    """``value`` as a float in (0, ``high``], or None; ValueError naming the parameter otherwise."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) <= high:
        raise ValueError(f"GaussianIdTracker: {name} must be in (0, {high:g}] or None, got {value!r}")
    return float(value)


class GaussianIdTracker:
    """Associate masks across views through their Gaussian supports (module docstring).

    Args:
        match_threshold: least similarity ``J`` (weighted Jaccard, 0..1) for a mask to join a
            track; a pair must also share a Gaussian (``J > 0``).
        merge_threshold: least ``J`` between two never co-occurring tracks to merge them.
        min_common: least share of a support's mass that must lie on Gaussians both sides have
            seen for a comparison to count (0..1).
        min_support: track support entries (mean share) below this are left out of the reported
            support, centroid and extent.
        merge: run the merge pass (rule 4).
        duplicate_threshold: least ``J`` between two masks of one view for the lower-scored one to be
            a duplicate (rule 3); None keeps every mask.
        part_threshold: least share of an unmatched mask's mass within a track matched in the same
            view for the mask to be a part of that object, left untracked (rule 3); None: no part rule.
        merge_overlap: most views two tracks may both hold and still merge (rule 4); 0: only tracks
            that never co-occur.
        merged_share: least share of a mask's mass that a second track must explain beyond the first
            for the mask to span two tracks, left untracked (rule 3); None: no such rule.
        max_candidates: each mask is compared with at most this many tracks: those it shares the most
            weight with (a bound on the work per mask when many tracks, e.g. of false positives,
            overlap; the true track shares the most in practice).
        prune_below: a track forgets a Gaussian whose mean support is below this once it has been
            visible in 4 of the track's views (:mod:`~trackref3d.tracking.store`); 0 keeps everything.
    """

    def __init__(
        self,
        *,
        match_threshold: float = 0.3,
        merge_threshold: float = 0.4,
        min_common: float = 0.3,
        min_support: float = 0.5,
        merge: bool = True,
        max_candidates: int = 8,
        prune_below: float = 0.05,
        duplicate_threshold: float | None = 0.9,
        part_threshold: float | None = 0.8,
        merge_overlap: int = 2,
        merged_share: float | None = 0.2,
    ):
        for name, value in (
            ("match_threshold", match_threshold),
            ("merge_threshold", merge_threshold),
            ("min_common", min_common),
            ("min_support", min_support),
            ("prune_below", prune_below),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"GaussianIdTracker: {name} must be a number in [0, 1], got {value!r}")
        self.match_threshold = float(match_threshold)
        self.merge_threshold = float(merge_threshold)
        self.min_common = float(min_common)
        self.min_support = float(min_support)
        self.merge = bool(merge)
        self.prune_below = float(prune_below)
        if isinstance(max_candidates, bool) or not isinstance(max_candidates, int) or max_candidates < 1:
            raise ValueError(f"GaussianIdTracker: max_candidates must be a positive integer, got {max_candidates!r}")
        self.max_candidates = max_candidates
        self.duplicate_threshold = _optional_share("duplicate_threshold", duplicate_threshold, 1.0)
        self.part_threshold = _optional_share("part_threshold", part_threshold, 1.0)
        if isinstance(merge_overlap, bool) or not isinstance(merge_overlap, int) or merge_overlap < 0:
            raise ValueError(f"GaussianIdTracker: merge_overlap must be a non-negative integer, got {merge_overlap!r}")
        self.merge_overlap = merge_overlap
        self.merged_share = _optional_share("merged_share", merged_share, 0.5)

    def params(self) -> dict:
        return {
            "match_threshold": self.match_threshold,
            "merge_threshold": self.merge_threshold,
            "min_common": self.min_common,
            "min_support": self.min_support,
            "merge": self.merge,
            "max_candidates": self.max_candidates,
            "prune_below": self.prune_below,
            "duplicate_threshold": self.duplicate_threshold,
            "part_threshold": self.part_threshold,
            "merge_overlap": self.merge_overlap,
            "merged_share": self.merged_share,
        }

    # ---- entry points
    def track_scene(
        self,
        scene,
        detections: Mapping[str, ViewDetections],
        *,
        min_weight: float = MIN_WEIGHT,
        min_visible: float = MIN_VISIBLE,
        support_size: int | None = None,
        support_method: str = "auto",
        supports: Callable[[str], ViewSupports] | None = None,
        progress=None,
    ) -> TrackSet:
        """Compute the supports of every view with detections from ``scene`` (a Scene with Gaussians;
        :func:`~trackref3d.tracking.supports.iter_scene_supports`, at the working resolution ``support_size``,
        the long side in pixels, None: full; ``support_method``: its ``method``) and track them, each
        view's supports as the tracker reaches the view: memory holds one view's, not the scene's.

        ``supports``, when given, is asked for each such view's supports instead (``supports(view_id)``,
        in capture order, each view once: e.g. a reader of supports computed elsewhere with the same
        settings); ``progress(done, total)`` is called after each view either way."""
        view_ids = [v.view_id for v in scene.views]
        _check_views(view_ids, detections)
        needed = [v for v in view_ids if v in detections and len(detections[v])]  # other views hold no masks
        if supports is None:
            computed = iter_scene_supports(
                scene,
                detections,
                min_weight=min_weight,
                min_visible=min_visible,
                view_ids=needed,
                support_size=support_size,
                method=support_method,
                progress=progress,
            )
        else:
            given = supports
            computed = (_reported(vid, given(vid), i + 1, len(needed), progress) for i, vid in enumerate(needed))
        timer = {"supports_s": 0.0}

        def streamed() -> Iterator[tuple[str, list, np.ndarray]]:
            # Each view's supports are computed (or read) when the tracker reaches it and dropped
            # after it, so memory holds the tracker's state and one view, not every view's supports.
            for vid in view_ids:
                sup = None
                if vid in needed:
                    t = time.perf_counter()
                    sup = next(computed)
                    timer["supports_s"] += time.perf_counter() - t
                yield _view_input(vid, detections.get(vid), sup)

        # Compact ids over every Gaussian: the union of the views' visible ones is known only at the end.
        compact = np.arange(len(scene.gaussians), dtype=np.int64)
        out = self._track_views(view_ids, detections, streamed(), compact, scene.gaussians.means.detach().cpu().numpy())
        out.stats["supports_s"] = round(timer["supports_s"], 6)
        out.stats["seconds"] = round(out.stats["seconds"] - timer["supports_s"], 6)
        return out

    def track(
        self,
        view_ids: Sequence[str],
        detections: Mapping[str, ViewDetections],
        supports: Mapping[str, ViewSupports],
        *,
        means: np.ndarray | None = None,
    ) -> TrackSet:
        """Tracks of ``detections`` given each view's :class:`ViewSupports`.

        Args:
            view_ids: every view, in capture order.
            detections: view id -> detections (views missing here, or without detections, hold no masks).
            supports: view id -> supports of that view's detections (one per detection) and its
                visible Gaussians; needed for every view with detections.
            means: optional (N, 3) Gaussian means (world units) for each track's centroid and extent.
        """
        view_ids = [str(v) for v in view_ids]
        _check_views(view_ids, detections)
        views = [_view_input(vid, detections.get(vid), supports.get(vid)) for vid in view_ids]
        compact = np.unique(np.concatenate([ids for _, masks, _ in views for ids, _ in masks] + [np.zeros(0, np.int64)]))
        return self._track_views(view_ids, detections, iter(views), compact, means)

    def _track_views(
        self,
        view_ids: list[str],
        detections: Mapping[str, ViewDetections],
        views: Iterator[tuple[str, list, np.ndarray]],
        compact: np.ndarray,
        means: np.ndarray | None,
    ) -> TrackSet:
        """Rules 1-4 over ``views`` (``(view_id, [(ids, shares) per detection], visible ids)`` in
        capture order, one per view id); ``compact``: sorted Gaussian ids holding every masked one."""
        t0 = time.perf_counter()
        store = SupportStore(len(compact), len(view_ids), prune_below=self.prune_below)
        assignment = {vid: np.full(len(detections[vid]) if vid in detections else 0, UNTRACKED, np.int64) for vid in view_ids}
        empty = duplicates = parts = merged_masks = 0
        for t, (vid, masks, visible) in enumerate(views):
            if not masks:
                continue
            pos, hit = locate(compact, visible)
            store.set_view(t, pos[hit])
            live = [i for i, (ids, _) in enumerate(masks) if len(ids)]
            empty += len(masks) - len(live)
            if self.duplicate_threshold is not None and len(live) > 1:
                kept = _without_duplicates(masks, live, detections[vid].scores, self.duplicate_threshold)
                duplicates += len(live) - len(kept)
                live = kept
            rows = [(np.searchsorted(compact, masks[i][0]), masks[i][1].astype(np.float64)) for i in live]
            pairs, part_rows, spanning = self._match(store, rows) if store.n else ([], set(), set())
            matched = dict(pairs)
            parts += len(part_rows)
            merged_masks += len(spanning)
            for r, (ids, w) in enumerate(rows):
                if r in part_rows or r in spanning:
                    continue
                k = matched[r] if r in matched else store.new()
                store.add(k, ids, w)
                assignment[vid][live[r]] = k
        opened = store.n
        groups, dropped = self._merge(store) if self.merge and store.n > 1 else (list(range(store.n)), [])
        for t, k in dropped:  # the weaker side's mask of a view two merged tracks both held
            a = assignment[view_ids[t]]
            a[a == k] = UNTRACKED
        stats = {
            "opened": opened,
            "merged": opened - len(set(groups)),
            "empty_supports": empty,
            "duplicates": duplicates,
            "parts": parts,
            "merged_masks": merged_masks,
            "merge_dropped": len(dropped),
        }
        out = self._finish(view_ids, assignment, store, groups, compact, means)
        out.stats.update(stats, seconds=time.perf_counter() - t0, params=self.params())
        return out

    # ---- rules 2-3
    def _similarity(
        self, store: SupportStore, rows: list[tuple[np.ndarray, np.ndarray]]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(sim, within, spanning, tracks)``: (M, C) weighted Jaccard of each mask (compact ids, shares;
        current view) against the C tracks that share a Gaussian with any of them (0 where they share
        none); (M, C) the share of the mask's mass on the common domain that lies within the track's
        support, ``sum_D min(s_m, b_k) / sum_D s_m`` (1 for a mask of a part of the track's object); and
        bool (M,), whether the mask spans two tracks (rule 3's merged masks)."""
        # J <= shared / mass_a and mass_a >= min_common * total_a is required: tracks on which the mask
        # puts less than match_threshold * min_common of its weight cannot match and are not compared;
        # of the others, the max_candidates with the most shared weight are.
        cands = []
        for (_, a), (ks, shared) in zip(rows, store.candidates(rows)):
            ok = np.flatnonzero(shared >= self.match_threshold * self.min_common * a.sum())
            if len(ok) > self.max_candidates:
                ok = ok[np.lexsort((ks[ok], -shared[ok]))[: self.max_candidates]]
            cands.append(np.sort(ks[ok]))
        tracks = sorted_unique(np.concatenate(cands + [np.zeros(0, np.int64)]))
        sim = np.zeros((len(rows), len(tracks)))
        within = np.zeros((len(rows), len(tracks)))
        spanning = np.zeros(len(rows), bool)
        if not len(tracks):
            return sim, within, spanning, tracks
        # the candidate tracks' mean supports and seen bits on the view's masked Gaussians, densely
        union = sorted_unique(np.concatenate([ids for ids, _ in rows]))
        parts = [store.mean(k) for k in tracks.tolist()]
        ids_cat = np.concatenate([ids for ids, _ in parts])
        b_cat = np.concatenate([b for _, b in parts])
        row = np.repeat(np.arange(len(tracks)), [len(ids) for ids, _ in parts])
        mass_b = np.bincount(row, weights=b_cat * store.visible_now(ids_cat), minlength=len(tracks))
        b = np.zeros((len(tracks), len(union)))
        pos, hit = locate(union, ids_cat)
        b[row[hit], pos[hit]] = b_cat[hit]
        seen = store.seen_by(tracks, union)
        for r, ((ids, a), ks) in enumerate(zip(rows, cands)):
            if not len(ks):
                continue
            j, p = np.searchsorted(tracks, ks), np.searchsorted(union, ids)
            grid = np.ix_(j, p)
            num = np.minimum(a[None, :], b[grid]).sum(1)
            mass_a = (seen[grid] * a[None, :]).sum(1)
            den = mass_a + mass_b[j] - num
            ok = (num > 0) & (den > 0) & (mass_a >= self.min_common * a.sum())
            sim[r, j] = np.where(ok, num / np.where(den > 0, den, 1.0), 0.0)
            within[r, j] = np.where(ok, num / np.where(mass_a > 0, mass_a, 1.0), 0.0)
            if self.merged_share is not None and len(j) > 1:
                # the two tracks holding most of the mask: does the second explain mass the first does not?
                inside = num / a.sum()
                first, second = np.argsort(-inside, kind="stable")[:2]
                if inside[second] >= self.merged_share and self._distinct(store, int(ks[first]), int(ks[second])):
                    both = np.minimum(a, np.maximum(b[j[first], p], b[j[second], p])).sum() / a.sum()
                    spanning[r] = both - inside[first] >= self.merged_share
        return sim, within, spanning, tracks

    def _distinct(self, store: SupportStore, k: int, other: int) -> bool:
        """Whether tracks ``k`` and ``other`` are two objects: seen together in more views than a merge
        allows (two fragments of one object, which could still merge, are not)."""
        return len(set(store.views[k]).intersection(store.views[other])) > self.merge_overlap

    def _match(self, store: SupportStore, rows) -> tuple[list[tuple[int, int]], set[int], set[int]]:
        """``(pairs, parts, spanning)``: the (mask row, track) pairs of rule 3, the unmatched rows that are
        parts of an object matched in this view (empty without ``part_threshold``) and the rows of masks
        spanning two tracks (empty without ``merged_share``), neither matched."""
        sim, within, spans, tracks = self._similarity(store, rows)
        if not len(tracks):
            return [], set(), set()
        spanning = set(np.flatnonzero(spans).tolist())
        ok = (sim >= self.match_threshold) & (sim > 0) & ~spans[:, None]
        r, c = linear_sum_assignment(np.where(ok, 1.0 - sim, _INFEASIBLE))
        pairs = [(int(i), int(j)) for i, j in zip(r, c) if ok[i, j]]
        parts: set[int] = set()
        if self.part_threshold is not None and pairs:
            taken = np.zeros(len(tracks), bool)
            taken[[j for _, j in pairs]] = True
            rows_matched = {i for i, _ in pairs}
            parts = {
                i
                for i in range(len(rows))
                if i not in rows_matched and i not in spanning and (within[i, taken] >= self.part_threshold).any()
            }
        return [(i, int(tracks[j])) for i, j in pairs], parts, spanning

    # ---- rule 4
    def _merge(self, store: SupportStore) -> tuple[list[int], list[tuple[int, int]]]:
        """``(groups, dropped)``: the group of each track (the index of the track it was merged into, or
        its own) after merging, and the ``(view index, track)`` members left out: where two merged tracks
        both held a mask of a view, the shorter track's (it was the worse match there; rule 4)."""
        group = np.arange(store.n)
        # per group, the original track holding its mask in each view
        holder: dict[int, dict[int, int]] = {k: dict.fromkeys(store.views[k], k) for k in range(store.n)}
        dropped: list[tuple[int, int]] = []
        while True:
            merged_now: set[int] = set()
            for _, k, other in self._merge_candidates(store):
                if k in merged_now or other in merged_now or not self._may_merge(store.views[k], store.views[other]):
                    continue
                if len(store.views[other]) > len(store.views[k]):
                    k, other = other, k
                for t in set(store.views[k]).intersection(store.views[other]):
                    dropped.append((t, holder[other].pop(t)))
                store.absorb(k, other)
                holder[k].update(holder.pop(other))
                group[group == other] = k
                merged_now.update((k, other))
            if not merged_now:
                return group.tolist(), sorted(dropped)

    def _may_merge(self, a: list[int], b: list[int]) -> bool:
        """Whether two tracks' view lists share at most ``merge_overlap`` views."""
        return len(set(a).intersection(b)) <= self.merge_overlap

    def _merge_candidates(self, store: SupportStore) -> list[tuple[float, int, int]]:
        """Pairs of tracks sharing at most ``merge_overlap`` views with ``J >= merge_threshold``, most similar first."""
        alive = [k for k in range(store.n) if len(store.ids[k])]
        if len(alive) < 2:
            return []
        lens = [len(store.ids[k]) for k in alive]
        presence = sparse.csr_matrix(
            (np.ones(sum(lens)), np.concatenate([store.ids[k] for k in alive]), np.concatenate([[0], np.cumsum(lens)])),
            shape=(len(alive), store.num_gaussians),
        )
        shared = sparse.triu(presence @ presence.T, k=1).tocoo()
        means = {k: store.mean(k) for k in alive}
        total = {k: float(means[k][1].sum()) for k in alive}
        tau, mc = self.merge_threshold, self.min_common
        out = []
        for i, j, n_shared in zip(shared.row, shared.col, shared.data):
            k, other = alive[i], alive[j]
            # sum_min <= shared count (shares <= 1), and J >= tau with both common masses >= mc * total needs
            # sum_min >= tau * mc * (total_k + total_other) / (1 + tau): skip pairs that cannot reach it
            if n_shared < tau * mc * (total[k] + total[other]) / (1 + tau) or not self._may_merge(
                store.views[k], store.views[other]
            ):
                continue
            sim = self._pair_similarity(store, k, other, means[k], means[other])
            if sim >= tau and sim > 0:
                out.append((sim, k, other))
        out.sort(key=lambda x: (-x[0], x[1], x[2]))
        return out

    def _pair_similarity(self, store: SupportStore, k: int, other: int, mk, mo) -> float:
        (ids_k, b_k), (ids_o, b_o) = mk, mo
        common_k = b_k[store.seen_by(other, ids_k)].sum()  # k's support on Gaussians the other track has seen
        common_o = b_o[store.seen_by(k, ids_o)].sum()
        if common_k < self.min_common * b_k.sum() or common_o < self.min_common * b_o.sum():
            return 0.0
        pos, hit = locate(ids_k, ids_o)
        num = float(np.minimum(b_o[hit], b_k[pos[hit]]).sum())
        den = common_k + common_o - num
        return num / den if den > 0 else 0.0

    # ---- output
    def _finish(self, view_ids, assignment, store: SupportStore, groups, compact, means) -> TrackSet:
        renumber: dict[int, int] = {}
        for vid in view_ids:  # ids in order of first appearance (capture order, then det id)
            for k in assignment[vid]:
                if k != UNTRACKED and groups[k] not in renumber:
                    renumber[groups[k]] = len(renumber)
        final = {
            vid: np.array([renumber[groups[k]] if k != UNTRACKED else UNTRACKED for k in a], np.int64)
            for vid, a in assignment.items()
        }
        fields = {}
        for g, tid in renumber.items():
            ids, b = store.mean(g)
            keep = b >= max(self.min_support, 1e-12)
            support = GaussianSupport(compact[ids[keep]], b[keep])
            centroid, extent = support_geometry(means, support) if means is not None else (None, None)
            fields[tid] = {"support": support, "centroid": centroid, "extent": extent}
        return TrackSet.from_assignment(view_ids, final, "gaussian", fields)


def _check_views(view_ids: Sequence[str], detections: Mapping[str, ViewDetections]) -> None:
    if len(set(view_ids)) != len(view_ids):
        raise ValueError("view_ids must be unique")
    known = set(view_ids)
    unknown = [v for v in detections if v not in known]
    if unknown:
        raise ValueError(f"detections of views the scene lacks: {sorted(unknown)[:5]}")


def _without_duplicates(masks, live: list[int], scores, threshold: float) -> list[int]:
    """``live`` (indices into ``masks``, each ``(ids, shares)`` of one view) less the duplicates of rule 3:
    in order of score (high first, then index), a mask is kept unless its weighted Jaccard index with
    a kept mask is at least ``threshold``. Returns the kept indices in their original order."""
    mass = np.array([float(masks[i][1].sum()) for i in live])
    # J <= min(mass) / max(mass): only masks of similar mass can be twins (most views have none)
    lo, hi = np.minimum.outer(mass, mass), np.maximum.outer(mass, mass)
    close = lo >= threshold * hi
    np.fill_diagonal(close, False)
    if not close.any():
        return list(live)
    union = sorted_unique(np.concatenate([masks[i][0] for i in live]))
    dense = np.zeros((len(live), len(union)))
    for r, i in enumerate(live):
        dense[r, np.searchsorted(union, masks[i][0])] = masks[i][1]
    order = sorted(range(len(live)), key=lambda r: (-float(scores[live[r]]), live[r]))
    kept: list[int] = []
    for r in order:
        twins = [k for k in kept if close[r, k]]
        if twins:
            num = np.minimum(dense[twins], dense[r]).sum(1)
            den = np.maximum(dense[twins], dense[r]).sum(1)
            if (num >= threshold * den).any():
                continue
        kept.append(r)
    return sorted(live[r] for r in kept)


def _reported(vid: str, sup: ViewSupports, done: int, total: int, progress) -> ViewSupports:
    """``sup``, given for view ``vid``, after telling ``progress``; ValueError when it is another view's."""
    if sup.view_id != vid:
        raise ValueError(f"view {vid!r}: the supports given are those of view {sup.view_id!r}")
    if progress is not None:
        progress(done, total)
    return sup


def _view_input(vid: str, det: ViewDetections | None, sup: ViewSupports | None) -> tuple[str, list, np.ndarray]:
    """One view's ``(view_id, [(ids, shares) per detection], visible ids)``, checked against its detections."""
    n = len(det) if det is not None else 0
    if n and sup is None:
        raise ValueError(f"view {vid!r}: {n} detections but no supports")
    if sup is not None and len(sup) != n:
        raise ValueError(f"view {vid!r}: {n} detections but {len(sup)} supports")
    masks = [(s.ids, s.weights) for s in sup.supports] if sup is not None else []
    visible = sup.visible.ids if sup is not None else np.zeros(0, np.int64)
    if masks:
        every = np.concatenate([ids for ids, _ in masks])
        if len(every) and not np.isin(every, visible).all():
            raise ValueError(f"view {vid!r}: a mask's support holds Gaussians that are not visible in the view")
    return vid, masks, visible
