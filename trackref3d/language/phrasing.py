"""Surface templates of referring expressions, in two styles that never share a template.

``main`` is the ground-truth style a trainer sees; ``paraphrase`` words the same facts with other
templates and word choices (category synonyms, "on the left-hand side of" for "to the left of",
"of all the mugs, the one furthest left" for "the leftmost mug"), for a held-out paraphrase set.
Every template of a predicate is true under that predicate's semantics
(:mod:`trackref3d.language.predicates`); templates only choose words.

Also: English articles (``a`` / ``an``), plurals and number words.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

from trackref3d.language.predicates import Clause, Mention

STYLES = ("main", "paraphrase")

# Paraphrase-style nouns. A synonym is used only when none of its words is another category of the scene.
DEFAULT_SYNONYMS: Mapping[str, str] = {
    "mug": "coffee mug",
    "cup": "drinking cup",
    "bowl": "serving bowl",
    "plate": "dinner plate",
    "can": "tin can",
    "box": "carton",
    "vase": "flower vase",
}

_NUMBERS = "zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen".split()
_NUMBERS += "sixteen seventeen eighteen nineteen twenty".split()
_IRREGULAR = {
    "knife": "knives",
    "leaf": "leaves",
    "loaf": "loaves",
    "shelf": "shelves",
    "mouse": "mice",
    "person": "people",
    "child": "children",
    "foot": "feet",
    "tooth": "teeth",
    "potato": "potatoes",
    "tomato": "tomatoes",
}
_AN_EXCEPTIONS = ("one", "once", "uni", "use", "usu", "eu", "ewe")  # vowel letter, consonant sound: "a unicorn"
_A_EXCEPTIONS = ("hour", "honest", "honou", "heir")  # silent h: "an hour"


def number_word(n: int) -> str:
    """``2 -> "two"`` up to twenty, digits beyond."""
    return _NUMBERS[n] if 0 <= n < len(_NUMBERS) else str(n)


def plural(noun: str) -> str:
    """English plural of a noun phrase's last word: ``"coffee mug" -> "coffee mugs"``, ``"box" -> "boxes"``,
    ``"cherry" -> "cherries"``, ``"knife" -> "knives"``."""
    head, _, last = noun.rpartition(" ")
    p = _IRREGULAR[last] if last in _IRREGULAR else regular_plural(last)
    return f"{head} {p}" if head else p


def regular_plural(word: str) -> str:
    """The regular English plural of one word: ``-s``; ``-es`` after s, x, z, ch, sh; consonant + ``y`` -> ``-ies``."""
    if word.endswith(("s", "x", "z", "ch", "sh")):
        return word + "es"
    if len(word) > 1 and word.endswith("y") and word[-2] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


def indefinite(phrase: str) -> str:
    """``phrase`` with its indefinite article: ``"an apple"``, ``"a mug"``, ``"an orange mug"``, ``"a unicorn"``."""
    w = phrase.lower()
    vowel = w[:1] in tuple("aeiou")
    if (vowel and w.startswith(_AN_EXCEPTIONS)) or (not vowel and w.startswith(_A_EXCEPTIONS)):
        vowel = not vowel
    return f"{'an' if vowel else 'a'} {phrase}"


# Modifier phrases after the head noun: "{r}" the reference, "{a}"/"{b}" the two of "between".
_MODIFIERS: dict[str, dict[str, tuple[str, ...]]] = {
    "main": {
        "left_of": ("to the left of {r}", "left of {r}", "on the left of {r}"),
        "right_of": ("to the right of {r}", "right of {r}", "on the right of {r}"),
        "in_front_of": ("in front of {r}",),
        "behind": ("behind {r}",),
        "next_to": ("next to {r}", "beside {r}", "near {r}"),
        "on_top_of": ("on {r}", "on top of {r}"),
        "larger_than": ("larger than {r}", "bigger than {r}"),
        "smaller_than": ("smaller than {r}",),
        "taller_than": ("taller than {r}",),
        "shorter_than": ("shorter than {r}",),
        "between": ("between {a} and {b}", "in between {a} and {b}"),
        "region:left": ("on the left side of the table", "on the left of the table"),
        "region:right": ("on the right side of the table", "on the right of the table"),
        "region:front": ("near the front of the table", "at the front of the table"),
        "region:back": ("at the back of the table", "near the back of the table"),
        "region:centre": ("in the middle of the table", "at the centre of the table"),
        "edge:left": ("near the left edge of the table", "by the left edge of the table"),
        "edge:right": ("near the right edge of the table", "by the right edge of the table"),
        "edge:front": ("near the front edge of the table", "by the front edge of the table"),
        "edge:back": ("near the back edge of the table", "by the back edge of the table"),
    },
    "paraphrase": {
        "left_of": ("on the left-hand side of {r}", "off to the left of {r}", "positioned left of {r}"),
        "right_of": ("on the right-hand side of {r}", "off to the right of {r}", "positioned right of {r}"),
        "in_front_of": ("on the near side of {r}", "closer to the viewer than {r}", "positioned in front of {r}"),
        "behind": ("on the far side of {r}", "further back than {r}", "positioned behind {r}"),
        "next_to": ("right by {r}", "close to {r}", "alongside {r}", "adjacent to {r}"),
        "on_top_of": ("resting on {r}", "sitting on top of {r}"),
        "larger_than": ("bigger in size than {r}",),
        "smaller_than": ("less bulky than {r}",),
        "taller_than": ("standing taller than {r}",),
        "shorter_than": ("not as tall as {r}",),
        "between": ("located between {a} and {b}", "in the space between {a} and {b}"),
        "region:left": ("on the table's left-hand side", "toward the left end of the table"),
        "region:right": ("on the table's right-hand side", "toward the right end of the table"),
        "region:front": ("on the table's near side", "toward the near end of the table"),
        "region:back": ("on the table's far side", "toward the far end of the table"),
        "region:centre": ("in the centre of the tabletop", "around the middle of the tabletop"),
        "edge:left": ("close to the table's left edge", "right at the table's left edge"),
        "edge:right": ("close to the table's right edge", "right at the table's right edge"),
        "edge:front": ("close to the table's front edge", "right at the near edge of the table"),
        "edge:back": ("close to the table's back edge", "right at the far edge of the table"),
    },
}

# Superlatives within a domain "{d}" (plural "{ds}", "{n}" its size in words): two members, then three or more.
_EXTREMES: dict[str, dict[str, tuple[tuple[str, ...], tuple[str, ...]]]] = {
    "main": {
        "leftmost": (
            ("the left {d}", "the {d} on the left", "the leftmost of the two {ds}"),
            ("the leftmost {d}", "the {d} furthest to the left", "the leftmost of the {n} {ds}"),
        ),
        "rightmost": (
            ("the right-hand {d}", "the {d} on the right", "the rightmost of the two {ds}"),
            ("the rightmost {d}", "the {d} furthest to the right", "the rightmost of the {n} {ds}"),
        ),
        "frontmost": (
            ("the front {d}", "the {d} in front", "the frontmost of the two {ds}"),
            ("the frontmost {d}", "the {d} closest to the front", "the frontmost of the {n} {ds}"),
        ),
        "backmost": (
            ("the back {d}", "the {d} at the back", "the backmost of the two {ds}"),
            ("the backmost {d}", "the {d} furthest back", "the backmost of the {n} {ds}"),
        ),
        "largest": (
            ("the larger {d}", "the bigger {d}", "the larger of the two {ds}"),
            ("the largest {d}", "the biggest {d}", "the largest of the {n} {ds}"),
        ),
        "smallest": (
            ("the smaller {d}", "the small {d}", "the smaller of the two {ds}"),
            ("the smallest {d}", "the smallest of the {n} {ds}"),
        ),
        "tallest": (
            ("the taller {d}", "the tall {d}", "the taller of the two {ds}"),
            ("the tallest {d}", "the tallest of the {n} {ds}"),
        ),
        "shortest": (
            ("the shorter {d}", "the short {d}", "the shorter of the two {ds}"),
            ("the shortest {d}", "the least tall {d}", "the shortest of the {n} {ds}"),
        ),
    },
    "paraphrase": {
        "leftmost": (
            ("of the two {ds}, the one on the left", "the {d} further to the left"),
            ("of all the {ds}, the one furthest left", "the {d} at the far left"),
        ),
        "rightmost": (
            ("of the two {ds}, the one on the right", "the {d} further to the right"),
            ("of all the {ds}, the one furthest right", "the {d} at the far right"),
        ),
        "frontmost": (
            ("of the two {ds}, the one in front", "the {d} nearer the front"),
            ("of all the {ds}, the one nearest the front", "the {d} closest to the viewer"),
        ),
        "backmost": (
            ("of the two {ds}, the one at the back", "the {d} further back"),
            ("of all the {ds}, the one furthest back", "the rearmost {d}"),
        ),
        "largest": (
            ("of the two {ds}, the bigger one", "the {d} that is larger"),
            ("of all the {ds}, the biggest one", "the {d} of the greatest size"),
        ),
        "smallest": (
            ("of the two {ds}, the smaller one", "the {d} that is smaller", "the little {d}"),
            ("of all the {ds}, the smallest one", "the most compact {d}"),
        ),
        "tallest": (
            ("of the two {ds}, the taller one", "the {d} that stands taller"),
            ("of all the {ds}, the tallest one", "the {d} that stands tallest"),
        ),
        "shortest": (
            ("of the two {ds}, the shorter one", "the {d} that is less tall"),
            ("of all the {ds}, the shortest one", "the {d} with the least height"),
        ),
    },
}

_CLOSEST: dict[str, dict[str, tuple[str, ...]]] = {
    "main": {
        "closest_to": ("the {d} closest to {r}", "the {d} nearest to {r}", "the {d} nearest {r}"),
        "farthest_from": ("the {d} farthest from {r}", "the {d} furthest from {r}"),
    },
    "paraphrase": {
        "closest_to": ("of the {ds}, the one nearest to {r}", "the {d} with the shortest distance to {r}"),
        "farthest_from": ("of the {ds}, the one farthest away from {r}", "the {d} most distant from {r}"),
    },
}

# "{h}" the head ("the red mug"), "{m}", "{m1}", "{m2}" modifier phrases.
_JOIN_ONE: dict[str, tuple[str, ...]] = {"main": ("{h} {m}", "{h} that is {m}"), "paraphrase": ("{h} {m}", "{h} which is {m}")}
_JOIN_TWO: dict[str, tuple[str, ...]] = {
    "main": ("{h} {m1}, {m2}", "{h} {m1} and {m2}"),
    "paraphrase": ("{h} which is {m1} and {m2}", "{h}, {m1} and {m2}"),
}
_JOIN_TWO_COMMA: dict[str, tuple[str, ...]] = {
    "main": ("{h} {m1}, {m2}",),
    "paraphrase": ("{h} which is {m1}, {m2}",),
}  # a modifier says "and"


class Phrasing:
    """Word choices of one style for one scene.

    Args:
        style: ``"main"`` or ``"paraphrase"``.
        categories: the scene's categories (a synonym with a word of another category, or shared by
            two categories, is not used).
        table: whether the scene has a table (then "on the table" may be said).
        synonyms: category -> paraphrase noun (default :data:`DEFAULT_SYNONYMS`); main style ignores it.
    """

    def __init__(self, style: str, categories: Collection[str], table: bool, synonyms: Mapping[str, str] | None = None):
        if style not in STYLES:
            raise ValueError(f"style must be one of {STYLES}, got {style!r}")
        self.style, self.table, self.para = style, table, style == "paraphrase"
        self._nouns: dict[str, str] = {}
        if self.para:
            words = {w for c in categories for w in c.split()}
            lexicon = DEFAULT_SYNONYMS if synonyms is None else synonyms
            chosen = {
                c: lexicon[c] for c in categories if lexicon.get(c) and not (set(lexicon[c].split()) - set(c.split())) & words
            }
            shared = [s for s in chosen.values() if list(chosen.values()).count(s) > 1]
            self._nouns = {c: s for c, s in chosen.items() if s not in shared}

    def noun(self, category: str | None) -> str:
        """The noun for ``category`` (None: any object: ``object`` / ``item``)."""
        if category is None:
            return "item" if self.para else "object"
        return self._nouns.get(category, category)

    def np(self, category: str | None, color: str | None) -> str:
        """``red mug`` (no article)."""
        return f"{color} {self.noun(category)}" if color else self.noun(category)

    def mention(self, m: Mention) -> str:
        """``the blue bowl``."""
        return f"the {self.np(m.category, m.color)}"

    def category(self, category: str) -> list[str]:
        """The category alone (it is unique in the scene)."""
        n = self.noun(category)
        if self.para:
            return [f"the only {n}", indefinite(n), f"the one {n} in the scene"]
        return [f"the {n}", n] + ([f"the {n} on the table"] if self.table else [])

    def anything(self) -> list[str]:
        """The scene's only object."""
        if self.para:
            return ["the only item", "the single thing in the scene"]
        return ["the object"] + (["the object on the table"] if self.table else [])

    def colored(self, category: str, color: str) -> list[str]:
        """Colour and category (unique together)."""
        n = self.noun(category)
        if self.para:
            return [f"the {n} that is {color}", indefinite(f"{color} {n}"), f"the {n} coloured {color}"]
        return [f"the {color} {n}", f"{color} {n}"] + ([f"the {color} {n} on the table"] if self.table else [])

    def color_only(self, color: str) -> list[str]:
        """The colour alone (no other object has it)."""
        if self.para:
            return [f"the only {color} item", f"the thing coloured {color}"]
        return [f"the {color} object", f"the {color} one", f"the {color} thing"]

    def extreme(self, measure: str, domain: tuple[str | None, str | None], n: int) -> list[str]:
        """``the leftmost mug`` and its variants, for a domain of ``n >= 2`` objects."""
        d = self.np(*domain)
        two, more = _EXTREMES[self.style][measure]
        out = [t.format(d=d, ds=plural(d), n=number_word(n)) for t in (two if n == 2 else more)]
        if domain == (None, None) and self.table:
            out.append(f"{out[0]} on the tabletop" if self.para else f"{out[0]} on the table")
        return out

    def closest(self, predicate: str, domain: tuple[str | None, str | None], ref: Mention) -> list[str]:
        """``the mug closest to the bowl`` and its variants."""
        d = self.np(*domain)
        return [t.format(d=d, ds=plural(d), r=self.mention(ref)) for t in _CLOSEST[self.style][predicate]]

    def modifier(self, clause: Clause) -> list[str]:
        """The phrases that say ``clause`` after a head noun (``to the left of the book``)."""
        key = clause.predicate
        if key in ("table_region", "table_edge"):
            key = f"{'region' if key == 'table_region' else 'edge'}:{clause.value}"
        refs = [self.mention(m) for m in clause.references]
        fill = {"r": refs[0]} if len(refs) == 1 else ({"a": refs[0], "b": refs[1]} if refs else {})
        return [t.format(**fill) for t in _MODIFIERS[self.style][key]]

    def with_modifiers(self, head: tuple[str, str | None], clauses: Sequence[Clause], limit: int = 4) -> list[str]:
        """The head (``the red mug``) followed by one or two modifiers: at most ``limit`` variants,
        alternating templates and phrases."""
        h = f"the {self.np(*head)}"
        phrases = [self.modifier(c) for c in clauses]
        if len(clauses) == 1:
            joins = _JOIN_ONE[self.style]
        else:
            joins = _JOIN_TWO_COMMA[self.style] if any(" and " in m for p in phrases for m in p) else _JOIN_TWO[self.style]
        count = max(len(joins), *(len(p) for p in phrases))
        out: list[str] = []
        for i in range(count):
            m = [p[i % len(p)] for p in phrases]
            fill = {"m": m[0]} if len(m) == 1 else {"m1": m[0], "m2": m[1]}
            out.append(joins[i % len(joins)].format(h=h, **fill))
        return list(dict.fromkeys(out))[:limit]
