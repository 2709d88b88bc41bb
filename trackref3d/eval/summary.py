"""Breakdowns of an :class:`~trackref3d.eval.referring.Evaluation` and its JSON report.

Every mean is over (view, query) pairs with non-empty ground truth; ``skipped`` counts the
pairs whose ground truth was empty. A cell with no evaluated pair has ``miou: null``.
"""

from __future__ import annotations

from collections.abc import Iterable

from trackref3d import __version__
from trackref3d.eval.base import PairResult, mean_iou
from trackref3d.eval.referring import Evaluation

REPORT_FORMAT = "trackref3d.eval"
REPORT_VERSION = 1


def cell(pairs: Iterable[PairResult], queries: int | None = None) -> dict:
    """``{"miou", "pairs", "skipped"}`` (and ``queries`` when given) of some pairs."""
    pairs = list(pairs)
    out = {"miou": mean_iou(pairs), "pairs": sum(not p.skipped for p in pairs), "skipped": sum(p.skipped for p in pairs)}
    if queries is not None:
        out["queries"] = queries
    return out


def _by(ev: Evaluation, key) -> dict[str, dict]:
    """``{key value: {"all": cell, group: cell, ...}}`` for the queries whose key is not None."""
    keys = list(dict.fromkeys(k for q in ev.queries if (k := key(q)) is not None))
    out: dict[str, dict] = {}
    for k in keys:
        pairs = [p for p in ev.pairs if key(ev.queries[p.query]) == k]
        row = {"all": cell(pairs)}
        for g in ev.groups:
            sub = [p for p in pairs if ev.queries[p.query].group == g]
            if sub:
                row[g] = cell(sub)
        out[k] = row
    return out


def summary(ev: Evaluation) -> dict:
    """Overall, per-group, per-category, per-target, per-view and per-query results."""
    groups = {}
    for g in ev.groups:
        n_queries = sum(q.group == g for q in ev.queries)
        groups[g] = cell((p for p in ev.pairs if ev.queries[p.query].group == g), n_queries)
    per_query = []
    for i, q in enumerate(ev.queries):
        c = cell(p for p in ev.pairs if p.query == i)
        per_query.append(
            {"id": q.label, "text": q.text, "group": q.group, "target": q.target or None, "category": q.category, **c}
        )
    return {
        "all": cell(ev.pairs, len(ev.queries)),
        "groups": groups,
        "by_category": _by(ev, lambda q: q.category),
        "by_target": _by(ev, lambda q: q.target or None),
        "by_view": {v: cell(p for p in ev.pairs if p.view_id == v) for v in ev.views},
        "queries": per_query,
    }


def report(ev: Evaluation) -> dict:
    """The JSON report: format header, protocol options, :func:`summary` and every pair."""
    return {
        "format": REPORT_FORMAT,
        "version": REPORT_VERSION,
        "trackref3d_version": __version__,
        "protocol": ev.protocol,
        "threshold": ev.threshold,
        **ev.meta,
        "views": list(ev.views),
        "summary": summary(ev),
        "pairs": [p.to_dict(ev.queries[p.query].label) for p in ev.pairs],
    }


def fmt(value: float | None, digits: int = 3) -> str:
    """A mIoU for tables: ``0.912``, or ``-`` when nothing was evaluated."""
    return "-" if value is None else f"{value:.{digits}f}"
