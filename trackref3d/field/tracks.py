"""Queries that name a class or a relation, resolved over the field's tracks.

A field's nearest training text names one object; two kinds of query name something else:

- **a class** (:meth:`TrackRules.classes`): a class phrase (:func:`~trackref3d.language.parsing.class_term`:
  "the containers", "all the mugs") whose noun the lexicon relates to the sense of one or more tracks as
  a synonym or a hypernym (:meth:`~trackref3d.language.lexicon.Lexicon.relation`; WordNet's plural
  handling: "mugs" is a form of "mug"). The query covers every such track, and is answered by trained
  texts that only covered tracks carry ("mug" for both mugs, "bottle" and "box" for "the containers"),
  the fewest and shortest that cover them all;
- **a relation** (:meth:`TrackRules.relation_match`): a relational or superlative phrase
  (:func:`~trackref3d.language.parsing.parse_relational`) whose head is a **generic noun**: one with a
  physical WordNet sense at most :data:`~trackref3d.language.lexicon.GENERIC_DEPTH` levels below
  ``entity`` (``object``, ``thing``: the level the lexicon calls generic), which names any object, so
  the relation is taken over every track with geometry. The target is the track the relation picks
  from the tracks' 3D centroids and extents (the canonical frame of
  :mod:`trackref3d.language.predicates`: +x right, -y in front, +z up), answered by the shortest
  trained text that it alone carries (its canonical label when no other trained track has it).

How each relation picks (horizontal distances on x and y; the reference is the one track its phrase
names: a trained text that only it carries, else the one track whose label or sense the noun names):

- ``left_of`` / ``right_of`` / ``in_front_of`` / ``behind``: of the tracks on that side of the
  reference within ``atan(2)`` (about 63 degrees) of the axis, the one nearest the axis, then nearest;
- ``next_to``: the smallest footprint gap; ``on_top_of``: of the tracks whose centre is above the
  reference and over its footprint, the one whose bottom is nearest its top;
- ``closest_to`` / ``farthest_from``: the smallest / largest centre distance;
- ``extreme``: the largest / smallest box volume, the largest / smallest height, the smallest /
  largest x (leftmost / rightmost) or y (frontmost / backmost).

Everything here is plain data (no torch): :class:`TrackFacts` per track, a
:class:`~trackref3d.language.lexicon.Lexicon`, and the field's training texts.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

from trackref3d.field.store import ResponseStore
from trackref3d.language.lexicon import GENERIC_DEPTH, Lexicon
from trackref3d.language.parsing import Relational, class_term, normal_words, parse_relational

#: Bytes of remembered matches of rules built without a store of their own.
MEMO_BYTES = 2**22
#: The most texts that answer one class query.
MAX_ANSWERS = 8
#: A track is beside its reference in a direction when ``along >= CONE * across`` (loose "left of").
CONE = 0.5
#: How far (world units) a track's centre may lie outside its reference's footprint and still be on it.
ON_TOLERANCE = 0.02
#: How each rule names the relation that picked a track.
_SAYS = {
    "left_of": "left of",
    "right_of": "right of",
    "in_front_of": "in front of",
    "behind": "behind",
    "next_to": "next to",
    "on_top_of": "on",
    "closest_to": "closest to",
    "farthest_from": "farthest from",
}
_AXIS = {"left_of": (0, -1.0), "right_of": (0, 1.0), "in_front_of": (1, -1.0), "behind": (1, 1.0)}


@dataclass(frozen=True)
class TrackFacts:
    """What the rules know of one track.

    Attributes:
        track_id: the track.
        label: its canonical label.
        texts: the training texts it carries that the field was trained on.
        sense: the WordNet offset of its sense (None: none recorded; its label's first physical sense is used).
        centroid: (3,) centre, world units (None: no geometry; it takes no part in relations).
        extent: (3,) sizes along x, y, z, world units (None likewise).
    """

    track_id: int
    label: str
    texts: tuple[str, ...]
    sense: int | None = None
    centroid: tuple[float, float, float] | None = None
    extent: tuple[float, float, float] | None = None

    @property
    def has_geometry(self) -> bool:
        return self.centroid is not None and self.extent is not None


@dataclass(frozen=True)
class TrackMatch:
    """A query resolved over the tracks.

    Attributes:
        how: ``class`` or ``relation``.
        tracks: the tracks it names, ascending.
        answers: the trained texts the field runs for it (their maximum answers it).
        rule: what matched, in words (``hypernym 'container' of tracks 2, 5``, ``largest of 6 tracks``,
            ``behind track 3 ('the vase')``).
    """

    how: Literal["class", "relation"]
    tracks: tuple[int, ...]
    answers: tuple[str, ...]
    rule: str


def _key(text: str) -> str:
    return " ".join(text.lower().split())


def _ids(tracks: Iterable[int]) -> str:
    ids = sorted(tracks)
    return f"track{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))}"


class TrackRules:
    """Class and relational queries over ``tracks`` (see the module docstring), with ``lexicon``; each
    query's match is remembered in ``memo`` (a :class:`~trackref3d.field.store.ResponseStore`, by default
    one of :data:`MEMO_BYTES`).

    Tracks without trained texts take no part (the field cannot answer them).
    """

    def __init__(self, tracks: Sequence[TrackFacts], lexicon: Lexicon, memo: ResponseStore | None = None):
        self.lexicon = lexicon
        self.memo = ResponseStore(MEMO_BYTES) if memo is None else memo
        self.tracks = [t for t in tracks if t.texts]
        self.by_id = {t.track_id: t for t in self.tracks}
        self.carriers: dict[str, set[int]] = {}
        self.text: dict[str, str] = {}
        for t in self.tracks:
            for s in t.texts:
                self.carriers.setdefault(_key(s), set()).add(t.track_id)
                self.text.setdefault(_key(s), s)
        self._senses: dict[int, list[int]] = {}

    # ---- what names a track
    def senses(self, track: TrackFacts) -> list[int]:
        """The WordNet offsets a track is known by: its sense, else its label's first physical sense."""
        got = self._senses.get(track.track_id)
        if got is None:
            if track.sense is not None:
                got = [track.sense]
            else:
                got = [s.offset for s in self.lexicon.physical_senses(track.label)[:1]]
            self._senses[track.track_id] = got
        return got

    def naming(self, term: str, track: TrackFacts) -> str | None:
        """``label`` when ``term`` is the track's label (or a form of it), else how the lexicon relates
        ``term`` to its sense (``synonym``, ``hypernym``, ``hyponym``, None)."""
        label = _key(track.label)
        if term == label or label in self.lexicon.db.base_forms(term):
            return "label"
        for offset in self.senses(track):
            found = self.lexicon.relation(term, offset)
            if found is not None:
                return found
        return None

    def is_generic(self, noun: str) -> bool:
        """Whether ``noun`` names any object: a physical sense at most ``GENERIC_DEPTH`` below ``entity``."""
        db = self.lexicon.db
        return any(self.lexicon.is_physical(s) and db.depth(s.offset) <= GENERIC_DEPTH for s in db.synsets(noun))

    def own_text(self, track_id: int) -> str | None:
        """The shortest trained text only ``track_id`` carries (its label when it is one), or None."""
        track = self.by_id[track_id]
        mine = [s for s in track.texts if self.carriers[_key(s)] == {track_id}]
        if not mine:
            return None
        return min(mine, key=lambda s: (_key(s) != _key(track.label), len(s.split()), len(s), s))

    def cover(self, tracks: Iterable[int]) -> list[str]:
        """Trained texts whose carriers are all among ``tracks``, the fewest that together carry every one
        of them, canonical labels before other texts, then the shortest (greedy; at most
        :data:`MAX_ANSWERS`)."""
        want = set(tracks)
        labels = {_key(self.by_id[i].label) for i in want}
        pool = [(k, c) for k, c in self.carriers.items() if c <= want]
        out: list[str] = []
        left = set(want)
        while left and pool and len(out) < MAX_ANSWERS:
            k, c = min(pool, key=lambda kc: (-len(kc[1] & left), kc[0] not in labels, len(kc[0].split()), len(kc[0]), kc[0]))
            if not c & left:
                break
            out.append(self.text[k])
            left -= c
        return out

    def reference(self, phrase: str) -> int | None:
        """The one track ``phrase`` ("the vase", "the red mug") names, or None."""
        words = normal_words(phrase)
        bare = words.split(" ", 1)[1] if words.split(" ", 1)[0] in ("the", "a", "an") and " " in words else words
        for cand in (words, bare, f"the {bare}"):
            c = self.carriers.get(cand)
            if c is not None and len(c) == 1:
                return next(iter(c))
        named = [t.track_id for t in self.tracks if self.naming(bare, t) in ("label", "synonym", "hypernym")]
        if len(named) == 1:
            return named[0]
        if " " in bare:  # "the red mug": the one track the head names that carries a text saying it all
            head = bare.rsplit(" ", 1)[1]
            named = [
                t.track_id
                for t in self.tracks
                if self.naming(head, t) in ("label", "synonym") and any(f" {bare} " in f" {_key(s)} " for s in t.texts)
            ]
            if len(named) == 1:
                return named[0]
        return None

    # ---- the rules
    def match(self, query: str) -> TrackMatch | None:
        """The query's class or relation over the tracks, or None when neither rule applies."""
        key = ("tracks", _key(query))
        kept = self.memo.get(key)
        if kept is None:
            found = self.classes(query) or self.relation_match(query)
            kept = () if found is None else (found.how, found.tracks, found.answers, found.rule)
            self.memo.put(key, kept)
        return TrackMatch(*kept) if kept else None

    def classes(self, query: str) -> TrackMatch | None:
        """The class rule (module docstring): None unless ``query`` is a class phrase naming some track."""
        term = class_term(query)
        if term is None or not any(self.lexicon.is_physical(s) for s in self.lexicon.db.synsets(term)):
            return None
        how = {t.track_id: r for t in self.tracks if (r := self.naming(term, t)) in ("label", "synonym", "hypernym")}
        if not how:
            return None
        answers = self.cover(how)
        if not answers:
            return None
        kinds = "/".join(sorted(set(how.values())))
        return TrackMatch("class", tuple(sorted(how)), tuple(answers), f"{kinds} {term!r} of {_ids(how)}")

    def relation_match(self, query: str) -> TrackMatch | None:
        """The relation rule (module docstring): None unless ``query`` is a relational phrase with a
        generic head whose relation picks one track."""
        phrase = parse_relational(query)
        if phrase is None or not self.is_generic(phrase.head):
            return None
        domain = [t for t in self.tracks if t.has_geometry]
        picked, rule = self._pick(phrase, domain)
        if picked is None:
            return None
        text = self.own_text(picked)
        if text is None:
            return None
        return TrackMatch("relation", (picked,), (text,), rule)

    def _pick(self, phrase: Relational, domain: list[TrackFacts]) -> tuple[int | None, str]:
        if phrase.predicate == "extreme":
            if len(domain) < 2 or phrase.measure is None:
                return None, ""
            return _extreme(domain, phrase.measure), f"{phrase.measure} of {len(domain)} tracks"
        ref_id = self.reference(phrase.reference or "")
        ref = self.by_id.get(ref_id) if ref_id is not None else None
        if ref is None or not ref.has_geometry:
            return None, ""
        others = [t for t in domain if t.track_id != ref.track_id]
        chosen = _RELATE[phrase.predicate](others, ref, phrase.predicate) if others else None
        return chosen, f"{_SAYS[phrase.predicate]} track {ref.track_id} ({phrase.reference!r})"


