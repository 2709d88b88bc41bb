"""What describes and names things: colour names of pixels and referring expressions over object facts.

Used alike by SynthRef (the ground-truth descriptions of generated scenes) and by the consensus (the
geometry describer of tracks); it knows nothing of either. It depends on numpy only, and ships the
survey's colour terms (``data/``).

- :class:`ColorNamer` (:mod:`trackref3d.language.colors`): the colour name of masked pixels, the nearest
  term of the xkcd colour survey in CIELAB (:mod:`trackref3d.language.cielab`); :func:`basic_term` its
  head term; :class:`PaletteColorNamer` names by a fixed palette instead.
- :func:`referring_expressions` / :func:`referring_records` over :class:`ObjectFacts`
  (:mod:`trackref3d.language.referring`): true, unambiguous descriptions; the predicates they are made of
  (:class:`Layout`, :class:`Clause`, :class:`Thresholds`) are in :mod:`trackref3d.language.predicates`,
  the templates that word them in :mod:`trackref3d.language.phrasing`.
- :class:`~trackref3d.language.lexicon.Lexicon` (:mod:`trackref3d.language.lexicon`): WordNet 3.0 senses of
  object names and their synonyms, hypernyms, generic nouns and plurals, over the database files that
  :mod:`trackref3d.language.wordnet` reads (Debian's ``wordnet-base``).
"""

from trackref3d.language.colors import BASIC_PALETTE, ColorNamer, PaletteColorNamer, basic_term, color_name, erode
from trackref3d.language.phrasing import STYLES
from trackref3d.language.predicates import Clause, Layout, Mention, ObjectFacts, Thresholds
from trackref3d.language.referring import KINDS, ReferringExpression, referring_expressions, referring_records

__all__ = [
    "BASIC_PALETTE",
    "KINDS",
    "STYLES",
    "Clause",
    "ColorNamer",
    "Layout",
    "Mention",
    "ObjectFacts",
    "PaletteColorNamer",
    "ReferringExpression",
    "Thresholds",
    "basic_term",
    "color_name",
    "erode",
    "referring_expressions",
    "referring_records",
]
