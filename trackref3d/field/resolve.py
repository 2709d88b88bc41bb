"""Text resolution: which texts a field runs for a query, and why.

A query is answered by one of, in this order of preference:

1. **the nearest training text** (``nearest_text``; :class:`~trackref3d.field.backoff.NearestTexts`):
   a query that is not itself a training text is answered by the training text nearest to it, or to
   one of its lexical variants, in the text encoder's sentence space, when their cosine similarity
   reaches :data:`~trackref3d.field.backoff.MIN_SIMILARITY`;
2. **its lexical variants** (``lexicon``; :class:`~trackref3d.field.backoff.LexicalBackoff`): the
   query and the texts with its untrained words replaced by the trained words the lexicon relates
   them to; the field answers the maximum over them;
3. **the query itself** (a training text, or one no back-off changes).

:class:`TextResolver` works on plain data: the training texts, a lexicon, and for the nearest text the
training texts' sentence embeddings and a function embedding queries, both as arrays. It imports no
torch. Each query's outcome is a :class:`Resolution`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.field.backoff import MIN_SIMILARITY, LexicalBackoff, NearestTexts, normal_text
from trackref3d.field.store import ResponseStore
from trackref3d.language.lexicon import Lexicon

#: How a query was resolved (:attr:`Resolution.how`).
How = Literal["trained", "as-is", "lexical", "nearest"]


@dataclass(frozen=True)
class Resolution:
    """How one query is answered.

    Attributes:
        query: the query as given.
        how: ``trained`` (a training text, case and spacing ignored: run as it is), ``nearest`` (run as
            the training text :attr:`nearest`), ``lexical`` (run as each of :attr:`answers`, whose
            maximum answers it) or ``as-is`` (not trained, no back-off changed it).
        answers: the texts the field runs for it (the query's logits are their maximum).
        variants: its lexical variants, the query first (only the query without the lexical back-off).
        nearest: the nearest training text when ``how`` is ``nearest``, else None.
        similarity: the cosine similarity of the closest training text found (None when nearest-text
            resolution did not run), whether or not it reached the threshold.
    """

    query: str
    how: How
    answers: tuple[str, ...]
    variants: tuple[str, ...]
    nearest: str | None = None
    similarity: float | None = None


def lazy_backoff(
    load: Callable[[], Lexicon | None], texts: list[str], memo: ResponseStore | None
) -> Callable[[], LexicalBackoff | None]:
    """A function building the lexical back-off of ``texts`` over the lexicon ``load`` gives."""

    def build() -> LexicalBackoff | None:
        lex = load()
        return None if lex is None else LexicalBackoff(lex, texts, memo)

    return build


class TextResolver:
    """Resolves queries against a field's training texts (see the module docstring).

    Args:
        texts: the field's training texts (none: every query is run as it is, whatever is asked).
        backoff: the lexical back-off, or a function building it when a query first asks for it
            (returning None: no lexicon), or None (no lexical back-off).
        nearest: the nearest-text back-off, or None.
        lexicon, nearest_text: whether a query uses each back-off when it does not say (default:
            whether it is there).
    """

    def __init__(
        self,
        texts: Sequence[str],
        *,
        backoff: LexicalBackoff | Callable[[], LexicalBackoff | None] | None = None,
        nearest: NearestTexts | None = None,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
    ) -> None:
        self.texts = list(texts)
        self._trained = {normal_text(t) for t in self.texts}
        self._backoff = backoff
        self.nearest = nearest
        self.lexicon = backoff is not None if lexicon is None else bool(lexicon)
        self.nearest_text = nearest is not None if nearest_text is None else bool(nearest_text)

    @classmethod
    def of(
        cls,
        texts: Sequence[str],
        *,
        lexicon: Lexicon | Callable[[], Lexicon | None] | None = None,
        embeddings: np.ndarray | None = None,
        embed: Callable[[list[str]], np.ndarray] | None = None,
        min_similarity: float = MIN_SIMILARITY,
        memo: ResponseStore | None = None,
        use_lexicon: bool | None = None,
        use_nearest: bool | None = None,
    ) -> TextResolver:
        """The resolver of a field trained on ``texts`` from plain data: a ``lexicon`` (or a function
        loading it on first use), and for the nearest text the (T, D) ``embeddings`` of the non-empty
        ``texts`` and/or ``embed`` (``texts -> (B, D)`` array; needed for any query that is not a
        training text). ``memo`` holds what the back-offs looked up; ``use_lexicon`` and ``use_nearest``
        are the defaults of :meth:`resolve` (default: whether each back-off is there)."""
        texts = list(texts)
        backoff: LexicalBackoff | Callable[[], LexicalBackoff | None] | None = None
        if isinstance(lexicon, Lexicon):
            backoff = LexicalBackoff(lexicon, texts, memo)
        elif lexicon is not None:
            backoff = lazy_backoff(lexicon, texts, memo)
        nearest = None
        if embed is not None or embeddings is not None:
            nearest = NearestTexts(embed, texts, min_similarity, embeddings=embeddings, memo=memo)
        return cls(texts, backoff=backoff, nearest=nearest, lexicon=use_lexicon, nearest_text=use_nearest)

    @property
    def backoff(self) -> LexicalBackoff | None:
        """The lexical back-off (built now when it was given as a function), or None."""
        if self._backoff is not None and not isinstance(self._backoff, LexicalBackoff):
            self._backoff = self._backoff()
        return self._backoff

    @property
    def loaded_backoff(self) -> LexicalBackoff | None:
        """The lexical back-off when it is built (None before its first use or without one)."""
        return self._backoff if isinstance(self._backoff, LexicalBackoff) else None

    def is_trained(self, text: str) -> bool:
        """Whether ``text`` is a training text (case and spacing ignored)."""
        return normal_text(text) in self._trained

    def resolve(
        self, queries: Sequence[str], *, lexicon: bool | None = None, nearest_text: bool | None = None
    ) -> list[Resolution]:
        """One :class:`Resolution` per query, in order.

        Args:
            queries: the query texts.
            lexicon, nearest_text: use the lexical and the nearest-text back-off (None: the resolver's
                defaults). Asking for one the resolver lacks is a ConfigError, except for a field that
                lists no training texts (nothing to back off to: its queries are run as they are).
        """
        use_lexicon = self.lexicon if lexicon is None else bool(lexicon)
        use_nearest = self.nearest_text if nearest_text is None else bool(nearest_text)
        backoff = self.backoff if use_lexicon and self.texts else None
        if use_lexicon and self.texts and backoff is None:
            raise ConfigError("lexicon", "this predictor has no lexicon: load it with lexicon='wordnet' to back off")
        nearest = self.nearest if use_nearest and self.texts else None
        if use_nearest and self.texts and nearest is None:
            raise ConfigError("nearest_text", "this predictor has no text encoder for the nearest training text")
        variants = [tuple(backoff.variants(q)) if backoff is not None else (q,) for q in queries]
        found = nearest.best_many(variants) if nearest is not None else [(None, None)] * len(variants)
        return [self._one(q, v, near, sim) for q, v, (near, sim) in zip(queries, variants, found)]

    def _one(self, query: str, variants: tuple[str, ...], near: str | None, similarity: float | None) -> Resolution:
        if near is not None:
            return Resolution(query, "nearest", (near,), variants, near, similarity)
        if self.is_trained(query):
            return Resolution(query, "trained", (query,), variants, None, similarity)
        return Resolution(query, "lexical" if len(variants) > 1 else "as-is", variants, variants, None, similarity)