def _c(t: TrackFacts) -> tuple[float, float, float]:
    assert t.centroid is not None
    return t.centroid


def _e(t: TrackFacts) -> tuple[float, float, float]:
    assert t.extent is not None
    return t.extent


def _extreme(domain: list[TrackFacts], measure: str) -> int:
    values: dict[str, Callable[[TrackFacts], float]] = {
        "largest": lambda t: _e(t)[0] * _e(t)[1] * _e(t)[2],
        "smallest": lambda t: -_e(t)[0] * _e(t)[1] * _e(t)[2],
        "tallest": lambda t: _e(t)[2],
        "shortest": lambda t: -_e(t)[2],
        "leftmost": lambda t: -_c(t)[0],
        "rightmost": lambda t: _c(t)[0],
        "frontmost": lambda t: -_c(t)[1],
        "backmost": lambda t: _c(t)[1],
    }
    return max(domain, key=lambda t: (values[measure](t), -t.track_id)).track_id


def _horizontal(a: TrackFacts, b: TrackFacts) -> float:
    return math.hypot(_c(a)[0] - _c(b)[0], _c(a)[1] - _c(b)[1])


def _direction(others: list[TrackFacts], ref: TrackFacts, predicate: str) -> int | None:
    axis, sign = _AXIS[predicate]
    ranked = []
    for t in others:
        along = sign * (_c(t)[axis] - _c(ref)[axis])
        across = abs(_c(t)[1 - axis] - _c(ref)[1 - axis])
        if along > 0 and along >= CONE * across:
            ranked.append((math.atan2(across, along), _horizontal(t, ref), t.track_id))
    return min(ranked)[2] if ranked else None


