"""The shape of a query: a class phrase or a relational phrase, read from its words.

Two shapes are read, in the main style's wording (:mod:`trackref3d.language.phrasing`) and its common
variants; the parser says nothing of what the nouns mean (which noun is generic, which object a
reference names: the caller asks the lexicon and the tracks):

- **a class phrase** (:func:`class_term`): optional determiners and a noun phrase, nothing else:
  "the containers", "all the mugs", "both bottles", "vessels" give ``containers``, ``mugs``, ...;
- **a relational phrase** (:func:`parse_relational`, a :class:`Relational`): a superlative over a head
  noun ("the largest object", "the biggest object on the table", "the largest of the six objects",
  "the object furthest to the left", "of all the objects, the tallest one") or a head noun and one
  relation to a reference ("the object behind the vase", "the object that is next to the red mug",
  "the object closest to the bowl"). The predicates and measures are those of
  :mod:`trackref3d.language.predicates` (``left_of`` ... ``on_top_of``, ``closest_to``,
  ``farthest_from``; ``extreme`` with ``largest`` ... ``backmost``). "On the table", "on the tabletop"
  and "in the scene" after a phrase restate the scene and are dropped; a relation to the table itself
  ("on the left side of the table") is not read (no object is its reference).

Words are matched lower-cased, with punctuation other than hyphens and apostrophes dropped.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

#: Determiners and quantifiers a class phrase may start with, longest first.
DETERMINERS = (
    "all of the",
    "both of the",
    "each of the",
    "all the",
    "both the",
    "all",
    "both",
    "every",
    "each",
    "any",
    "the",
    "a",
    "an",
)
#: Superlative and comparative words -> the measure (:data:`~trackref3d.language.predicates.SIZE_MEASURES`,
#: :data:`~trackref3d.language.predicates.POSITION_MEASURES`).
MEASURES = {
    "largest": "largest",
    "biggest": "largest",
    "larger": "largest",
    "bigger": "largest",
    "smallest": "smallest",
    "smaller": "smallest",
    "tallest": "tallest",
    "taller": "tallest",
    "highest": "tallest",
    "shortest": "shortest",
    "shorter": "shortest",
    "lowest": "shortest",
    "least tall": "shortest",
    "leftmost": "leftmost",
    "rightmost": "rightmost",
    "frontmost": "frontmost",
    "backmost": "backmost",
    "rearmost": "backmost",
}
#: Phrases after a head noun that say a position superlative ("the object furthest to the left").
POSITION_PHRASES = {
    "furthest to the left": "leftmost",
    "farthest to the left": "leftmost",
    "furthest left": "leftmost",
    "at the far left": "leftmost",
    "on the left": "leftmost",
    "furthest to the right": "rightmost",
    "farthest to the right": "rightmost",
    "furthest right": "rightmost",
    "at the far right": "rightmost",
    "on the right": "rightmost",
    "closest to the front": "frontmost",
    "nearest the front": "frontmost",
    "nearest to the front": "frontmost",
    "in front": "frontmost",
    "furthest back": "backmost",
    "farthest back": "backmost",
    "at the back": "backmost",
}
#: Relation phrases between a head noun and its reference -> the predicate.
RELATIONS = {
    "to the left of": "left_of",
    "on the left of": "left_of",
    "on the left-hand side of": "left_of",
    "off to the left of": "left_of",
    "positioned left of": "left_of",
    "left of": "left_of",
    "to the right of": "right_of",
    "on the right of": "right_of",
    "on the right-hand side of": "right_of",
    "off to the right of": "right_of",
    "positioned right of": "right_of",
    "right of": "right_of",
    "in front of": "in_front_of",
    "positioned in front of": "in_front_of",
    "on the near side of": "in_front_of",
    "behind": "behind",
    "positioned behind": "behind",
    "on the far side of": "behind",
    "in back of": "behind",
    "next to": "next_to",
    "beside": "next_to",
    "near": "next_to",
    "close to": "next_to",
    "right by": "next_to",
    "alongside": "next_to",
    "adjacent to": "next_to",
    "on top of": "on_top_of",
    "sitting on top of": "on_top_of",
    "sitting on": "on_top_of",
    "resting on": "on_top_of",
    "on": "on_top_of",
    "closest to": "closest_to",
    "nearest to": "closest_to",
    "nearest": "closest_to",
    "farthest from": "farthest_from",
    "furthest from": "farthest_from",
    "farthest away from": "farthest_from",
    "most distant from": "farthest_from",
}
#: Phrases that restate the scene after a phrase ("the largest object on the table").
SCENE_TAILS = ("on the table", "on the tabletop", "in the scene", "of all", "overall")
#: References that are the scene, not an object.
SCENE_NOUNS = ("table", "tabletop", "table top", "scene", "floor", "room")

_JUNK = re.compile(r"[^a-z0-9' -]+")
_ARTICLE = r"(?:the|a|an)"
_HEAD = r"(?P<head>[a-z][a-z'-]*(?: [a-z][a-z'-]*){0,2}?)"
_THAT = r"(?:(?:that|which) is |that's |which's )?"


def normal_words(text: str) -> str:
    """``text`` lower-cased, punctuation other than hyphens and apostrophes dropped, spaces collapsed."""
    return " ".join(_JUNK.sub(" ", text.lower()).split())


def _alternation(phrases) -> str:
    return "|".join(re.escape(p) for p in sorted(phrases, key=lambda p: (-len(p), p)))


def _strip_tail(words: str) -> str:
    for tail in SCENE_TAILS:
        if words.endswith(f" {tail}"):
            return words[: -len(tail) - 1]
    return words


@dataclass(frozen=True)
class Relational:
    """A relational or superlative phrase.

    Attributes:
        head: the head noun phrase as said (``object``, ``objects`` for "the largest of the six objects").
        predicate: ``extreme`` (a superlative) or a relation (``left_of``, ``right_of``, ``in_front_of``,
            ``behind``, ``next_to``, ``on_top_of``, ``closest_to``, ``farthest_from``).
        measure: the superlative's measure (``largest``, ``smallest``, ``tallest``, ``shortest``,
            ``leftmost``, ``rightmost``, ``frontmost``, ``backmost``), None for a relation.
        reference: the reference phrase of a relation (``the vase``), None for a superlative.
    """

    head: str
    predicate: str
    measure: str | None = None
    reference: str | None = None


def class_term(text: str) -> str | None:
    """The noun phrase of a class phrase: ``text`` less its leading determiners (:data:`DETERMINERS`),
    at most three words; None when nothing is left or it is longer."""
    words = normal_words(text)
    for det in DETERMINERS:
        if words.startswith(f"{det} "):
            words = words[len(det) + 1 :]
            break
    if words.startswith("the "):  # "all of the" was consumed above; "both the" likewise
        words = words[4:]
    n = len(words.split())
    return words if 1 <= n <= 3 and words not in DETERMINERS else None


_SUPERLATIVE = re.compile(rf"^the (?P<sup>{_alternation(MEASURES)}) {_HEAD}$")
_SUPERLATIVE_OF = re.compile(rf"^the (?P<sup>{_alternation(MEASURES)}) of (?:all )?the (?:[a-z]+ )?{_HEAD}$")
_OF_ALL = re.compile(rf"^of (?:all )?the (?:[a-z]+ )?{_HEAD},? the (?P<sup>{_alternation(MEASURES)}) one$")
_OF_ALL_POSITION = re.compile(rf"^of (?:all )?the (?:[a-z]+ )?{_HEAD},? the one (?P<pos>{_alternation(POSITION_PHRASES)})$")
_POSITION = re.compile(rf"^the {_HEAD} (?P<pos>{_alternation(POSITION_PHRASES)})$")
_RELATION = re.compile(rf"^the {_HEAD} {_THAT}(?P<rel>{_alternation(RELATIONS)}) (?P<ref>{_ARTICLE} [a-z].*)$")


def parse_relational(text: str) -> Relational | None:
    """The :class:`Relational` that ``text`` says, or None (another shape: a class phrase, a
    description with several modifiers, a relation to the table)."""
    words = _strip_tail(normal_words(text))
    for pattern in (_SUPERLATIVE, _SUPERLATIVE_OF, _OF_ALL):
        m = pattern.match(words)
        if m:
            return Relational(m["head"], "extreme", MEASURES[m["sup"]])
    for pattern in (_OF_ALL_POSITION, _POSITION):
        m = pattern.match(words)
        if m:
            return Relational(m["head"], "extreme", POSITION_PHRASES[m["pos"]])
    m = _RELATION.match(words)
    if m is None:
        return None
    ref = m["ref"]
    bare = ref.split(" ", 1)[1]
    if any(bare == s or bare.endswith(f" of the {s}") for s in SCENE_NOUNS) or " of the " in bare:
        return None  # a place on the table ("on the left side of the table"), no object
    if any(w in MEASURES for w in m["head"].split()):
        return None  # a superlative and a relation together: not one relation over every track
    return Relational(m["head"], RELATIONS[m["rel"]], None, ref)
