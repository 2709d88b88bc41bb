"""The semantics of referring expressions: predicates over plain object facts.

Every spatial, size and table word that :mod:`trackref3d.language.referring` may say is one
predicate here, evaluated on :class:`ObjectFacts` (plain facts: no scene file is read, so SynthRef's
ground truth and the geometry describer's tracks are described alike).

**Frame**: the canonical scene frame (SynthRef's ground-truth frame): metres, origin at
the centre of the table top, ``+z`` up, ``+x`` right, ``-x`` left, ``-y`` in front (towards the
viewer at the table's front edge), ``+y`` behind. Distances and directions are horizontal (x, y)
unless stated; an object's *footprint* is its bounding box projected on the table, and the *gap*
between two objects is the distance between their footprints (0 when they overlap).

**Strict and loose**: each predicate has a *strict* form (the documented thresholds), which the
described object must satisfy, and a *loose* form (a superset of the strict one, thresholds
relaxed towards the bare comparison) that every other object must fail. An expression is
therefore unique only when no other object even comes close to satisfying it, so near-equal
sizes and positions never yield a claim. The thresholds are the fields of :class:`Thresholds`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

DIRECTIONS = ("left_of", "right_of", "in_front_of", "behind")
COMPARISONS = ("larger_than", "smaller_than", "taller_than", "shorter_than")
POSITION_MEASURES = ("leftmost", "rightmost", "frontmost", "backmost")
SIZE_MEASURES = ("largest", "smallest", "tallest", "shortest")
REGIONS = ("left", "right", "front", "back", "centre")
EDGES = ("left", "right", "front", "back")

# (axis, sign): the coordinate that grows in the word's direction is sign * centroid[axis].
_AXIS = {"left_of": (0, -1.0), "right_of": (0, 1.0), "in_front_of": (1, -1.0), "behind": (1, 1.0)}
_POSITION_KEY = {"leftmost": (0, -1.0), "rightmost": (0, 1.0), "frontmost": (1, -1.0), "backmost": (1, 1.0)}


@dataclass(frozen=True)
class ObjectFacts:
    """What the engine knows about one object (all lengths in metres, canonical frame).

    Attributes:
        id: object id, unique within the scene.
        category: category name (``"mug"``); lower-cased and whitespace-collapsed on creation.
        color: colour name (``"red"``), or None when unknown (an empty string counts as unknown).
        centroid: (x, y, z) centre of the bounding box.
        size: bounding-box extents along x, y, z (width, depth, height), each >= 0.
    """

    id: int
    category: str
    color: str | None
    centroid: tuple[float, float, float]
    size: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not isinstance(self.category, str) or not self.category.strip():
            raise ValueError(f"object {self.id}: category must be a non-empty string, got {self.category!r}")
        object.__setattr__(self, "category", " ".join(self.category.lower().split()))
        color = None if self.color is None else " ".join(str(self.color).lower().split())
        object.__setattr__(self, "color", color or None)
        for name, low in (("centroid", -math.inf), ("size", 0.0)):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) and x >= low for x in v):
                raise ValueError(f"object {self.id}: {name} must be 3 finite numbers (sizes >= 0), got {getattr(self, name)}")
            object.__setattr__(self, name, v)

    @property
    def volume(self) -> float:
        """Bounding-box volume, cubic metres."""
        return self.size[0] * self.size[1] * self.size[2]

    @property
    def height(self) -> float:
        """Extent along z, metres."""
        return self.size[2]

    @property
    def bottom(self) -> float:
        """z of the bounding box's lowest face, metres."""
        return self.centroid[2] - self.size[2] / 2

    @property
    def top(self) -> float:
        """z of the bounding box's highest face, metres."""
        return self.centroid[2] + self.size[2] / 2


