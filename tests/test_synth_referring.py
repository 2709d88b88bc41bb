"""The referring-expression engine: every description is true and unique, checked by an independent
re-evaluation of its logical form from the facts (and of its words against that form)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from trackref3d.language.phrasing import indefinite, number_word, plural
from trackref3d.language.predicates import Clause, Layout, Mention
from trackref3d.language.referring import KINDS, ObjectFacts, Thresholds, referring_expressions, referring_records

TABLE = (1.0, 0.7)
TH = Thresholds()


def six_objects() -> list[ObjectFacts]:
    """A typical tabletop: two mugs (colour and size differ), a bowl, a book, an apple and a bottle."""
    return [
        ObjectFacts(1, "mug", "red", (-0.30, -0.15, 0.05), (0.12, 0.08, 0.10)),
        ObjectFacts(2, "mug", "blue", (0.25, -0.05, 0.045), (0.10, 0.08, 0.09)),
        ObjectFacts(3, "bowl", "green", (-0.05, 0.12, 0.03), (0.16, 0.16, 0.06)),
        ObjectFacts(4, "book", "yellow", (0.35, 0.20, 0.02), (0.20, 0.15, 0.04)),
        ObjectFacts(5, "apple", "red", (-0.15, -0.22, 0.04), (0.08, 0.08, 0.08)),
        ObjectFacts(6, "bottle", "white", (0.05, -0.10, 0.12), (0.07, 0.07, 0.24)),
    ]


# ---------------------------------------------------------------------------------------------
# An independent evaluator of the documented semantics (docs/synthref.md, "Referring expressions"), written
# with numpy vectors rather than the engine's per-predicate functions.


def _xy(o: ObjectFacts) -> np.ndarray:
    return np.array(o.centroid[:2])


def _gap(a: ObjectFacts, b: ObjectFacts) -> float:
    half = (np.array(a.size[:2]) + np.array(b.size[:2])) / 2
    return float(np.linalg.norm(np.maximum(np.abs(_xy(a) - _xy(b)) - half, 0.0)))


_UNIT = {
    "left_of": (-1, 0),
    "right_of": (1, 0),
    "in_front_of": (0, -1),
    "behind": (0, 1),
    "leftmost": (-1, 0),
    "rightmost": (1, 0),
    "frontmost": (0, -1),
    "backmost": (0, 1),
}


def _members(objs, domain):
    cat, col = domain
    return [o for o in objs if (cat is None or o.category == cat) and (col is None or o.color == col)]


def _clearly_more(a: ObjectFacts, b: ObjectFacts, measure: str, loose: bool) -> bool:
    """a clearly above b; across categories a volume lead also needs footprint area and height not below."""
    va, vb = (a.height, b.height) if measure == "height" else (a.volume, b.volume)
    if loose:
        return va >= vb
    ratio = TH.height_ratio if measure == "height" else (TH.volume_ratio if a.category == b.category else TH.cross_volume_ratio)
    dominated = (
        measure == "volume" and a.category != b.category and (np.prod(a.size[:2]) < np.prod(b.size[:2]) or a.height < b.height)
    )
    return va > vb and va >= ratio * vb and not dominated


def _rests_on(x: ObjectFacts, r: ObjectFacts, loose: bool) -> bool:
    tol = TH.on_top_tolerance * (2 if loose else 1)
    inside = np.all(np.abs(_xy(x) - _xy(r)) <= np.array(r.size[:2]) / 2 + (TH.on_top_tolerance if loose else 0))
    return x.centroid[2] > r.centroid[2] and abs(x.bottom - r.top) <= tol and bool(inside)


def truth(c: Clause, x: ObjectFacts, objs, table, loose: bool) -> bool:
    refs = [next(o for o in objs if o.id == m.id) for m in c.references]
    if any(r.id == x.id for r in refs):
        return False
    p = c.predicate
    if p == "category":
        return x.category == c.value
    if p == "color":
        return x.color is not None and x.color == c.value
    if p in ("left_of", "right_of", "in_front_of", "behind"):
        u = np.array(_UNIT[p], dtype=float)
        d = _xy(x) - _xy(refs[0])
        along, across = float(d @ u), abs(float(d @ u[::-1]))
        return along > 0 and along >= 0.5 * across if loose else along >= TH.position_margin and along >= across
    if p == "next_to":
        g = _gap(x, refs[0])
        if loose:
            return g <= TH.loose_next_to_gap
        r = refs[0]
        stacked = _rests_on(x, r, loose=True) or _rests_on(r, x, loose=True)
        nearest = g <= min([_gap(x, z) for z in objs if z.id not in (x.id, r.id)], default=math.inf)
        return g <= TH.next_to_gap and nearest and not stacked
    if p == "on_top_of":
        return _rests_on(x, refs[0], loose)
    if p in ("larger_than", "smaller_than", "taller_than", "shorter_than"):
        a, b = (x, refs[0]) if p in ("larger_than", "taller_than") else (refs[0], x)
        return _clearly_more(a, b, "volume" if p in ("larger_than", "smaller_than") else "height", loose)
    if p == "between":
        a, b = (_xy(r) for r in refs)
        ab, ax = b - a, _xy(x) - a
        t = float(ab @ ax / (ab @ ab))
        off = abs(float(ab[0] * ax[1] - ab[1] * ax[0])) / float(np.linalg.norm(ab))
        (lo, hi), k = (TH.loose_between_span, TH.loose_between_offset) if loose else (TH.between_span, TH.between_offset)
        return lo <= t <= hi and off <= k * float(np.linalg.norm(ab))
    if p == "table_region":
        w, d = table
        m = TH.position_margin if loose else 0.0
        bx, by = w * TH.region_fraction, d * TH.region_fraction
        x0, y0 = x.centroid[:2]
        assert c.value is not None
        inside = {
            "left": x0 <= -bx + m,
            "right": x0 >= bx - m,
            "front": y0 <= -by + m,
            "back": y0 >= by - m,
            "centre": abs(x0) <= bx + m and abs(y0) <= by + m,
        }
        return inside[c.value]
    if p == "table_edge":
        w, d = table
        band = TH.edge_fraction * min(w, d) + (TH.position_margin if loose else 0.0)
        lo_xy = np.array(x.centroid[:2]) - np.array(x.size[:2]) / 2
        hi_xy = np.array(x.centroid[:2]) + np.array(x.size[:2]) / 2
        edge_dist = {
            "left": lo_xy[0] + w / 2,
            "right": w / 2 - hi_xy[0],
            "front": lo_xy[1] + d / 2,
            "back": d / 2 - hi_xy[1],
        }
        assert c.value is not None
        return edge_dist[c.value] <= band
    if p == "extreme":
        dom = _members(objs, c.domain)
        others = [z for z in dom if z.id != x.id]
        if len(dom) < 2 or len(others) == len(dom):
            return False
        if c.value in _UNIT:
            u = np.array(_UNIT[c.value], dtype=float)
            lead = min(float((_xy(x) - _xy(z)) @ u) for z in others)
            return lead >= (0.0 if loose else TH.position_margin)
        measure = "volume" if c.value in ("largest", "smallest") else "height"
        if c.value in ("largest", "tallest"):
            return all(_clearly_more(x, z, measure, loose) for z in others)
        return all(_clearly_more(z, x, measure, loose) for z in others)
    if p in ("closest_to", "farthest_from"):
        r = refs[0]
        dom = [z for z in _members(objs, c.domain) if z.id != r.id]
        if len(dom) < 2 or x.id not in {z.id for z in dom}:
            return False
        dist = {z.id: float(np.linalg.norm(_xy(z) - _xy(r))) for z in dom}
        m = 0.0 if loose else TH.distance_margin
        others = [dist[z.id] for z in dom if z.id != x.id]
        return dist[x.id] <= min(others) - m if p == "closest_to" else dist[x.id] >= max(others) + m
    raise AssertionError(f"unknown predicate {p}")


# Words the text must contain for each clause (main style): the text says what the form means.
_WORDS = {
    "left_of": ["left"],
    "right_of": ["right"],
    "in_front_of": ["front"],
    "behind": ["behind"],
    "next_to": ["next to", "beside", "near"],
    "on_top_of": ["on"],
    "larger_than": ["larger", "bigger"],
    "smaller_than": ["smaller"],
    "taller_than": ["taller"],
    "shorter_than": ["shorter"],
    "between": ["between"],
    "leftmost": ["left"],
    "rightmost": ["right"],
    "frontmost": ["front"],
    "backmost": ["back"],
    "largest": ["larger", "bigger", "largest", "biggest"],
    "smallest": ["small"],
    "tallest": ["tall"],
    "shortest": ["short", "least tall"],
    "closest_to": ["closest", "nearest"],
    "farthest_from": ["farthest", "furthest"],
}


def check_record(rec, objs, table, style: str = "main") -> None:
    """The record's form is true of its target alone (strictly, and no other object even loosely),
    every object it names is named uniquely, and (main style) its words say its clauses."""
    by_id = {o.id: o for o in objs}
    target = by_id[rec.target]
    assert all(truth(c, target, objs, table, loose=False) for c in rec.clauses), rec
    for y in objs:  # no other object satisfies it even loosely (so, a fortiori, not strictly)
        if y.id != target.id:
            assert not all(truth(c, y, objs, table, loose=True) for c in rec.clauses), (rec, y)
    if not rec.clauses:
        assert len(objs) == 1
    for c in rec.clauses:
        for m in c.references:
            named = [o for o in objs if o.category == m.category and (m.color is None or o.color == m.color)]
            assert [o.id for o in named] == [m.id], (rec, m)
            if style == "main":
                assert f"the {m.color} {m.category}" in rec.text if m.color else f"the {m.category}" in rec.text, rec
        if style != "main":
            continue
        if c.predicate in ("category", "color"):
            assert c.value in rec.text, rec
        key = c.value if c.predicate == "extreme" else c.predicate
        if key in _WORDS:
            assert any(w in rec.text for w in _WORDS[key]), (rec.text, key)
        if c.predicate in ("table_region", "table_edge"):
            word = {"centre": "middle", "left": "left", "right": "right", "front": "front", "back": "back"}[c.value]
            assert "table" in rec.text and (word in rec.text or "centre" in rec.text), rec
    assert rec.references == tuple(dict.fromkeys(m.id for c in rec.clauses for m in c.references))
    assert rec.kind in KINDS


def check_scene(objs, table, style="main", max_per_object=16):
    records = referring_records(objs, table_extent=table, style=style, max_per_object=max_per_object)
    assert sorted(records) == sorted(o.id for o in objs)
    owner: dict[str, int] = {}
    for oid, recs in records.items():
        texts = [r.text for r in recs]
        assert len(texts) == len(set(texts)) and len(texts) <= max_per_object
        assert texts == sorted(texts, key=lambda t: (len(t.split()), len(t), t))
        for rec in recs:
            assert rec.target == oid and rec.text == " ".join(rec.text.split())
            assert owner.setdefault(rec.text, oid) == oid, f"{rec.text!r} describes two objects"
            check_record(rec, objs, table, style)
    return records


# ---------------------------------------------------------------------------------------------


def test_typical_scene_every_description_true_unique_and_at_least_eight():
    objs = six_objects()
    for style in ("main", "paraphrase"):
        records = check_scene(objs, TABLE, style)
        for oid, recs in records.items():
            assert len(recs) >= 8, (style, oid, [r.text for r in recs])
            assert len({r.kind for r in recs}) >= 6, (style, oid)
    texts = referring_expressions(objs, table_extent=TABLE)
    assert "the red mug" in texts[1] and "the blue mug" in texts[2] and "the bowl" in texts[3]
    assert {"the larger mug", "the smaller mug"} <= set(texts[1]) | set(texts[2])
    assert "the tallest object" in texts[6] and "the tallest of the six objects" in texts[6]
    assert any("near the front of the table" in t for t in texts[5])


def test_random_scenes_stay_true_and_unique():
    """1 to 20 objects, repeated categories, unknown colours, snapped (equal) positions, copied sizes."""
    rng = random.Random(7)
    for trial, n in enumerate((1, 2, 3, 4, 5, 6, 8, 10, 12, 15, 18, 20)):
        cats = rng.sample(["mug", "cup", "bowl", "plate", "bottle", "box", "apple"], rng.randint(1, 4))
        objs: list[ObjectFacts] = []
        for i in range(n):
            x, y = rng.uniform(-0.45, 0.45), rng.uniform(-0.3, 0.3)
            if rng.random() < 0.3:  # snap: equal coordinates across objects
                x, y = round(x, 1), round(y, 1)
            size = (rng.uniform(0.04, 0.2), rng.uniform(0.04, 0.2), rng.uniform(0.02, 0.25))
            if objs and rng.random() < 0.3:
                size = rng.choice(objs).size  # equal sizes
            color = rng.choice(["red", "blue", "green", None])
            objs.append(ObjectFacts(i + 1, rng.choice(cats), color, (x, y, size[2] / 2), size))
        table = TABLE if trial % 3 else None
        main = check_scene(objs, table, "main")
        para = check_scene(objs, table, "paraphrase")
        main_texts = {r.text for recs in main.values() for r in recs}
        assert not main_texts & {r.text for recs in para.values() for r in recs}
        if table is None:
            assert not any("table" in r.text for recs in (*main.values(), *para.values()) for r in recs)


def test_deterministic_and_independent_of_input_order():
    objs = six_objects()
    first = referring_expressions(objs, table_extent=TABLE)
    assert referring_expressions(objs, table_extent=TABLE) == first
    shuffled = objs[:]
    random.Random(3).shuffle(shuffled)
    assert referring_expressions(shuffled, table_extent=TABLE) == first
    assert referring_expressions(list(reversed(objs)), table_extent=TABLE, style="paraphrase") == referring_expressions(
        objs, table_extent=TABLE, style="paraphrase"
    )


def test_short_to_long():
    for texts in referring_expressions(six_objects(), table_extent=TABLE).values():
        words = [len(t.split()) for t in texts]
        assert words == sorted(words) and words[0] <= 3 and words[-1] >= 7


def test_two_mugs_are_told_apart_and_never_by_the_bare_category():
    objs = [
        ObjectFacts(1, "mug", "red", (-0.2, 0.0, 0.06), (0.12, 0.1, 0.12)),
        ObjectFacts(2, "mug", "blue", (0.2, 0.05, 0.04), (0.08, 0.07, 0.08)),
        ObjectFacts(3, "bowl", "green", (0.0, 0.2, 0.03), (0.16, 0.16, 0.06)),
    ]
    records = check_scene(objs, TABLE)
    for oid in (1, 2):
        texts = [r.text for r in records[oid]]
        assert not {"mug", "the mug", "the mug on the table"} & set(texts)
        kinds = {r.kind for r in records[oid]}
        assert {"color", "size", "position", "relation"} <= kinds, (oid, kinds)
    assert "the red mug" in [r.text for r in records[1]] and "the larger mug" in [r.text for r in records[1]]
    everything = check_scene(objs, TABLE, max_per_object=100)
    assert "the smaller of the two mugs" in [r.text for r in everything[2]]


def test_single_object():
    objs = [ObjectFacts(7, "apple", "red", (0.1, -0.2, 0.04), (0.08, 0.08, 0.08))]
    records = check_scene(objs, TABLE)
    texts = [r.text for r in records[7]]
    assert {"the apple", "apple", "the red apple", "the object"} <= set(texts)
    assert not any(r.references for r in records[7])
    assert not {"superlative", "size", "position", "relation", "closest"} & {r.kind for r in records[7]}
    assert check_scene(objs, None)[7] and referring_records([], table_extent=TABLE) == {}


def test_mirrored_identical_objects_make_no_false_claims():
    bowl = ObjectFacts(3, "bowl", "green", (0.0, 0.15, 0.03), (0.16, 0.16, 0.06))
    mug = dict(category="mug", color="red", size=(0.1, 0.08, 0.1))
    # Mirrored about x = 0: only left/right can tell them apart.
    objs = [ObjectFacts(1, centroid=(-0.2, 0.0, 0.05), **mug), ObjectFacts(2, centroid=(0.2, 0.0, 0.05), **mug), bowl]
    records = check_scene(objs, TABLE)
    lateral = {"left_of", "right_of"}
    for oid in (1, 2):
        assert records[oid]
        for r in records[oid]:
            said = {c.predicate for c in r.clauses} | {c.value for c in r.clauses}
            assert said & (lateral | {"leftmost", "rightmost", "left", "right"}), r.text
            assert "left" in r.text or "right" in r.text, r.text
    # Nearly coincident (within every margin): nothing tells them apart, so nothing is said.
    objs = [ObjectFacts(1, centroid=(-0.01, 0.0, 0.05), **mug), ObjectFacts(2, centroid=(0.01, 0.0, 0.05), **mug), bowl]
    records = check_scene(objs, TABLE)
    assert records[1] == [] and records[2] == []
    assert all(1 not in r.references and 2 not in r.references for r in records[3])


def test_near_equal_sizes_and_positions_give_no_comparatives():
    objs = [
        ObjectFacts(1, "box", "red", (-0.2, 0.0, 0.05), (0.10, 0.10, 0.10)),
        ObjectFacts(2, "box", "blue", (-0.18, 0.2, 0.05), (0.105, 0.105, 0.105)),  # volume ratio 1.16 < 1.3
        ObjectFacts(3, "can", "green", (0.3, 0.0, 0.05), (0.06, 0.06, 0.1)),
    ]
    records = check_scene(objs, TABLE)
    for oid in (1, 2):
        preds = {c.value for r in records[oid] for c in r.clauses if c.predicate == "extreme" and c.domain[0] == "box"}
        assert not preds & {"largest", "smallest", "tallest", "shortest", "leftmost", "rightmost"}, preds
        assert preds & {"frontmost", "backmost"}  # 0.2 m apart in depth
        compared = [r for r in records[oid] for c in r.clauses if c.predicate.endswith("_than") and c.references[0].id in (1, 2)]
        assert not compared, compared  # box against box: too close to call


def test_relations_only_name_objects_that_can_be_named():
    objs = [
        ObjectFacts(1, "bowl", "white", (-0.2, 0.0, 0.03), (0.15, 0.15, 0.06)),
        ObjectFacts(2, "bowl", "white", (0.2, 0.0, 0.03), (0.15, 0.15, 0.06)),
        ObjectFacts(3, "apple", None, (-0.2, -0.15, 0.04), (0.08, 0.08, 0.08)),
        ObjectFacts(4, "bowl", None, (0.0, 0.25, 0.03), (0.15, 0.15, 0.06)),
    ]
    records = check_scene(objs, TABLE)
    assert all(not set(r.references) & {1, 2, 4} for r in records[3])
    assert any(r.kind == "relation" for r in records[1])  # the apple can be named: "the bowl behind the apple"
    assert all(c.predicate != "color" for r in records[4] for c in r.clauses)  # unknown colour is never said


def test_predicate_thresholds_by_hand():
    a = ObjectFacts(1, "mug", None, (0.0, 0.0, 0.05), (0.1, 0.1, 0.1))
    lay = Layout([a, ObjectFacts(2, "book", None, (0.03, 0.0, 0.02), (0.1, 0.1, 0.04))], TABLE, TH)
    left = Clause("left_of", references=(Mention(2, "book"),))
    assert not lay.holds(left, 1) and lay.holds(left, 1, loose=True)  # dx = -0.03 < margin 0.04
    lay = Layout([a, ObjectFacts(2, "book", None, (0.05, 0.06, 0.02), (0.1, 0.1, 0.04))], TABLE, TH)
    assert not lay.holds(left, 1) and lay.holds(left, 1, loose=True)  # |dx| 0.05 < |dy| 0.06 but >= 0.5 |dy|
    assert lay.holds(Clause("in_front_of", references=(Mention(2, "book"),)), 1)
    lay = Layout([a, ObjectFacts(2, "book", None, (0.05, 0.02, 0.02), (0.1, 0.1, 0.04))], TABLE, TH)
    assert lay.holds(left, 1)
    # Table: left side is x <= -w/6 = -0.1667 for a 1 m table.
    side = Clause("table_region", "left")
    for x, strict, loose in ((-0.17, True, True), (-0.15, False, True), (-0.12, False, False)):
        lay = Layout([ObjectFacts(1, "mug", None, (x, 0.0, 0.05), (0.1, 0.1, 0.1))], TABLE, TH)
        assert (lay.holds(side, 1), lay.holds(side, 1, loose=True)) == (strict, loose), x
    # Comparatives: volume ratio 1.3 within a category, 2 across categories.
    small = ObjectFacts(1, "mug", None, (0.0, 0.0, 0.05), (0.1, 0.1, 0.1))
    big = ObjectFacts(2, "mug", None, (0.3, 0.0, 0.05), (0.1, 0.1, 0.14))
    box = ObjectFacts(3, "box", None, (-0.3, 0.0, 0.05), (0.1, 0.1, 0.14))
    lay = Layout([small, big, box], TABLE, TH)
    assert lay.holds(Clause("larger_than", references=(Mention(1, "mug"),)), 2)  # 1.4 >= 1.3
    assert not lay.holds(Clause("larger_than", references=(Mention(1, "mug"),)), 3)  # 1.4 < 2
    assert lay.holds(Clause("taller_than", references=(Mention(1, "mug"),)), 3)  # 1.4 >= 1.15
    assert lay.holds(Clause("extreme", "largest", domain=("mug", None)), 2)
    assert not lay.holds(Clause("extreme", "largest", domain=(None, None)), 2)
    # A plate has less box volume than a bottle, but a larger footprint: neither is called larger.
    plate = ObjectFacts(1, "plate", None, (0.0, 0.0, 0.005), (0.22, 0.22, 0.011))
    bottle = ObjectFacts(2, "bottle", None, (0.3, 0.0, 0.13), (0.077, 0.077, 0.266))
    lay = Layout([plate, bottle], TABLE, TH)
    assert bottle.volume > 2.5 * plate.volume
    assert not lay.holds(Clause("smaller_than", references=(Mention(2, "bottle"),)), 1)
    assert not lay.holds(Clause("larger_than", references=(Mention(1, "plate"),)), 2)
    assert lay.holds(Clause("shorter_than", references=(Mention(2, "bottle"),)), 1)


def test_on_top_of_and_between():
    objs = [
        ObjectFacts(1, "plate", "white", (0.0, 0.0, 0.01), (0.25, 0.25, 0.02)),
        ObjectFacts(2, "apple", "red", (0.02, 0.01, 0.06), (0.08, 0.08, 0.08)),
        ObjectFacts(3, "apple", "green", (0.35, 0.0, 0.04), (0.08, 0.08, 0.08)),
        ObjectFacts(4, "mug", "blue", (-0.35, 0.0, 0.05), (0.1, 0.08, 0.1)),
    ]
    texts = {oid: [r.text for r in recs] for oid, recs in check_scene(objs, TABLE).items()}
    assert "the apple on the plate" in texts[2]
    assert not any("on the plate" in t or "on top of" in t for t in texts[3])
    assert any("between the mug and the green apple" in t for t in texts[1])
    assert not any("next to the plate" in t or "beside the plate" in t for t in texts[2])  # on it, not beside it


def test_paraphrases_are_disjoint_and_use_other_words():
    objs = six_objects()
    main = referring_expressions(objs, table_extent=TABLE)
    para = referring_expressions(objs, table_extent=TABLE, style="paraphrase")
    assert not {t for ts in main.values() for t in ts} & {t for ts in para.values() for t in ts}
    assert any("coffee mug" in t for t in para[1]) and not any("coffee" in t for ts in main.values() for t in ts)
    assert "an apple" in para[5]
    # A synonym that names another category of the scene is not used ("coffee cup" when there is a cup).
    objs.append(ObjectFacts(9, "cup", "black", (0.4, -0.25, 0.04), (0.07, 0.07, 0.08)))
    para = referring_expressions(objs, table_extent=TABLE, style="paraphrase", synonyms={"mug": "coffee cup"})
    assert not any("coffee cup" in t for ts in para.values() for t in ts)
    assert any("the mug" in t for t in para[1])


def test_articles_plurals_numbers():
    assert [indefinite(w) for w in ("apple", "mug", "orange mug", "unicorn", "hour glass", "egg")] == [
        "an apple",
        "a mug",
        "an orange mug",
        "a unicorn",
        "an hour glass",
        "an egg",
    ]
    assert [plural(w) for w in ("mug", "box", "glass", "cherry", "toy", "knife", "coffee mug", "dish")] == [
        "mugs",
        "boxes",
        "glasses",
        "cherries",
        "toys",
        "knives",
        "coffee mugs",
        "dishes",
    ]
    assert (number_word(2), number_word(20), number_word(21)) == ("two", "twenty", "21")
    objs = [ObjectFacts(i, "box", "red", (-0.3 + 0.15 * i, 0.0, 0.05), (0.1, 0.1, 0.1)) for i in range(1, 4)]
    texts = referring_expressions(objs, table_extent=TABLE)
    assert "the leftmost of the three boxes" in texts[1] and "the rightmost box" in texts[3]
    assert "the middle" not in " ".join(texts[2]) or all("table" in t for t in texts[2] if "middle" in t)


def test_limits_and_bad_input():
    objs = six_objects()
    assert all(len(v) == 3 for v in referring_expressions(objs, table_extent=TABLE, max_per_object=3).values())
    assert referring_expressions(objs, max_per_object=0) == {o.id: [] for o in objs}
    with pytest.raises(ValueError, match="unique"):
        referring_expressions(objs + [objs[0]])
    with pytest.raises(ValueError, match="style"):
        referring_expressions(objs, style="poetic")
    with pytest.raises(ValueError, match="table_extent"):
        referring_expressions(objs, table_extent=(1.0, 0.0))
    with pytest.raises(ValueError, match=">= 0"):
        referring_expressions(objs, max_per_object=-1)
    with pytest.raises(ValueError, match="finite"):
        ObjectFacts(1, "mug", "red", (float("nan"), 0.0, 0.0), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="finite"):
        ObjectFacts(1, "mug", "red", (0.0, 0.0, 0.0), (0.1, -0.1, 0.1))
    with pytest.raises(ValueError, match="category"):
        ObjectFacts(1, "  ", "red", (0.0, 0.0, 0.0), (0.1, 0.1, 0.1))
    with pytest.raises(ValueError, match="loose"):
        Thresholds(next_to_gap=0.2, loose_next_to_gap=0.1)
    assert ObjectFacts(1, " Coffee  Mug ", "", (0, 0, 0), (1, 1, 1)).category == "coffee mug"
    assert ObjectFacts(1, "mug", "", (0, 0, 0), (1, 1, 1)).color is None
