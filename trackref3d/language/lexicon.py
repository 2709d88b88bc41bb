"""Lexical knowledge of object names from WordNet 3.0 (:mod:`trackref3d.language.wordnet`): a track's
sense, and the words that name it at other granularities.

**Sense selection** (:meth:`Lexicon.sense`). WordNet's first sense is often not the object on a table
(``plate``: home plate; ``banana``: the banana tree; ``glass``: the material). The candidates are the
label's noun senses in the physical lexicographer files (:data:`PHYSICAL_LEXNAMES`: artifacts, foods,
plants, natural objects, animals, people; and the top synsets under ``physical entity``: ``person``); a
multi-word label without one takes its last word's (``wine glass`` -> ``glass``); each scores

    score(s) = VOTE_WEIGHT x (share of the track's masks whose label the lexicon relates to s and
                              not to every candidate: "plates" says nothing of which plate)
             + cos(label, gloss'(s))                        (the scene's text encoder, sentence embeddings)
             + CONTEXT_WEIGHT x mean over the scene's other labels c of cos(c, gloss'(s))
             - RANK_PENALTY x (rank of s in WordNet's sense order)

with gloss'(s) the gloss's first clause (before ``;``, examples dropped) without the label's own word
(a gloss that says the word, "a main course served on a plate", is otherwise near it whatever it
means); the best wins (ties: WordNet's order). The rank term keeps WordNet's common senses (a cup is a
container, not a trophy) and the gloss term skips its rare first ones; the picks for SynthRef's and
the 80 COCO names are in ``docs/benchmarks.md#lexicon`` (``benchmarks/lexicon_senses.py --markdown``).
A label with no physical sense has no sense: it gets no lexical texts and its aliases fall back to the
cosine rule.

**The words of a sense** (:class:`Sense`):

- ``synonyms``: the sense's other lemma names;
- ``hypernyms``: up to ``hypernym_levels`` (default 3) levels of hypernyms, nearest first, each level the
  first lemma of every hypernym there, keeping only hypernyms in the sense's own lexicographer file and
  at least :data:`MIN_HYPERNYM_DEPTH` (6) levels below ``entity``. WordNet's levels 0-5 hold the
  lexicographer files' top synsets (``physical entity``, ``object``, ``whole``, ``artifact``, ``food``,
  ``instrumentality``, ``produce``, ``creation``): they name most of a scene, not an object;
- ``generic``: the first lemma of each of the sense's hypernyms at WordNet depth 2, the level below
  ``physical entity`` (``object`` for whole things, ``matter`` for masses such as a dish of food): the
  noun a person uses for "some object";
- ``plurals``: of the label (:meth:`~trackref3d.language.wordnet.WordNet.plurals`).

**Relations** (:meth:`Lexicon.relation`): a label is a ``synonym`` of a sense when one of its senses is
the sense, a ``hypernym`` when one of its senses is an ancestor of the sense (below WordNet depth 2:
not ``entity`` / ``physical entity``), a ``hyponym`` when the sense is an ancestor of one of its senses;
a compound WordNet lacks (``ceramic mug``) is a hyponym of what its head noun names.

**Held-out halves** (``LexiconConfig.split``): ``train-half`` keeps only the lexical words whose
SHA-256 is even and ``test-half`` only the odd ones, so a benchmark can train on one half of the
lexicon's words and evaluate on the other; ``all`` (default) keeps every word.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.language.wordnet import Synset, WordNet, wordnet

PHYSICAL_LEXNAMES = ("noun.artifact", "noun.food", "noun.plant", "noun.object", "noun.animal", "noun.person")
MIN_HYPERNYM_DEPTH = 6
GENERIC_DEPTH = 2
VOTE_WEIGHT = 3.0
RANK_PENALTY = 0.05
CONTEXT_WEIGHT = 0.5
ALIAS_RULES = ("cosine", "relation")
SPLITS = ("all", "train-half", "test-half")
LEXICONS = ("wordnet", "none")


@dataclass(frozen=True)
class LexiconConfig:
    """Options of the lexicon.

    Attributes:
        aliases: ``cosine`` (the consensus's cosine rule, the default) or ``relation`` (a detector label
            joins a track's aliases when the lexicon relates it to the track's sense, whatever its cosine;
            :mod:`trackref3d.consensus.aliases`, which says how the default was chosen).
        hypernym_levels: hypernym levels given per sense (0: none).
        split: ``all``, ``train-half`` or ``test-half`` (the module docstring).
    """

    aliases: str = "cosine"
    hypernym_levels: int = 3
    split: str = "all"

    def __post_init__(self) -> None:
        if self.aliases not in ALIAS_RULES:
            raise ConfigError("lexicon.aliases", f"must be one of {', '.join(ALIAS_RULES)}, got {self.aliases!r}")
        v = self.hypernym_levels
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 10:
            raise ConfigError("lexicon.hypernym_levels", f"must be a whole number in [0, 10], got {v!r}")
        if self.split not in SPLITS:
            raise ConfigError("lexicon.split", f"must be one of {', '.join(SPLITS)}, got {self.split!r}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Sense:
    """The sense picked for a label and its words (see the module docstring).

    Attributes:
        label: the label it was picked for.
        name: WordNet's name of the synset (``plate.n.04``: its first lemma and that lemma's sense number).
        offset: its offset in ``data.noun``.
        lexname: its lexicographer file.
        gloss: its definition.
        synonyms, hypernyms, generic, plurals: its words, after the split.
    """

    label: str
    name: str
    offset: int
    lexname: str
    gloss: str
    synonyms: tuple[str, ...]
    hypernyms: tuple[str, ...]
    generic: tuple[str, ...]
    plurals: tuple[str, ...]

    @property
    def texts(self) -> tuple[str, ...]:
        """The training texts the sense gives its track: synonyms, hypernyms, plurals."""
        return tuple(dict.fromkeys((*self.synonyms, *self.hypernyms, *self.plurals)))

    @property
    def heads(self) -> tuple[str, ...]:
        """The nouns descriptions may name the track by besides its label: synonyms, hypernyms, generic."""
        return tuple(dict.fromkeys((*self.synonyms, *self.hypernyms, *self.generic)))

    def to_dict(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        """One line for reports: ``mug.n.04; synonyms -; hypernyms drinking vessel, vessel, container``."""
        return f"{self.name}; synonyms {', '.join(self.synonyms) or '-'}; hypernyms {', '.join(self.hypernyms) or '-'}"


def _half(word: str) -> int:
    return hashlib.sha256(word.encode("utf-8")).digest()[0] & 1


def _gloss_clause(gloss: str, label: str) -> str:
    """The gloss's first clause without the words of ``label`` (nor their inflections)."""
    first = gloss.split(";")[0]
    for w in label.split():
        first = re.sub(rf"\b{re.escape(w)}\w*\b", "", first, flags=re.IGNORECASE)
    return " ".join(first.split())


