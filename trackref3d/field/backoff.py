"""Query-time lexical back-off: a query word no training text contains is replaced by the trained words
the lexicon relates it to, and the field answers the union of those queries.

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

from trackref3d.language.lexicon import Lexicon

#: At most this many texts answer one query.
MAX_VARIANTS = 8
_WORD = re.compile(r"[a-z]+(?:-[a-z]+)*")


def _words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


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