@dataclass(frozen=True)
class Thresholds:
    """The thresholds of every predicate (metres unless a ratio or a fraction); see the module docs."""

    position_margin: float = 0.04  # directions and positional superlatives need a lead of this much
    axis_dominance: float = 1.0  # "left of" needs |dx| >= axis_dominance * |dy| (strict)
    loose_axis_dominance: float = 0.5  # ... and a distractor counts when |dx| >= 0.5 |dy| (within ~63 deg)
    next_to_gap: float = 0.10  # "next to": footprint gap at most this, and the nearest neighbour
    loose_next_to_gap: float = 0.15  # a distractor counts as next to the reference within this gap
    on_top_tolerance: float = 0.02  # "on": |bottom - reference top| at most this (loose: twice)
    volume_ratio: float = 1.3  # "the larger mug", "the largest mug": volume at least this many times (same category)
    cross_volume_ratio: float = 2.0  # ... across categories (and footprint area and height not smaller)
    height_ratio: float = 1.15  # "taller", "the tallest": height at least this many times
    distance_margin: float = 0.05  # "the X closest to Y": nearer than every other X by this much
    between_span: tuple[float, float] = (0.2, 0.8)  # "between A and B": projection on AB within this span
    loose_between_span: tuple[float, float] = (0.05, 0.95)
    between_offset: float = 0.2  # ... and distance from the line AB at most this fraction of |AB|
    loose_between_offset: float = 0.4
    region_fraction: float = 1 / 6  # "on the left side of the table": x <= -fraction * table width
    edge_fraction: float = 1 / 8  # "near the front edge": footprint within fraction * min(table w, d) of it

    def __post_init__(self) -> None:
        for name in ("position_margin", "next_to_gap", "on_top_tolerance", "distance_margin", "region_fraction"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"Thresholds.{name} must be >= 0, got {getattr(self, name)}")
        if not (self.axis_dominance >= self.loose_axis_dominance >= 0 and self.loose_next_to_gap >= self.next_to_gap):
            raise ValueError("loose thresholds must be at least as permissive as the strict ones")
        if not (min(self.volume_ratio, self.cross_volume_ratio, self.height_ratio) >= 1 and self.edge_fraction > 0):
            raise ValueError("volume_ratio, cross_volume_ratio and height_ratio must be >= 1, edge_fraction > 0")
        (lo, hi), (llo, lhi) = self.between_span, self.loose_between_span
        if not (0 <= llo <= lo <= hi <= lhi <= 1 and self.loose_between_offset >= self.between_offset >= 0):
            raise ValueError("between spans must satisfy 0 <= loose lo <= lo <= hi <= loose hi <= 1")


@dataclass(frozen=True)
class Mention:
    """How an expression names another object: ``the <color> <category>`` (colour None: the category
    alone). A mention is only made when it picks out that object alone among the scene's objects."""

    id: int
    category: str
    color: str | None = None


@dataclass(frozen=True)
class Clause:
    """One condition on the described object x; an expression is a conjunction of clauses.

    Attributes:
        predicate: ``category``, ``color``, a direction (``left_of``, ``right_of``, ``in_front_of``,
            ``behind``), ``next_to``, ``on_top_of``, a comparison (``larger_than``, ``smaller_than``,
            ``taller_than``, ``shorter_than``), ``between``, ``table_region``, ``table_edge``,
            ``extreme``, ``closest_to`` or ``farthest_from``.
        value: the category or colour name; the region or edge (``left``...); the measure of an
            ``extreme`` (``leftmost``, ``largest``, ...).
        references: the objects the clause relates x to (one; two for ``between``).
        domain: ``(category, color)`` filter (None matches anything) of the objects that
            ``extreme``, ``closest_to`` and ``farthest_from`` compare x with.
    """

    predicate: str
    value: str | None = None
    references: tuple[Mention, ...] = ()
    domain: tuple[str | None, str | None] = (None, None)