def _gap(a: TrackFacts, b: TrackFacts) -> float:
    gx = max(0.0, abs(_c(a)[0] - _c(b)[0]) - (_e(a)[0] + _e(b)[0]) / 2)
    gy = max(0.0, abs(_c(a)[1] - _c(b)[1]) - (_e(a)[1] + _e(b)[1]) / 2)
    return math.hypot(gx, gy)


def _next_to(others: list[TrackFacts], ref: TrackFacts, predicate: str) -> int | None:
    return min(others, key=lambda t: (_gap(t, ref), _horizontal(t, ref), t.track_id)).track_id


def _on_top_of(others: list[TrackFacts], ref: TrackFacts, predicate: str) -> int | None:
    top = _c(ref)[2] + _e(ref)[2] / 2
    ranked = [
        (abs(_c(t)[2] - _e(t)[2] / 2 - top), t.track_id)
        for t in others
        if _c(t)[2] > _c(ref)[2] and all(abs(_c(t)[k] - _c(ref)[k]) <= _e(ref)[k] / 2 + ON_TOLERANCE for k in (0, 1))
    ]
    return min(ranked)[1] if ranked else None


def _distance(others: list[TrackFacts], ref: TrackFacts, predicate: str) -> int | None:
    sign = 1.0 if predicate == "closest_to" else -1.0
    return min(others, key=lambda t: (sign * _horizontal(t, ref), t.track_id)).track_id


_RELATE: dict[str, Callable[[list[TrackFacts], TrackFacts, str], int | None]] = {
    **{d: _direction for d in _AXIS},
    "next_to": _next_to,
    "on_top_of": _on_top_of,
    "closest_to": _distance,
    "farthest_from": _distance,
}
