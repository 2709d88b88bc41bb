"""Referring expressions: for each object, descriptions that are true of it and of no other object.

The engine works on plain facts (:class:`~trackref3d.language.predicates.ObjectFacts`: category,
colour, bounding-box centre and size in the canonical scene frame), so it serves both SynthRef's
ground truth and the geometry describer of the consensus on tracks. It is a small predicate engine:

1. For each object it builds candidate *logical forms*, conjunctions of clauses
   (:class:`~trackref3d.language.predicates.Clause`): category; colour + category; size or position
   superlatives within the category ("the largest mug", "the left mug" of two); superlatives over
   all objects ("the tallest object"); a relation to one of its nearest nameable neighbours ("next
   to", "left of", "in front of", "on", "larger than"); "between A and B"; a place on the table;
   "the mug closest to the bowl"; and combinations of two modifiers.
2. A form is kept for object o only if o satisfies every clause strictly and every other object
   fails at least one clause even loosely (:meth:`~trackref3d.language.predicates.Layout.is_unique`).
   Other objects are named only by a unique mention ("the bowl", else "the blue bowl"); a relation
   whose reference cannot be named so is not said.
3. Each kept form is worded by the templates of a style (:mod:`trackref3d.language.phrasing`);
   texts are picked round-robin over the kinds (:data:`KINDS`), then over forms, then over
   template variants, up to ``max_per_object``, and returned short to long (words, characters,
   then alphabetically). A text that two objects could both receive is dropped for both; in the
   ``paraphrase`` style every text that the ``main`` style could produce for the scene is dropped,
   so the two sets never share a string.

Everything is deterministic and independent of the order of the input objects.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from itertools import combinations
from typing import Any

from trackref3d.language.phrasing import STYLES, Phrasing
from trackref3d.language.predicates import (
    COMPARISONS,
    DIRECTIONS,
    EDGES,
    POSITION_MEASURES,
    REGIONS,
    SIZE_MEASURES,
    Clause,
    Layout,
    Mention,
    ObjectFacts,
    Thresholds,
)

__all__ = ["KINDS", "ObjectFacts", "ReferringExpression", "Thresholds", "referring_expressions", "referring_records"]

# Kinds of expressions, in the order the selection visits them.
KINDS = (
    "category",
    "color",
    "size",
    "position",
    "relation",
    "table",
    "superlative",
    "closest",
    "between",
    "comparison",
    "combination",
)
MAX_COMBINATIONS = 8  # combination forms kept per object: those adding disambiguation, then those ending on the table

Head = tuple[str, str | None]  # (category, colour or None): how the described object itself is named


@dataclass(frozen=True)
class ReferringExpression:
    """One description of one object, with its meaning.

    Attributes:
        text: the description (``"the red mug to the left of the book"``).
        kind: one of :data:`KINDS`.
        target: id of the object it describes.
        clauses: its logical form, a conjunction of clauses that ``target`` alone satisfies.
    """

    text: str
    kind: str
    target: int
    clauses: tuple[Clause, ...]

    @property
    def references(self) -> tuple[int, ...]:
        """Ids of the other objects the text names, in order of appearance."""
        return tuple(dict.fromkeys(m.id for c in self.clauses for m in c.references))


@dataclass(frozen=True)
class _Form:
    """A logical form kept for a target, and how to word it: ``spec[0]`` names a
    :class:`~trackref3d.language.phrasing.Phrasing` method, the rest are its arguments."""

    kind: str
    clauses: tuple[Clause, ...]
    spec: tuple


def _head_clauses(head: Head) -> tuple[Clause, ...]:
    category, color = head
    return (Clause("category", category),) + ((Clause("color", color),) if color else ())


def _forms(lay: Layout, o: ObjectFacts, max_references: int) -> list[_Form]:
    """Every logical form that picks out ``o`` alone; within a kind, the preferred first (nearer
    references, the bare category before colour + category)."""
    forms: list[_Form] = []
    unique = lay.is_unique

    def add(kind: str, clauses: tuple[Clause, ...], spec: tuple) -> None:
        if unique(o.id, clauses):
            forms.append(_Form(kind, clauses, spec))

    said_color = o.color if o.color and o.color != o.category else None  # never "the orange orange"
    heads: list[Head] = [(o.category, None)] + ([(o.category, said_color)] if said_color else [])
    n_cat = lay.count(o.category, None)
    domains = [h for h in heads if h[1] is None or 2 <= lay.count(*h) < n_cat]
    if len(lay.objects) == 1:
        add("category", (), ("anything",))
    add("category", _head_clauses(heads[0]), ("category", o.category))
    if said_color:
        add("color", _head_clauses(heads[1]), ("colored", o.category, said_color))
    if o.color:
        add("color", (Clause("color", o.color),), ("color_only", o.color))
    for kind, measures in (("size", SIZE_MEASURES), ("position", POSITION_MEASURES)):
        for dom in domains:
            for measure in measures:
                add(
                    kind,
                    _head_clauses(dom) + (Clause("extreme", measure, domain=dom),),
                    ("extreme", measure, dom, lay.count(*dom)),
                )

    refs = [(z, m) for z in lay.neighbours(o) if (m := lay.mention(z)) is not None]
    near = refs[:max_references]

    def holding(predicates: Iterable[str], ref_list: Sequence[tuple[ObjectFacts, Mention]]) -> list[Clause]:
        clauses = [Clause(p, references=(m,)) for _, m in ref_list for p in predicates]
        return [c for c in clauses if lay.holds(c, o.id)]

    relations = holding(DIRECTIONS + ("next_to", "on_top_of"), near)
    comparisons = holding(COMPARISONS, near)
    pairs = [Clause("between", references=(a[1], b[1])) for a, b in combinations(refs[: max_references + 1], 2)]
    betweens = [c for c in pairs if lay.holds(c, o.id)]
    places = [Clause("table_region", r) for r in REGIONS] + [Clause("table_edge", e) for e in EDGES]
    places = [c for c in places if lay.holds(c, o.id)]

    def add_modified(kind: str, modifiers: list[Clause]) -> None:
        for head in heads:
            for c in modifiers:
                add(kind, _head_clauses(head) + (c,), ("with_modifiers", head, (c,)))

    add_modified("relation", relations)
    add_modified("table", places)
    dom_all: tuple[str | None, str | None] = (None, None)
    if len(lay.objects) >= 2:
        for measure in SIZE_MEASURES + POSITION_MEASURES:
            add("superlative", (Clause("extreme", measure, domain=dom_all),), ("extreme", measure, dom_all, len(lay.objects)))
    for _, m in near:
        for dom in domains:
            for pred in ("closest_to", "farthest_from"):
                add("closest", _head_clauses(dom) + (Clause(pred, references=(m,), domain=dom),), ("closest", pred, dom, m))
    add_modified("between", betweens)
    add_modified("comparison", comparisons)

    ranked: list[tuple[tuple[int, int, int], _Form]] = []
    pool = relations + betweens + places
    for head in heads:
        hc = _head_clauses(head)
        for c1, c2 in combinations(pool, 2):
            if c1.predicate == c2.predicate or {m.id for m in c1.references} & {m.id for m in c2.references}:
                continue  # "behind the bottle, behind the mug", "left of the apple, next to the apple"
            clauses = hc + (c1, c2)
            if unique(o.id, clauses):
                redundant = unique(o.id, hc + (c1,)) or unique(o.id, hc + (c2,))
                placed = c2.predicate.startswith("table_")
                rank = (int(redundant), int(not placed), len(ranked))
                ranked.append((rank, _Form("combination", clauses, ("with_modifiers", head, (c1, c2)))))
    forms += [f for _, f in sorted(ranked, key=lambda r: r[0])[:MAX_COMBINATIONS]]
    return forms


def _render(form: _Form, phrasing: Phrasing) -> list[str]:
    """The texts of ``form`` in ``phrasing``'s style, most preferred first, without duplicates."""
    method, *args = form.spec
    return list(dict.fromkeys(getattr(phrasing, method)(*args)))