class Layout:
    """The objects of one scene, the table and the thresholds; evaluates clauses (memoised).

    Args:
        objects: the scene's objects (ids unique); kept ordered by id.
        table_extent: (width along x, depth along y) of the table top in metres, or None when
            there is no table (then ``table_region`` and ``table_edge`` never hold).
        thresholds: the predicates' thresholds.
    """

    def __init__(self, objects: Iterable[ObjectFacts], table_extent: tuple[float, float] | None, thresholds: Thresholds):
        self.objects = sorted(objects, key=lambda o: o.id)
        self.by_id = {o.id: o for o in self.objects}
        if len(self.by_id) != len(self.objects):
            raise ValueError(f"object ids must be unique, got {[o.id for o in self.objects]}")
        if table_extent is not None:
            w, d = (float(v) for v in table_extent)
            if not (math.isfinite(w) and math.isfinite(d) and w > 0 and d > 0):
                raise ValueError(f"table_extent must be two positive lengths, got {table_extent}")
            table_extent = (w, d)
        self.table = table_extent
        self.th = thresholds
        self._cache: dict[tuple[Clause, bool], frozenset[int]] = {}
        self._domains: dict[tuple[str | None, str | None], list[ObjectFacts]] = {}

    def count(self, category: str | None, color: str | None) -> int:
        """How many objects match the ``(category, color)`` filter (None matches anything)."""
        return len(self.domain(category, color))

    def domain(self, category: str | None, color: str | None) -> list[ObjectFacts]:
        """The objects matching the ``(category, color)`` filter, by id."""
        key = (category, color)
        if key not in self._domains:
            self._domains[key] = [o for o in self.objects if category in (None, o.category) and color in (None, o.color)]
        return self._domains[key]

    def mention(self, o: ObjectFacts) -> Mention | None:
        """The shortest unique name of ``o``: its category alone, else colour + category, else None."""
        if self.count(o.category, None) == 1:
            return Mention(o.id, o.category)
        if o.color is not None and o.color != o.category and self.count(o.category, o.color) == 1:
            return Mention(o.id, o.category, o.color)
        return None

    def gap(self, a: ObjectFacts, b: ObjectFacts) -> float:
        """Horizontal distance between the footprints of ``a`` and ``b`` (0 when they overlap), metres."""
        gx = max(0.0, abs(a.centroid[0] - b.centroid[0]) - (a.size[0] + b.size[0]) / 2)
        gy = max(0.0, abs(a.centroid[1] - b.centroid[1]) - (a.size[1] + b.size[1]) / 2)
        return math.hypot(gx, gy)

    def neighbours(self, o: ObjectFacts) -> list[ObjectFacts]:
        """The other objects by increasing footprint gap to ``o`` (ties by id)."""
        return sorted((z for z in self.objects if z.id != o.id), key=lambda z: (self.gap(o, z), z.id))

    def satisfying(self, clause: Clause, *, loose: bool = False) -> frozenset[int]:
        """Ids of the objects that satisfy ``clause`` (its strict form, or the loose one)."""
        key = (clause, loose)
        if key not in self._cache:
            fn = _PREDICATES.get(clause.predicate)
            if fn is None:
                raise ValueError(f"unknown predicate {clause.predicate!r}")
            self._cache[key] = frozenset(o.id for o in self.objects if fn(self, o, clause, loose))
        return self._cache[key]

    def holds(self, clause: Clause, object_id: int, *, loose: bool = False) -> bool:
        """Whether object ``object_id`` satisfies ``clause`` (its strict form, or the loose one)."""
        return object_id in self.satisfying(clause, loose=loose)

    def is_unique(self, target: int, clauses: Sequence[Clause]) -> bool:
        """True when ``target`` satisfies every clause strictly and each other object fails at
        least one clause even in its loose form (so the conjunction picks out ``target`` alone)."""
        if not all(target in self.satisfying(c) for c in clauses):
            return False
        candidates = set(self.by_id)
        for c in clauses:
            candidates &= self.satisfying(c, loose=True)
        return candidates == {target}


def _ref(layout: Layout, x: ObjectFacts, clause: Clause, i: int = 0) -> ObjectFacts | None:
    r = layout.by_id.get(clause.references[i].id)
    return None if r is None or r.id == x.id else r


