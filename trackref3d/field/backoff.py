"""Query-time back-off: a query the field was not trained on is answered through what it was trained on.

Two kinds, applied in this order by :class:`~trackref3d.field.resolve.TextResolver` (for the field's
predictor, :class:`~trackref3d.field.predict.FieldPredictor`; numpy only, no torch):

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
The word mappings and nearest texts looked up are remembered in a byte-bounded
:class:`~trackref3d.field.store.ResponseStore` (the predictor's own, when it built the back-off).
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Sequence

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.field.store import ResponseStore
from trackref3d.language.lexicon import Lexicon

#: At most this many texts answer one query.
MAX_VARIANTS = 8
#: Least cosine similarity of sentence embeddings at which a query is answered by its nearest training
#: text; a higher one lets fewer rephrasings reach it. Chosen on the held-out paraphrases of SynthRef
#: seeds 0 and 1 (``docs/benchmarks.md#lexicon``, "Nearest-text threshold"; command not recorded).
MIN_SIMILARITY = 0.6
#: Bytes of remembered word mappings and nearest texts of a back-off built without a store of its own.
MEMO_BYTES = 2**22
_WORD = re.compile(r"[a-z]+(?:-[a-z]+)*")


def _words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


def normal_text(text: str) -> str:
    """``text`` lower-cased with its whitespace collapsed (how training texts are compared)."""
    return " ".join(text.lower().split())


def as_array(values) -> np.ndarray:
    """float32 ``(B, D)`` array of an encoder's output (a numpy array, or a torch tensor on any device)."""
    if hasattr(values, "detach"):
        values = values.detach().float().cpu().numpy()
    return np.asarray(values, dtype=np.float32)


def unit_rows(values: np.ndarray) -> np.ndarray:
    """Rows of ``values`` divided by their L2 norm (at least 1e-12), float32."""
    values = np.asarray(values, dtype=np.float32)
    norms = np.linalg.norm(values, axis=-1, keepdims=True)
    return values / np.maximum(norms, np.float32(1e-12))


class LexicalBackoff:
    """The back-off of a field trained on ``texts`` (see the module docstring); the word mappings it
    looked up are remembered in ``memo`` (a :class:`~trackref3d.field.store.ResponseStore`, by default
    one of :data:`MEMO_BYTES`)."""

    def __init__(self, lexicon: Lexicon, texts: Sequence[str], memo: ResponseStore | None = None):
        self.lexicon = lexicon
        self.vocabulary = {w for t in texts for w in _words(t)}
        whole = {" ".join(_words(t)) for t in texts}
        candidates = sorted(self.vocabulary | {t for t in whole if " " in t})
        self.terms = [t for t in candidates if lexicon.physical_senses(t) and lexicon.db.synsets(t)]
        self.memo = ResponseStore(MEMO_BYTES) if memo is None else memo

    def replacements(self, word: str) -> list[str]:
        """The trained terms an unknown ``word`` maps to ([] for a trained word or one the lexicon does not relate)."""
        word = word.lower()
        if word in self.vocabulary:
            return []
        key = ("lexical", word)
        found = self.memo.get(key)
        if found is None:
            found = tuple(self.lexicon.closest_trained(word, self.terms))
            self.memo.put(key, found)
        return list(found)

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
        encoder: the field's frozen text encoder (``encode_sentences(texts) -> (B, D)``, a tensor or an
            array), or a function ``texts -> (B, D)`` array; it embeds the queries (and the training
            texts when ``embeddings`` is not given).
        texts: the field's training texts (its checkpoint's ``texts``); empty ones are left out.
        min_similarity: the least cosine similarity (default :data:`MIN_SIMILARITY`).
        embeddings: (T, D) sentence embeddings of the non-empty ``texts`` in order (default: computed
            on first use).
        memo: where the nearest text of each candidate list is remembered (default: a store of
            :data:`MEMO_BYTES`).
    """

    def __init__(
        self,
        encoder,
        texts: Sequence[str],
        min_similarity: float = MIN_SIMILARITY,
        *,
        embeddings: np.ndarray | None = None,
        memo: ResponseStore | None = None,
    ):
        if not -1.0 <= min_similarity <= 1.0:
            raise ValueError(f"min_similarity must be in [-1, 1], got {min_similarity}")
        self.encoder, self.min_similarity = encoder, float(min_similarity)
        self._embed: Callable | None = getattr(encoder, "encode_sentences", encoder)
        if self._embed is None and embeddings is None:
            raise ValueError("NearestTexts needs an encoder or the training texts' embeddings")
        self.texts = list(dict.fromkeys(t for t in texts if t.strip()))
        self._trained = {normal_text(t) for t in self.texts}
        self._embeddings: np.ndarray | None = None  # (T, D) unit rows, computed on first use
        if embeddings is not None:
            emb = as_array(embeddings)
            if emb.ndim != 2 or len(emb) != len(self.texts):
                raise ValueError(f"embeddings must be ({len(self.texts)}, D), one row per training text, got {emb.shape}")
            self._embeddings = unit_rows(emb)
        self.memo = ResponseStore(MEMO_BYTES) if memo is None else memo

    def is_trained(self, text: str) -> bool:
        """Whether ``text`` is a training text (case and spacing ignored)."""
        return normal_text(text) in self._trained

    def _encode(self, texts: Sequence[str]) -> np.ndarray:
        if self._embed is None:
            raise ConfigError("nearest_text", "no text encoder to embed the query with (only the training texts' embeddings)")
        return unit_rows(as_array(self._embed(list(texts))))

    def best(self, candidates: Sequence[str]) -> tuple[str | None, float | None]:
        """``(nearest training text or None, its cosine similarity)`` for ``candidates`` (the query
        first); ``(None, None)`` for a training text, no candidates or no training texts."""
        return self.best_many([candidates])[0]

    def best_many(self, lists: Sequence[Sequence[str]]) -> list[tuple[str | None, float | None]]:
        """:meth:`best` of each candidate list, the lists not remembered embedded in one encoder call."""
        out: list[tuple[str | None, float | None] | None] = []
        todo: dict[tuple[str, ...], list[int]] = {}
        for k, candidates in enumerate(lists):
            key = tuple(candidates)
            found: tuple[str | None, float | None] | None = (None, None)
            if key and self.texts and not self.is_trained(key[0]):
                found = self.memo.get(("nearest", key))
                if found is None:
                    todo.setdefault(key, []).append(k)
            out.append(found)
        if todo:
            if self._embeddings is None:
                self._embeddings = self._encode(self.texts)
            flat = list(dict.fromkeys(t for key in todo for t in key))
            sims = self._encode(flat) @ self._embeddings.T  # (candidates, training texts)
            where = {t: i for i, t in enumerate(flat)}
            for key, ks in todo.items():
                best = sims[[where[t] for t in key]].max(axis=0)
                j = int(best.argmax())
                sim = float(best[j])
                found = (self.texts[j] if sim >= self.min_similarity else None, sim)
                self.memo.put(("nearest", key), found)
                for k in ks:
                    out[k] = found
        return [o if o is not None else (None, None) for o in out]

    def nearest(self, candidates: Sequence[str]) -> str | None:
        """The training text nearest to any of ``candidates`` (the query first), or None (see the class)."""
        return self.best(candidates)[0]