def _order(text: str) -> tuple[int, int, str]:
    return (len(text.split()), len(text), text)


def _select(forms: list[_Form], phrasing: Phrasing, target: int, banned: set[str], limit: int) -> list[ReferringExpression]:
    """Round-robin over kinds, within a kind over forms, then over template variants; short to long."""
    streams: list[list[ReferringExpression]] = []
    for kind in KINDS:
        rendered = [(f, _render(f, phrasing)) for f in forms if f.kind == kind]
        depth = max((len(ts) for _, ts in rendered), default=0)
        streams.append(
            [ReferringExpression(ts[i], kind, target, f.clauses) for i in range(depth) for f, ts in rendered if i < len(ts)]
        )
    chosen: list[ReferringExpression] = []
    seen = set(banned)
    cursors = [0] * len(streams)
    while len(chosen) < limit and any(c < len(s) for c, s in zip(cursors, streams)):
        for k, stream in enumerate(streams):
            while cursors[k] < len(stream) and stream[cursors[k]].text in seen:
                cursors[k] += 1
            if cursors[k] < len(stream) and len(chosen) < limit:
                chosen.append(stream[cursors[k]])
                seen.add(stream[cursors[k]].text)
                cursors[k] += 1
    return sorted(chosen, key=lambda e: _order(e.text))