def _normal(label: str) -> str:
    return " ".join(str(label).replace("_", " ").lower().split())


class Lexicon:
    """Senses and lexical relations over a WordNet database (default: :func:`~trackref3d.language.wordnet.wordnet`)."""

    def __init__(self, config: LexiconConfig = LexiconConfig(), db: WordNet | None = None):
        if not isinstance(config, LexiconConfig):
            raise ConfigError("lexicon", f"config must be a LexiconConfig, got {type(config).__name__}")
        self.config = config
        self.db = db if db is not None else wordnet()
        self._up: dict[int, frozenset[int]] = {}
        self._physical_entity: frozenset[int] | None = None

    @property
    def source(self) -> str:
        return "wordnet-3.0"

    def keeps(self, word: str) -> bool:
        """Whether ``word`` is in this lexicon's half (always, with split ``all``)."""
        if self.config.split == "all":
            return True
        return _half(_normal(word)) == (0 if self.config.split == "train-half" else 1)

    # relations -------------------------------------------------------------------------------------

    def ancestors(self, offset: int) -> frozenset[int]:
        """Every hypernym of the synset, transitively (the synset excluded)."""
        got = self._up.get(offset)
        if got is None:
            out: set[int] = set()
            for u in self.db.synset(offset).hypernyms:
                out.add(u)
                out |= self.ancestors(u)
            got = self._up[offset] = frozenset(out)
        return got

    def is_physical(self, synset: Synset) -> bool:
        """In a lexicographer file of :data:`PHYSICAL_LEXNAMES`, or a top synset (``noun.Tops``: ``person``,
        ``plant`` the organism) under ``physical entity``."""
        if synset.lexname in PHYSICAL_LEXNAMES:
            return True
        if synset.lexname != "noun.Tops":
            return False
        if self._physical_entity is None:
            self._physical_entity = frozenset(self.db.index.get("physical entity", ()))
        return bool(self._physical_entity & self.ancestors(synset.offset))

    def physical_senses(self, label: str) -> list[Synset]:
        """The label's physical noun senses (:meth:`is_physical`), in WordNet's order; a multi-word label
        with none (WordNet lacks it, or knows only a non-physical sense: ``traffic light`` the signal)
        takes its last word's."""
        label = _normal(label)
        found = [s for s in self.db.synsets(label) if self.is_physical(s)]
        if not found and " " in label:
            found = [s for s in self.db.synsets(label.rsplit(" ", 1)[1]) if self.is_physical(s)]
        return found

    def relation(self, label: str, sense: int) -> str | None:
        """How ``label`` relates to the synset at offset ``sense``: ``synonym``, ``hypernym``, ``hyponym`` or None.
        A multi-word label WordNet lacks is a hyponym of what its head noun (last word) is a synonym or
        hyponym of (``ceramic mug``, ``cardboard box``)."""
        label = _normal(label)
        senses = self.db.synsets(label)
        if not senses and " " in label:
            return "hyponym" if self.relation(label.rsplit(" ", 1)[1], sense) in ("synonym", "hyponym") else None
        if any(s.offset == sense for s in senses):
            return "synonym"
        up = self.ancestors(sense)
        if any(s.offset in up and self.db.depth(s.offset) >= GENERIC_DEPTH for s in senses):
            return "hypernym"
        if any(sense in self.ancestors(s.offset) for s in senses):
            return "hyponym"
        return None

    # senses ----------------------------------------------------------------------------------------

    def sense(
        self,
        label: str,
        label_histogram: Mapping[str, int] | None = None,
        similarity: Callable[[str, Sequence[str]], np.ndarray] | None = None,
        context: Sequence[str] = (),
    ) -> Sense | None:
        """The sense of a track labelled ``label`` (module docstring), None without a physical sense.

        Args:
            label: the track's canonical label.
            label_histogram: raw label -> masks carrying it (the track's other labels vote).
            similarity: ``similarity(text, texts)`` -> (len(texts),) cosines (:func:`encoder_similarity`);
                None: no gloss or context term.
            context: the scene's other labels.
        """
        label = _normal(label)
        cands = self.physical_senses(label)
        if not cands:
            return None
        scores = np.array([-RANK_PENALTY * i for i in range(len(cands))], np.float64)
        hist = {_normal(k): int(v) for k, v in (label_histogram or {}).items() if _normal(k)}
        total = sum(hist.values())
        if len(cands) > 1 and total:
            for lab, n in hist.items():
                votes = np.array([lab != label and self.relation(lab, s.offset) is not None for s in cands])
                if votes.any() and not votes.all():  # a label relating to every sense (an inflection) says nothing
                    scores += VOTE_WEIGHT * votes * n / total
        if len(cands) > 1 and similarity is not None:
            glosses = [_gloss_clause(s.gloss, label) for s in cands]
            scores += np.asarray(similarity(label, glosses), np.float64)
            others = [c for c in dict.fromkeys(_normal(c) for c in context) if c and c != label]
            if others:
                scores += CONTEXT_WEIGHT * np.mean([similarity(c, glosses) for c in others], axis=0)
        best = cands[int(np.argmax(scores))]
        return self.describe(label, best)

    def describe(self, label: str, synset: Synset) -> Sense:
        """The :class:`Sense` of ``synset`` for ``label``: its words (module docstring) after the split."""
        label = _normal(label)
        keep = self.keeps
        synonyms = tuple(w for w in synset.lemmas if w != label and keep(w))
        hypernyms: list[str] = []
        level = [synset]
        for _ in range(self.config.hypernym_levels):
            level = [
                self.db.synset(u)
                for s in level
                for u in s.hypernyms
                if self.db.synset(u).lexname == synset.lexname and self.db.depth(u) >= MIN_HYPERNYM_DEPTH
            ]
            if not level:
                break
            hypernyms += [s.head for s in level]
        generic = [self.db.synset(u).head for u in sorted(self.ancestors(synset.offset)) if self.db.depth(u) == GENERIC_DEPTH]
        head_number = self.db.index.get(synset.head, (synset.offset,)).index(synset.offset) + 1
        return Sense(
            label=label,
            name=f"{synset.head.replace(' ', '_')}.n.{head_number:02d}",
            offset=synset.offset,
            lexname=synset.lexname,
            gloss=synset.gloss,
            synonyms=synonyms,
            hypernyms=tuple(w for w in dict.fromkeys(hypernyms) if w != label and keep(w)),
            generic=tuple(w for w in dict.fromkeys(generic) if w != label and keep(w)),
            plurals=tuple(p for p in self.db.plurals(label) if keep(p)),
        )

    # back-off --------------------------------------------------------------------------------------

    def closest_trained(self, word: str, trained: Iterable[str]) -> list[str]:
        """The trained terms that ``word`` names, in ``trained``'s order: those sharing a physical sense
        with it (synonyms, its base form), else those under one of its senses (a hypernym names every
        object under it), else the nearest of those above it (the deepest hypernym trained); [] when the
        lexicon relates none."""
        word = _normal(word)
        pool = [t for t in dict.fromkeys(_normal(t) for t in trained) if t and t != word]
        senses = [s for s in self.db.synsets(word) if self.is_physical(s)]
        if not senses or not pool:
            return []
        mine = {s.offset for s in senses}
        mine_up = set().union(*(self.ancestors(s.offset) for s in senses))
        same, below, above = [], [], []
        for t in pool:
            theirs = self.physical_senses(t)
            if any(s.offset in mine for s in theirs):
                same.append(t)
            elif any(mine & self.ancestors(s.offset) for s in theirs):
                below.append(t)
            else:
                ups = [self.db.depth(s.offset) for s in theirs if s.offset in mine_up]
                if ups:
                    above.append((-max(ups), t))
        if same or below:
            return same or below
        return [min(above)[1]] if above else []


def encoder_similarity(encoder) -> Callable[[str, Sequence[str]], np.ndarray]:
    """``similarity(text, texts)``: cosines of the encoder's sentence embeddings (a TextEncoder)."""

    def similarity(text: str, texts: Sequence[str]) -> np.ndarray:
        emb = encoder.encode_sentences([text, *texts])
        if hasattr(emb, "detach"):
            emb = emb.detach().float().cpu().numpy()
        emb = np.asarray(emb, np.float64)
        emb = emb / np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
        return emb[1:] @ emb[0]

    return similarity


def load_lexicon(name: str | Lexicon | None, config: LexiconConfig = LexiconConfig()) -> Lexicon | None:
    """``wordnet``: a :class:`Lexicon` over the installed WordNet (LexiconError naming the fix when it is
    missing); ``none`` or None: no lexicon; a Lexicon is returned as it is."""
    if name is None or isinstance(name, Lexicon):
        return name
    if name not in LEXICONS:
        raise ConfigError("--lexicon", f"unknown lexicon {name!r} (choose from {', '.join(LEXICONS)})")
    return None if name == "none" else Lexicon(config)
