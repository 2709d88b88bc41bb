"""Text resolution: which texts a field runs for a query, and why.

A query is answered by one of, in this order of preference:

0. **a class or a relation over the tracks** (with the lexical back-off, when the resolver knows the
   field's tracks; :class:`~trackref3d.field.tracks.TrackRules`): a class phrase whose noun the lexicon
   relates to some tracks ("the containers", "the mugs") is answered by every track it covers, and a
   relational or superlative phrase with a generic head ("the largest object on the table", "the
   object behind the vase") by the track its relation picks from the tracks' positions and sizes;
1. **the nearest training text** (``nearest_text``; :class:`~trackref3d.field.backoff.NearestTexts`):
   a query that is not itself a training text is answered by the training text nearest to it, or to
   one of its lexical variants, in the text encoder's sentence space, when their cosine similarity
   reaches :data:`~trackref3d.field.backoff.MIN_SIMILARITY`;
2. **its lexical variants** (``lexicon``; :class:`~trackref3d.field.backoff.LexicalBackoff`): the
   query and the texts with its untrained words replaced by the trained words the lexicon relates
   them to; the field answers the maximum over them;
3. **the query itself** (a training text, or one no back-off changes).

:class:`TextResolver` works on plain data: the training texts, a lexicon, and for the nearest text the
training texts' sentence embeddings and a function embedding queries, both as arrays, and for the
track rules the tracks' :class:`~trackref3d.field.tracks.TrackFacts`. It imports no torch. Each
query's outcome is a :class:`Resolution`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.field.backoff import MIN_SIMILARITY, LexicalBackoff, NearestTexts, normal_text
from trackref3d.field.store import ResponseStore
from trackref3d.field.tracks import TrackRules
from trackref3d.language.lexicon import Lexicon

#: How a query was resolved (:attr:`Resolution.how`).
How = Literal["trained", "as-is", "lexical", "nearest", "class", "relation"]


@dataclass(frozen=True)
class Resolution:
    """How one query is answered.

    Attributes:
        query: the query as given.
        how: ``trained`` (a training text, case and spacing ignored: run as it is), ``class`` (a class
            phrase: run as :attr:`answers`, trained texts of the tracks :attr:`tracks` it covers),
            ``relation`` (a relational phrase with a generic head: run as the trained text of the one
            track :attr:`tracks` its relation picks), ``nearest`` (run as the training text
            :attr:`nearest`), ``lexical`` (run as each of :attr:`answers`, whose maximum answers it) or
            ``as-is`` (not trained, no back-off changed it).
        answers: the texts the field runs for it (the query's logits are their maximum).
        variants: its lexical variants, the query first (only the query without the lexical back-off, or
            when a track rule answered it).
        nearest: the nearest training text when ``how`` is ``nearest``, else None.
        similarity: the cosine similarity of the closest training text found (None when nearest-text
            resolution did not run), whether or not it reached the threshold.
        tracks: the track ids a ``class`` or ``relation`` resolution names (else empty).
        rule: what matched, in words, for ``class`` and ``relation`` (``hypernym 'container' of tracks
            2, 5``, ``largest of 6 tracks``, ``behind track 3 ('the vase')``), else None.
    """

    query: str
    how: How
    answers: tuple[str, ...]
    variants: tuple[str, ...]
    nearest: str | None = None
    similarity: float | None = None
    tracks: tuple[int, ...] = ()
    rule: str | None = None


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
        tracks: the rules over the field's tracks, or a function building them over the lexical
            back-off's lexicon when a lexical query first asks (returning None: the tracks are not
            known), or None; they run with the lexical back-off, before the nearest text.
    """

    def __init__(
        self,
        texts: Sequence[str],
        *,
        backoff: LexicalBackoff | Callable[[], LexicalBackoff | None] | None = None,
        nearest: NearestTexts | None = None,
        lexicon: bool | None = None,
        nearest_text: bool | None = None,
        tracks: TrackRules | Callable[[Lexicon], TrackRules | None] | None = None,
    ) -> None:
        self.texts = list(texts)
        self._trained = {normal_text(t) for t in self.texts}
        self._backoff = backoff
        self._tracks = tracks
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
        tracks: TrackRules | Callable[[Lexicon], TrackRules | None] | None = None,
    ) -> TextResolver:
        """The resolver of a field trained on ``texts`` from plain data: a ``lexicon`` (or a function
        loading it on first use), and for the nearest text the (T, D) ``embeddings`` of the non-empty
        ``texts`` and/or ``embed`` (``texts -> (B, D)`` array; needed for any query that is not a
        training text). ``memo`` holds what the back-offs looked up; ``use_lexicon`` and ``use_nearest``
        are the defaults of :meth:`resolve` (default: whether each back-off is there); ``tracks`` the
        rules over the field's tracks (:class:`TextResolver`)."""
        texts = list(texts)
        backoff: LexicalBackoff | Callable[[], LexicalBackoff | None] | None = None
        if isinstance(lexicon, Lexicon):
            backoff = LexicalBackoff(lexicon, texts, memo)
        elif lexicon is not None:
            backoff = lazy_backoff(lexicon, texts, memo)
        nearest = None
        if embed is not None or embeddings is not None:
            nearest = NearestTexts(embed, texts, min_similarity, embeddings=embeddings, memo=memo)
        return cls(texts, backoff=backoff, nearest=nearest, lexicon=use_lexicon, nearest_text=use_nearest, tracks=tracks)

    @property
    def backoff(self) -> LexicalBackoff | None:
        """The lexical back-off (built now when it was given as a function), or None."""
        if self._backoff is not None and not isinstance(self._backoff, LexicalBackoff):
            self._backoff = self._backoff()
        return self._backoff

    def rules(self, lexicon: Lexicon) -> TrackRules | None:
        """The rules over the field's tracks (built now over ``lexicon`` when they were given as a
        function), or None."""
        if self._tracks is not None and not isinstance(self._tracks, TrackRules):
            self._tracks = self._tracks(lexicon)
        return self._tracks

    @property
    def loaded_rules(self) -> TrackRules | None:
        """The rules over the tracks when they are built (None before their first use or without them)."""
        return self._tracks if isinstance(self._tracks, TrackRules) else None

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
        rules = self.rules(backoff.lexicon) if backoff is not None else None
        out: list[Resolution | None] = [None] * len(queries)
        if rules is not None:
            for i, q in enumerate(queries):
                if not self.is_trained(q) and (m := rules.match(q)) is not None:
                    out[i] = Resolution(q, m.how, m.answers, (q,), tracks=m.tracks, rule=m.rule)
        todo = [i for i, r in enumerate(out) if r is None]
        variants = [tuple(backoff.variants(queries[i])) if backoff is not None else (queries[i],) for i in todo]
        found = nearest.best_many(variants) if nearest is not None else [(None, None)] * len(variants)
        for i, v, (near, sim) in zip(todo, variants, found):
            out[i] = self._one(queries[i], v, near, sim)
        return [r for r in out if r is not None]

    def _one(self, query: str, variants: tuple[str, ...], near: str | None, similarity: float | None) -> Resolution:
        if near is not None:
            return Resolution(query, "nearest", (near,), variants, near, similarity)
        if self.is_trained(query):
            return Resolution(query, "trained", (query,), variants, None, similarity)
        return Resolution(query, "lexical" if len(variants) > 1 else "as-is", variants, variants, None, similarity)