def referring_records(
    objects: Iterable[ObjectFacts],
    *,
    max_per_object: int = 16,
    table_extent: tuple[float, float] | None = None,
    style: str = "main",
    thresholds: Thresholds | None = None,
    synonyms: Mapping[str, str] | None = None,
    max_references: int = 3,
) -> dict[int, list[ReferringExpression]]:
    """Unambiguous descriptions of every object, with their logical forms.

    Args:
        objects: the scene's objects (ids unique; any order).
        max_per_object: at most this many descriptions per object (>= 0).
        table_extent: (width along x, depth along y) of the table top in metres, centred on the
            origin; None when unknown (then nothing is said about places on the table).
        style: ``"main"`` (ground truth) or ``"paraphrase"`` (other templates and nouns, no string
            shared with ``main`` for the same scene).
        thresholds: the predicates' thresholds (default :class:`Thresholds`).
        synonyms: category -> noun for the paraphrase style (default
            :data:`~trackref3d.language.phrasing.DEFAULT_SYNONYMS`).
        max_references: relations and "closest to" name only this many of the object's nearest
            nameable neighbours (one more for "between").

    Returns:
        ``{object id: [ReferringExpression, ...]}`` for every object, texts short to long; an object
        may get none (for example one of two identical objects at mirrored positions).

    Raises:
        ValueError: duplicate ids, a bad table extent, a bad style or a negative limit.
    """
    if max_per_object < 0 or max_references < 0:
        raise ValueError(f"max_per_object and max_references must be >= 0, got {max_per_object}, {max_references}")
    if style not in STYLES:
        raise ValueError(f"style must be one of {STYLES}, got {style!r}")
    lay = Layout(objects, table_extent, thresholds or Thresholds())
    forms = {o.id: _forms(lay, o, max_references) for o in lay.objects}
    categories = sorted({o.category for o in lay.objects})
    main = Phrasing("main", categories, lay.table is not None)
    phrasing = Phrasing(style, categories, lay.table is not None, synonyms)
    texts = {oid: {t for f in fs for t in _render(f, phrasing)} for oid, fs in forms.items()}
    banned = {t for a, b in combinations(texts.values(), 2) for t in a & b}  # worded alike for two objects
    if style == "paraphrase":
        banned |= {t for fs in forms.values() for f in fs for t in _render(f, main)}
    return {oid: _select(fs, phrasing, oid, banned, max_per_object) for oid, fs in forms.items()}


def referring_expressions(objects: Iterable[ObjectFacts], **options: Any) -> dict[int, list[str]]:
    """The texts of :func:`referring_records` (the same keyword arguments): ``{object id: [text, ...]}``,
    short to long."""
    return {oid: [e.text for e in recs] for oid, recs in referring_records(objects, **options).items()}