def _category(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """x's category is ``value`` (exact string)."""
    return x.category == c.value


def _color(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """x's colour is ``value`` (exact string; an unknown colour never matches)."""
    return x.color is not None and x.color == c.value


def _direction(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """x left of r: dx = x_x - x_r <= -position_margin and |dx| >= axis_dominance * |dy| (right of,
    in front of (-y), behind (+y) alike). Loose: dx < 0 and |dx| >= loose_axis_dominance * |dy|."""
    r = _ref(layout, x, c)
    if r is None:
        return False
    axis, sign = _AXIS[c.predicate]
    along = sign * (x.centroid[axis] - r.centroid[axis])
    across = abs(x.centroid[1 - axis] - r.centroid[1 - axis])
    if loose:
        return along > 0 and along >= layout.th.loose_axis_dominance * across
    return along >= layout.th.position_margin and along >= layout.th.axis_dominance * across


def _next_to(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """gap(x, r) <= next_to_gap, r is x's nearest neighbour by gap (ties allowed) and neither is on top
    of the other (not even loosely, see :func:`_on_top_of`).
    Loose: gap(x, r) <= loose_next_to_gap, whatever x's other neighbours and heights."""
    r = _ref(layout, x, c)
    if r is None:
        return False
    g = layout.gap(x, r)
    if loose:
        return g <= layout.th.loose_next_to_gap
    side_by_side = not _rests_on(layout, x, r, True) and not _rests_on(layout, r, x, True)
    nearest = all(g <= layout.gap(x, z) for z in layout.objects if z.id not in (x.id, r.id))
    return g <= layout.th.next_to_gap and side_by_side and nearest


def _on_top_of(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """x's centre is above r's, |bottom(x) - top(r)| <= on_top_tolerance and x's centre lies over r's
    footprint. Loose: twice the tolerance, footprint grown by the tolerance."""
    r = _ref(layout, x, c)
    return r is not None and _rests_on(layout, x, r, loose)


def _rests_on(layout: Layout, x: ObjectFacts, r: ObjectFacts, loose: bool) -> bool:
    tol = layout.th.on_top_tolerance * (2.0 if loose else 1.0)
    grow = layout.th.on_top_tolerance if loose else 0.0
    over = all(abs(x.centroid[k] - r.centroid[k]) <= r.size[k] / 2 + grow for k in (0, 1))
    return x.centroid[2] > r.centroid[2] and abs(x.bottom - r.top) <= tol and over


def _exceeds(layout: Layout, a: ObjectFacts, b: ObjectFacts, measure: str, loose: bool) -> bool:
    """Whether ``a`` is clearly above ``b`` in ``measure`` (``"volume"`` or ``"height"``).

    Height: h_a >= height_ratio * h_b and h_a > h_b. Volume (bounding boxes), same category:
    V_a >= volume_ratio * V_b and V_a > V_b. Volume across categories (shapes differ, so volume alone
    misleads: a plate has less box volume than a bottle): V_a >= cross_volume_ratio * V_b and V_a > V_b,
    and neither a's footprint area nor its height is below b's. Loose: a >= b in the measure."""
    if measure == "height":
        va, vb, ratio = a.height, b.height, layout.th.height_ratio
    else:
        va, vb = a.volume, b.volume
        ratio = layout.th.volume_ratio if a.category == b.category else layout.th.cross_volume_ratio
    if loose:
        return va >= vb
    if not (va > vb and va >= ratio * vb):
        return False
    if measure == "volume" and a.category != b.category:
        return a.size[0] * a.size[1] >= b.size[0] * b.size[1] and a.height >= b.height
    return True


def _comparison(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """larger than r: x clearly exceeds r in volume (:func:`_exceeds`); smaller than: r clearly exceeds
    x; taller / shorter alike in height. Loose: the bare comparison, ties included."""
    r = _ref(layout, x, c)
    if r is None:
        return False
    measure = "volume" if c.predicate in ("larger_than", "smaller_than") else "height"
    if c.predicate in ("smaller_than", "shorter_than"):
        return _exceeds(layout, r, x, measure, loose)
    return _exceeds(layout, x, r, measure, loose)


def _between(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """With t the projection of x's centre on the segment from a to b (0 at a, 1 at b) and e its
    distance from the line: t within between_span and e <= between_offset * |ab|.
    Loose: loose_between_span and loose_between_offset."""
    a, b = _ref(layout, x, c, 0), _ref(layout, x, c, 1)
    if a is None or b is None or a.id == b.id:
        return False
    ux, uy = b.centroid[0] - a.centroid[0], b.centroid[1] - a.centroid[1]
    px, py = x.centroid[0] - a.centroid[0], x.centroid[1] - a.centroid[1]
    length = math.hypot(ux, uy)
    if length == 0:
        return False
    t = (px * ux + py * uy) / length**2
    e = abs(px * uy - py * ux) / length
    (lo, hi), k = (
        (layout.th.loose_between_span, layout.th.loose_between_offset)
        if loose
        else (layout.th.between_span, layout.th.between_offset)
    )
    return lo <= t <= hi and e <= k * length


def _table_region(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """With the table w x d and f = region_fraction: left side x <= -f w, right x >= f w, front
    y <= -f d, back y >= f d, centre |x| <= f w and |y| <= f d (object centres). Loose: each bound
    moved outwards by position_margin."""
    if layout.table is None:
        return False
    if c.value is None:
        raise ValueError("a table_region clause needs a value (the region: left, right, front, back, centre)")
    m = layout.th.position_margin if loose else 0.0
    hx, hy = layout.th.region_fraction * layout.table[0], layout.th.region_fraction * layout.table[1]
    cx, cy = x.centroid[0], x.centroid[1]
    return {
        "left": cx <= -hx + m,
        "right": cx >= hx - m,
        "front": cy <= -hy + m,
        "back": cy >= hy - m,
        "centre": abs(cx) <= hx + m and abs(cy) <= hy + m,
    }[c.value]


def _table_edge(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """Near the front edge: the footprint's front side is within band = edge_fraction * min(w, d) of
    the table's front edge (y_min <= -d/2 + band); left, right, back alike. Loose: band + position_margin."""
    if layout.table is None:
        return False
    if c.value is None:
        raise ValueError("a table_edge clause needs a value (the edge: left, right, front, back)")
    w, d = layout.table
    band = layout.th.edge_fraction * min(w, d) + (layout.th.position_margin if loose else 0.0)
    (cx, cy, _), (sx, sy, _) = x.centroid, x.size
    return {
        "left": cx - sx / 2 <= -w / 2 + band,
        "right": cx + sx / 2 >= w / 2 - band,
        "front": cy - sy / 2 <= -d / 2 + band,
        "back": cy + sy / 2 >= d / 2 - band,
    }[c.value]


def _extreme(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """Within D = the objects of ``domain`` (|D| >= 2, x in D), for every other z in D: leftmost
    x_x <= x_z - position_margin (rightmost, frontmost (-y), backmost (+y) alike); largest: x clearly
    exceeds z in volume (:func:`_exceeds`), smallest: z clearly exceeds x; tallest / shortest alike in
    height. Loose: no margin, ties count (x_x <= x_z, V_x >= V_z, ...)."""
    dom = layout.domain(*c.domain)
    others = [z for z in dom if z.id != x.id]
    if len(dom) < 2 or len(others) == len(dom):
        return False
    if c.value in _POSITION_KEY:
        axis, sign = _POSITION_KEY[c.value]
        m = 0.0 if loose else layout.th.position_margin
        return all(sign * (x.centroid[axis] - z.centroid[axis]) >= m for z in others)
    measure = "volume" if c.value in ("largest", "smallest") else "height"
    if c.value in ("largest", "tallest"):
        return all(_exceeds(layout, x, z, measure, loose) for z in others)
    return all(_exceeds(layout, z, x, measure, loose) for z in others)


def _closest(layout: Layout, x: ObjectFacts, c: Clause, loose: bool) -> bool:
    """Within D = the objects of ``domain`` other than the reference r (|D| >= 2, x in D), with d the
    horizontal centre distance to r: closest d_x <= d_z - distance_margin for every other z in D
    (farthest: d_x >= d_z + distance_margin). Loose: no margin."""
    r = _ref(layout, x, c)
    if r is None:
        return False
    dom = [z for z in layout.domain(*c.domain) if z.id != r.id]
    if len(dom) < 2 or all(z.id != x.id for z in dom):
        return False
    sign = 1.0 if c.predicate == "closest_to" else -1.0
    m = 0.0 if loose else layout.th.distance_margin

    def dist(o: ObjectFacts) -> float:
        return math.hypot(o.centroid[0] - r.centroid[0], o.centroid[1] - r.centroid[1])

    return all(sign * (dist(z) - dist(x)) >= m for z in dom if z.id != x.id)


_PREDICATES = {
    "category": _category,
    "color": _color,
    **{d: _direction for d in DIRECTIONS},
    "next_to": _next_to,
    "on_top_of": _on_top_of,
    **{k: _comparison for k in COMPARISONS},
    "between": _between,
    "table_region": _table_region,
    "table_edge": _table_edge,
    "extreme": _extreme,
    "closest_to": _closest,
    "farthest_from": _closest,
}
