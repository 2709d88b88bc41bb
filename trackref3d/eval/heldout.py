"""SynthRef query groups held out from training: queries that name a class, and relational queries
whose head is a generic noun.

Both are built from a scene's ground truth (a loaded :class:`~trackref3d.synth.SynthRef`, read for its
``objects``) and the WordNet lexicon's **test half** (``LexiconConfig(split="test-half")``), and leave
out what any training text of the scene says (``trained``: every training text of every dataset the
evaluated fields were trained on), as the ``lexical`` group of ``benchmarks/field_bench.py`` does:

- ``class`` (:func:`class_queries`): ``the <word>`` for every word of the test half that names two or
  more of the scene's objects: a hypernym of their categories' senses (``container`` for a bottle and a
  box), the plural of a category with two or more instances (``mugs``) or the plural of such a
  hypernym (``containers``), and that no training text contains. Its target is every object whose
  category's sense the lexicon relates the word to as a synonym or a hypernym
  (:meth:`~trackref3d.language.lexicon.Lexicon.relation`; a plural is read through its base form).
- ``relational`` (:func:`relational_queries`): a superlative over every object ("the largest object",
  "the largest object on the table") or one relation to another object ("the object behind the vase",
  "the object that is next to the red mug"), worded by the ``main`` style
  (:class:`~trackref3d.language.phrasing.Phrasing`) with the scene's generic noun for its head: the
  generic noun (:attr:`~trackref3d.language.lexicon.Sense.generic`, WordNet's level below ``physical
  entity``) that the test half gives most of the scene's objects (``object``; it is not in the train
  half, so the consensus's descriptions with other heads never use it). A form is kept when it picks
  out its object alone among all objects (:meth:`~trackref3d.language.predicates.Layout.is_unique`:
  every other object fails it even loosely; the reference named by its category, else its colour and
  category, when that is unique), and a text when no training text is it (the consensus's own
  engine says some superlatives over every object: those are trained, not held out). Relations:
  left of, right of, in front of, behind, next to, on, closest to, farthest from.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence

import numpy as np

from trackref3d.eval.base import Query
from trackref3d.language.lexicon import Lexicon, Sense
from trackref3d.language.phrasing import Phrasing
from trackref3d.language.predicates import (
    DIRECTIONS,
    POSITION_MEASURES,
    SIZE_MEASURES,
    Clause,
    Layout,
    ObjectFacts,
    Thresholds,
)

#: Wordings kept per logical form of a ``relational`` query (the first of the main style's templates).
VARIANTS = 2
#: The relation predicates a ``relational`` query may say between a generic head and its reference.
RELATIONS = (*DIRECTIONS, "next_to", "on_top_of", "closest_to", "farthest_from")


def _normal(text: str) -> str:
    return " ".join(text.lower().split())


def contains(text: str, phrase: str) -> bool:
    """Whether ``text`` says ``phrase`` as whole words (case and spacing ignored)."""
    return f" {_normal(phrase)} " in f" {_normal(text)} "


def category_senses(
    lexicon: Lexicon, categories: Iterable[str], similarity: Callable[[str, Sequence[str]], np.ndarray] | None = None
) -> dict[str, Sense | None]:
    """The lexicon's sense of each category, the scene's other categories as context (``similarity``:
    :func:`~trackref3d.language.lexicon.encoder_similarity`, None: WordNet's order and votes only)."""
    cats = sorted(set(categories))
    return {c: lexicon.sense(c, None, similarity, context=[d for d in cats if d != c]) for c in cats}


def class_queries(synth, trained: Iterable[str], lexicon: Lexicon, senses: Mapping[str, Sense | None]) -> list[Query]:
    """The ``class`` group of one scene (the module docstring); ``lexicon`` is the test half, ``senses``
    its sense per category (:func:`category_senses`)."""
    trained = list(trained)
    count = Counter(o.category for o in synth.objects)
    words: dict[str, None] = {}
    for cat, sense in sorted(senses.items()):
        if sense is None:
            continue
        for h in sense.hypernyms:
            words[h] = None
            words.update(dict.fromkeys(p for p in lexicon.db.plurals(h) if lexicon.keeps(p)))
        if count[cat] >= 2:
            words.update(dict.fromkeys(sense.plurals))
    out: list[Query] = []
    for w in sorted(words):
        if any(contains(t, w) for t in trained):
            continue
        ids = tuple(
            o.id
            for o in synth.objects
            if (s := senses.get(o.category)) is not None and lexicon.relation(w, s.offset) in ("synonym", "hypernym")
        )
        if len(ids) >= 2:
            out.append(Query(f"the {w}", "class", ids, target=f"the {w}", id=f"class:{len(out)}"))
    return out


def generic_noun(lexicon: Lexicon, senses: Mapping[str, Sense | None], categories: Iterable[str]) -> str | None:
    """The generic noun the test half gives most of the objects (``categories``, one per object), or None."""
    votes = Counter(g for c in categories if (s := senses.get(c)) is not None for g in s.generic if lexicon.keeps(g))
    if not votes:
        return None
    return min(votes, key=lambda g: (-votes[g], g))


def relational_queries(
    synth,
    trained: Iterable[str],
    lexicon: Lexicon,
    senses: Mapping[str, Sense | None],
    thresholds: Thresholds | None = None,
) -> list[Query]:
    """The ``relational`` group of one scene (the module docstring); ``lexicon`` is the test half,
    ``senses`` its sense per category (:func:`category_senses`)."""
    head = generic_noun(lexicon, senses, [o.category for o in synth.objects])
    if head is None or len(synth.objects) < 2:
        return []
    trained_texts = {_normal(t) for t in trained}
    facts = [ObjectFacts(o.id, o.category, o.color, o.centroid, o.size) for o in synth.objects]
    lay = Layout(facts, None, thresholds or Thresholds())
    phrasing = Phrasing("main", [o.category for o in synth.objects], table=True)
    named = (head, None)
    found: dict[str, tuple[int, ...]] = {}
    for o in facts:
        texts: list[str] = []
        for measure in SIZE_MEASURES + POSITION_MEASURES:
            if lay.is_unique(o.id, [Clause("extreme", measure, domain=(None, None))]):
                said = phrasing.extreme(measure, named, len(facts))
                texts += [*said[:VARIANTS], f"{said[0]} on the table"]
        for z in lay.neighbours(o):
            mention = lay.mention(z)
            if mention is None:
                continue
            for predicate in RELATIONS:
                if predicate in ("closest_to", "farthest_from"):
                    if lay.is_unique(o.id, [Clause(predicate, references=(mention,), domain=(None, None))]):
                        texts += phrasing.closest(predicate, named, mention)[:VARIANTS]
                elif lay.is_unique(o.id, [Clause(predicate, references=(mention,))]):
                    texts += phrasing.with_modifiers(named, [Clause(predicate, references=(mention,))], limit=VARIANTS)
        for t in texts:
            if _normal(t) not in trained_texts:
                found.setdefault(t, (o.id,))
    return [Query(t, "relational", ids, target=t, id=f"relational:{i}") for i, (t, ids) in enumerate(found.items())]
