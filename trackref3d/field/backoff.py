"""Query-time back-off: a query the field was not trained on is answered through what it was trained on.

Two kinds, applied in this order by :class:`~trackref3d.field.predict.FieldPredictor`:

- **lexical** (:class:`LexicalBackoff`): a query word no training text contains is replaced by the
  trained words the lexicon relates it to, and the field answers the union of those queries;
- **nearest text** (:class:`NearestTexts`): a query that is not itself a training text is answered by
  the training text nearest to it (or to one of its lexical variants) in the text encoder's sentence
  space, when their cosine similarity reaches :data:`MIN_SIMILARITY`.

The lexical back-off in detail.

A field answers the words it was trained on; "vessel" finds nothing when only "bottle" and "mug" were
trained. :class:`LexicalBackoff` knows the training texts of a field (its checkpoint's ``texts``):

- its **vocabulary**: every word of the training texts (lower-cased);
- its **terms**: the trained nouns the lexicon knows in a physical sense, every single word of the
  training texts and every training text that is itself a WordNet term (``edible fruit``).

:meth:`LexicalBackoff.variants` replaces each query word outside the vocabulary that the lexicon knows as
a physical noun by the terms :meth:`~trackref3d.language.lexicon.Lexicon.closest_trained` gives (its
synonyms or base form, else its hyponyms: a hypernym names every object under it, else its nearest
hypernym); the query itself is its first variant, then the replacements, at most :data:`MAX_VARIANTS`
texts in all (a query without such a word is its only variant).
:class:`~trackref3d.field.predict.FieldPredictor` takes the maximum logit over a query's variants.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Sequence

import torch

from trackref3d.language.lexicon import Lexicon

#: At most this many texts answer one query.
MAX_VARIANTS = 8
#: Least cosine similarity of sentence embeddings at which a query is answered by its nearest training
#: text; a higher one lets fewer rephrasings reach it. Chosen on the held-out paraphrases of SynthRef
#: seeds 0 and 1 (``docs/benchmarks.md#lexicon``, "Nearest-text threshold"; command not recorded).
MIN_SIMILARITY = 0.6
#: Queries whose nearest training text a :class:`NearestTexts` remembers (a service answers many).
NEAREST_CACHE = 4096
_WORD = re.compile(r"[a-z]+(?:-[a-z]+)*")


def _words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def _normal(text: str) -> str:
    return " ".join(text.lower().split())


class LexicalBackoff:
    """The back-off of a field trained on ``texts`` (see the module docstring)."""

    def __init__(self, lexicon: Lexicon, texts: Sequence[str]):
        self.lexicon = lexicon
        self.vocabulary = {w for t in texts for w in _words(t)}
        whole = {" ".join(_words(t)) for t in texts}
        candidates = sorted(self.vocabulary | {t for t in whole if " " in t})
        self.terms = [t for t in candidates if lexicon.physical_senses(t) and lexicon.db.synsets(t)]
        self._mapped: dict[str, list[str]] = {}

    def replacements(self, word: str) -> list[str]:
        """The trained terms an unknown ``word`` maps to ([] for a trained word or one the lexicon does not relate)."""
        word = word.lower()
        if word in self.vocabulary:
            return []
        if word not in self._mapped:
            self._mapped[word] = self.lexicon.closest_trained(word, self.terms)
        return self._mapped[word]

    def variants(self, text: str) -> list[str]:
        """The texts that answer ``text``: itself, then (when some word is unknown and related) the text
        with each unknown word replaced by its trained terms (at most :data:`MAX_VARIANTS` texts in all)."""
        spans = []
        for m in _WORD.finditer(text.lower()):
            reps = self.replacements(m.group())
            if reps:
                spans.append((m.start(), m.end(), reps))
        if not spans:
            return [text]
        out = [text]
        for choice in itertools.islice(itertools.product(*(reps for _, _, reps in spans)), MAX_VARIANTS - 1):
            pieces, last = [], 0
            for (start, end, _), rep in zip(spans, choice):
                pieces += [text[last:start], rep]
                last = end
            out.append("".join(pieces) + text[last:])
        return out


class NearestTexts:
    """The training text nearest to a query, for a field trained on ``texts``.

    A field answers its own training texts best (they are what its masks were fitted to), and a user
    rephrases them: "of the two cups, the one on the left" for "the left cup", "the box bigger in size
    than the white cup" for "the box larger than the white cup". The text encoder's sentence embeddings
    (mean-pooled, L2-normalised; all-MiniLM-L6-v2 by default, trained on paraphrase pairs) place such
    rephrasings next to each other. :meth:`nearest` gives the training text most similar to any of a
    query's candidates (the query and its lexical variants) when the cosine reaches ``min_similarity``,
    and None for a query that is itself a training text (case and spacing ignored) or that nothing
    trained resembles (it is answered as it is).

    Args:
        encoder: the field's frozen text encoder (``encode_sentences(texts) -> (B, D)``).
        texts: the field's training texts (its checkpoint's ``texts``).
        min_similarity: the least cosine similarity (default :data:`MIN_SIMILARITY`).
    """

    def __init__(self, encoder, texts: Sequence[str], min_similarity: float = MIN_SIMILARITY):
        if not -1.0 <= min_similarity <= 1.0:
            raise ValueError(f"min_similarity must be in [-1, 1], got {min_similarity}")
        self.encoder, self.min_similarity = encoder, float(min_similarity)
        self.texts = list(dict.fromkeys(t for t in texts if t.strip()))
        self._trained = {_normal(t) for t in self.texts}
        self._embeddings: torch.Tensor | None = None  # (T, D), computed on first use
        self._nearest: dict[tuple[str, ...], str | None] = {}

    def is_trained(self, text: str) -> bool:
        """Whether ``text`` is a training text (case and spacing ignored)."""
        return _normal(text) in self._trained

    def _encode(self, texts: Sequence[str]) -> torch.Tensor:
        emb = torch.as_tensor(self.encoder.encode_sentences(list(texts))).float().cpu()
        return torch.nn.functional.normalize(emb, dim=-1)

    def nearest(self, candidates: Sequence[str]) -> str | None:
        """The training text nearest to any of ``candidates`` (the query first), or None (see the class)."""
        key = tuple(candidates)
        if not key or not self.texts or self.is_trained(key[0]):
            return None
        if key not in self._nearest:
            if self._embeddings is None:
                self._embeddings = self._encode(self.texts)
            sims = self._encode(key) @ self._embeddings.T
            best = sims.max(dim=0).values
            j = int(best.argmax())
            if len(self._nearest) >= NEAREST_CACHE:
                self._nearest.pop(next(iter(self._nearest)))
            self._nearest[key] = self.texts[j] if float(best[j]) >= self.min_similarity else None
        return self._nearest[key]
