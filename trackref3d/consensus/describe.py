"""Descriptions of tracks (METHOD.md, Stage 2, step 5): a :class:`Describer` turns what the consensus
knows about the scene's tracks (:class:`Subject`) into referring texts, short to long.

- :class:`GeometryDescriber` (the default; offline, any scene): per track the canonical label, a
  colour name read from its keyframe mask's pixels (:mod:`trackref3d.language.colors`: the nearest
  colour term of the xkcd survey in CIELAB, said as its basic term: "blue" for "light blue") and, when the
  tracker knows them, its 3D centroid and extent; the referring engine
  (:func:`trackref3d.language.referring.referring_records`, ``main`` style) then says what is true of
  each track and of no other track: category, colour, size and position superlatives among tracks of
  the same label, relations to the nearest nameable neighbours, comparatives, "between", places on
  the table.
- :class:`CaptionerDescriber`: a :class:`~trackref3d.perception.base.Captioner` backend describes
  each track on its keyframe (image + mask, the canonical label as context).

**Frame** (geometry): the engine's words use the world axes as given: +x right, -x left, -y in
front, +y behind, +z up, horizontal relations on x and y. SynthRef captures are in that canonical
frame (table top at z = 0, centred on the origin). For other captures the words are only as right
as the world frame; ``table_extent`` (width along x, depth along y, centred on the origin) is None
unless known, and then nothing is said about places on the table. The engine's thresholds
(:class:`~trackref3d.language.predicates.Thresholds`: 4 cm margins, 10 cm "next to", ...) are metres;
for a capture in other units pass ``thresholds`` scaled to them.

**Without geometry**: a track that lacks ``centroid`` or ``extent`` (a flow tracker, the no-tracking
ablation, a false positive of the oracle) is described by attributes only: the engine's category and
colour forms ("the mug", "the red mug", "the red object"), each kept only when unique among all the
scene's tracks. Such a track cannot be told apart in space, so the spatial descriptions of the other
tracks (computed among the tracks with geometry) are dropped wherever it could be what they describe
(it matches their category and colour; descriptions without a head noun, such as "the tallest object",
match every track) or what they name ("next to the bowl" when it too is a bowl). An unknown colour
might be any colour: a description that says a colour (or names a reference by colour) is dropped
wherever a track of unknown colour (too small a keyframe mask, no image) could match it. When every
track has geometry and colour the engine runs as it is.

**Other heads** (a subject's ``heads``: the lexicon's synonyms, hypernyms and generic nouns of its sense,
:mod:`trackref3d.language.lexicon`): per head noun ``h`` the engine runs once more with every subject
that has ``h`` among its heads named ``h`` (the others keep their label), so "the container left of the
plate" is said only when it is the one container there, and "the tallest object" only of the tallest of
all. Each such subject gets up to ``per_head`` (default 2) of that run's descriptions that say ``h``,
category forms left out (the head itself is a training text), round-robin over the engine's kinds.
Subjects without heads (no lexicon) are described exactly as without this step.

Tracks with an empty canonical label (every mask abstained) are neither described nor used as facts.
The canonical label itself is never among the descriptions (it is the track's ``canonical_label``).
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Protocol, runtime_checkable

import numpy as np

from trackref3d.errors import ConfigError
from trackref3d.language.colors import ColorNamer, PaletteColorNamer, basic_term
from trackref3d.language.predicates import Layout
from trackref3d.language.referring import KINDS, ObjectFacts, ReferringExpression, Thresholds, referring_records
from trackref3d.perception.base import Captioner

ATTRIBUTE_KINDS = ("category", "color")  # the engine's kinds that need no geometry


@dataclass(frozen=True, eq=False)
class Subject:
    """What a describer is told about one track.

    Attributes:
        track_id: the track.
        label: its canonical label (normalised; ``""`` when unknown).
        keyframe_view: the view it is described in.
        mask: bool ``(H, W)`` its keyframe mask, or None when the detections carry no masks.
        image: RGB uint8 ``(H, W, 3)`` of the keyframe view, or None when no images were given.
        centroid: (3,) world units, or None when the tracker has no geometry.
        extent: (3,) sizes along x, y, z, world units, or None.
        aliases: the track's aliases (other names it collected).
        heads: other nouns it may be named by in descriptions (the lexicon's synonyms, hypernyms,
            generic nouns; empty without a lexicon).
    """

    track_id: int
    label: str
    keyframe_view: str
    mask: np.ndarray | None = None
    image: np.ndarray | None = None
    centroid: tuple[float, float, float] | None = None
    extent: tuple[float, float, float] | None = None
    aliases: tuple[str, ...] = ()
    heads: tuple[str, ...] = ()


@runtime_checkable
class Describer(Protocol):
    """Describes the tracks of one scene."""

    name: str

    def describe(self, subjects: Sequence[Subject]) -> dict[int, list[str]]:
        """Track id -> descriptions, short to long, for every subject (possibly empty lists)."""
        ...


def order_texts(texts: Sequence[str], exclude: Sequence[str] = ()) -> list[str]:
    """Non-empty stripped ``texts`` without repeats or those in ``exclude`` (case-insensitive), short to
    long: by words, then characters, then alphabetically."""
    banned = {" ".join(e.lower().split()) for e in exclude}
    seen: dict[str, str] = {}
    for t in texts:
        t = " ".join(str(t).split())
        key = t.lower()
        if t and key not in banned and key not in seen:
            seen[key] = t
    return sorted(seen.values(), key=lambda t: (len(t.split()), len(t), t))


class GeometryDescriber:
    """Descriptions from the keyframe's colour and the tracks' 3D geometry (see the module docstring).

    Args:
        max_per_track: at most this many descriptions per track (the engine's ``max_per_object``).
        table_extent: (width along x, depth along y) of a table top centred on the origin, world units;
            None when unknown.
        namer: how colours are named (default :class:`~trackref3d.language.colors.ColorNamer`; a
            :class:`~trackref3d.language.colors.PaletteColorNamer` names by a fixed palette).
        thresholds: the engine's predicate thresholds (default :class:`~trackref3d.language.predicates.Thresholds`).
        max_references: the engine's number of nearest neighbours a relation may name.
        color_modifiers: say the namer's "light" / "dark" modifier ("the dark yellow banana"); off by
            default, the basic term is said ("the yellow banana"), as people name objects by it: training
            texts with modifiers scored held-out paraphrases lower (``benchmarks/field_bench.py --seeds 0,1
            --variants hts``, not recorded exactly; ``docs/benchmarks.md#consensus``, "Colour modifiers").
        per_head: descriptions per subject and other head noun (module docstring; 0: none).
    """

    name = "geometry"

    def __init__(
        self,
        *,
        max_per_track: int = 16,
        table_extent: tuple[float, float] | None = None,
        namer: ColorNamer | PaletteColorNamer | None = None,
        thresholds: Thresholds | None = None,
        max_references: int = 3,
        color_modifiers: bool = False,
        per_head: int = 2,
    ):
        if isinstance(max_per_track, bool) or not isinstance(max_per_track, int) or max_per_track < 0:
            raise ConfigError("geometry describer", f"max_per_track must be a whole number >= 0, got {max_per_track!r}")
        self.max_per_track = max_per_track
        self.table_extent = table_extent
        self.namer = namer or ColorNamer()
        self.thresholds = thresholds
        self.max_references = max_references
        self.color_modifiers = color_modifiers
        if isinstance(per_head, bool) or not isinstance(per_head, int) or per_head < 0:
            raise ConfigError("geometry describer", f"per_head must be a whole number >= 0, got {per_head!r}")
        self.per_head = per_head

    def color(self, subject: Subject) -> str | None:
        """The colour name of the subject's keyframe mask, None without image or mask (or too few pixels)."""
        if subject.image is None or subject.mask is None:
            return None
        name = self.namer.of_mask(subject.image, subject.mask)
        return name if name is None or self.color_modifiers else basic_term(name)

    def _facts(self, subjects: Sequence[Subject], colors: Mapping[int, str | None], geometric: bool) -> list[ObjectFacts]:
        out = []
        for s in subjects:
            if geometric:
                centroid, size = s.centroid, tuple(max(0.0, float(v)) for v in s.extent)  # type: ignore[union-attr]
            else:  # placeholders: only the attribute kinds are kept from such a run, and they never read them
                centroid, size = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
            out.append(ObjectFacts(s.track_id, s.label, colors[s.track_id], centroid, size))  # type: ignore[arg-type]
        return out

    def describe(self, subjects: Sequence[Subject]) -> dict[int, list[str]]:
        out: dict[int, list[str]] = {s.track_id: [] for s in subjects}
        labelled = [s for s in subjects if s.label]
        if not labelled or self.max_per_track == 0:
            return out
        colors = {s.track_id: self.color(s) for s in labelled}
        labels = {s.track_id: s.label for s in labelled}
        for tid, pool in self._pools(labelled, colors).items():
            out[tid] = order_texts(_round_robin(pool, self.max_per_track + 1), exclude=[labels[tid]])[: self.max_per_track]
        heads_of = {s.track_id: s.heads for s in labelled}
        heads = sorted({h for s in labelled for h in s.heads if h and h != s.label})
        for head in heads if self.per_head else ():
            named = [dataclasses.replace(s, label=head) if head in s.heads else s for s in labelled]
            says = re.compile(rf"\b{re.escape(head)}\b")
            for tid, pool in self._pools(named, colors).items():
                if head not in heads_of[tid]:
                    continue
                said = [r for r in pool if r.kind != "category" and says.search(r.text)]
                extra = order_texts(_round_robin(said, self.per_head), exclude=[labels[tid], head, *out[tid]])
                out[tid] = [*out[tid], *extra]
        return out

    def _pools(self, labelled: Sequence[Subject], colors: Mapping[int, str | None]) -> dict[int, list[ReferringExpression]]:
        """The engine's expressions per subject (every subject labelled), filtered as the module docstring says."""
        geo = [s for s in labelled if s.centroid is not None and s.extent is not None]
        flat = self._facts([s for s in labelled if s.centroid is None or s.extent is None], colors, False)
        th = self.thresholds or Thresholds()
        run = partial(referring_records, style="main", thresholds=th, max_references=self.max_references)
        if not flat:  # every track has geometry: the engine as it is
            facts = self._facts(geo, colors, True)
            lay = Layout(facts, self.table_extent, th)
            records = run(facts, max_per_object=self.max_per_track + 1, table_extent=self.table_extent)
            return {tid: [r for r in recs if _colour_safe(r, lay)] for tid, recs in records.items()}
        every = _representatives(self._facts(geo, colors, False) + flat, 2)
        flat = _representatives(flat, 1)
        lay = Layout(every, None, th)
        attributes = run(every, max_per_object=_POOL, table_extent=None, max_references=0)  # no relations: cheap
        pools = {tid: [r for r in recs if r.kind in ATTRIBUTE_KINDS and _colour_safe(r, lay)] for tid, recs in attributes.items()}
        if geo:
            facts = self._facts(geo, colors, True)
            lay = Layout(facts, self.table_extent, th)
            spatial = run(facts, max_per_object=_POOL, table_extent=self.table_extent)
            for tid, recs in spatial.items():
                pools.setdefault(tid, []).extend(
                    r for r in recs if r.kind not in ATTRIBUTE_KINDS and not _blocked(r, flat) and _colour_safe(r, lay)
                )
        return pools


_POOL = 64  # expressions asked of the engine per track before filtering (mixed scenes)


def _representatives(facts: Sequence[ObjectFacts], keep: int) -> list[ObjectFacts]:
    """At most ``keep`` facts (lowest ids) per (category, colour). The attribute forms only ask whether a
    category, a colour or both are unique, and a flat track blocks by its category and colour alone, so
    two members (one, for blocking) answer as all would: the no-tracking ablation's thousands of tracks
    reduce to a few dozen. The tracks left out share category and colour with another, so no attribute
    form could pick them out anyway."""
    seen: dict[tuple[str, str | None], int] = {}
    out = []
    for f in sorted(facts, key=lambda f: f.id):
        key = (f.category, f.color)
        if seen.get(key, 0) < keep:
            seen[key] = seen.get(key, 0) + 1
            out.append(f)
    return out


def _round_robin(records: Sequence[ReferringExpression], limit: int) -> list[str]:
    """Texts of ``records`` taken round-robin over the engine's kinds (in :data:`KINDS` order), keeping
    each kind's given order, up to ``limit``."""
    streams = [[r.text for r in records if r.kind == k] for k in KINDS]
    out: list[str] = []
    depth = max((len(s) for s in streams), default=0)
    for i in range(depth):
        for s in streams:
            if i < len(s) and len(out) < limit:
                out.append(s[i])
    return out


def _matches(f: ObjectFacts, category: str | None, color: str | None) -> bool:
    """Whether ``f`` might be named by (category, colour): an unknown colour might be any colour."""
    return (category is None or f.category == category) and (color is None or f.color is None or f.color == color)


def _blocked(r: ReferringExpression, flat: Sequence[ObjectFacts]) -> bool:
    """True when a track without geometry could be what ``r`` describes (it matches ``r``'s head: category
    and colour clauses; an expression without head matches every track) or what it names as a reference."""
    head = {c.predicate: c.value for c in r.clauses if c.predicate in ("category", "color")}
    if any(_matches(f, head.get("category"), head.get("color")) for f in flat):
        return True
    mentions = [m for c in r.clauses for m in c.references]
    return any(_matches(f, m.category, m.color) for m in mentions for f in flat)


def _colour_safe(r: ReferringExpression, lay: Layout) -> bool:
    """False when a track of unknown colour might be what ``r`` describes or names: ``r`` says a colour
    and such a track (not the target) satisfies its other clauses loosely, or ``r`` names a reference
    by colour + category and such a track has that category."""
    unknown = [o for o in lay.objects if o.color is None]
    if not unknown:
        return True
    if any(c.predicate == "color" for c in r.clauses):
        rest = [c for c in r.clauses if c.predicate != "color"]
        if any(o.id != r.target and all(lay.holds(c, o.id, loose=True) for c in rest) for o in unknown):
            return False
    mentions = [m for c in r.clauses for m in c.references if m.color is not None]
    return not any(o.id != m.id and o.category == m.category for m in mentions for o in unknown)


class CaptionerDescriber:
    """Descriptions by a :class:`~trackref3d.perception.base.Captioner` on each track's keyframe.

    Each subject with an image and a non-empty mask is described with
    ``captioner.describe(image, mask, context=label)``; texts are de-duplicated (case-insensitive),
    the canonical label itself dropped, ordered short to long and cut to ``max_per_track``. Subjects
    without image or mask get no descriptions.
    """

    name = "captioner"

    def __init__(self, captioner: Captioner, *, max_per_track: int | None = None):
        if not callable(getattr(captioner, "describe", None)):
            raise TypeError(f"CaptionerDescriber needs a Captioner (with describe), got {type(captioner).__name__}")
        self.captioner = captioner
        self.max_per_track = max_per_track

    def describe(self, subjects: Sequence[Subject]) -> dict[int, list[str]]:
        out: dict[int, list[str]] = {}
        for s in subjects:
            if s.image is None or s.mask is None or not np.asarray(s.mask).any():
                out[s.track_id] = []
                continue
            texts = self.captioner.describe(s.image, np.asarray(s.mask, dtype=bool), context=s.label or None)
            out[s.track_id] = order_texts(list(texts), exclude=[s.label])[: self.max_per_track]
        return out


def describe_tracks(describer: Describer, subjects: Sequence[Subject]) -> Mapping[int, tuple[str, ...]]:
    """``describer`` over ``subjects``, checked: one entry per subject, texts as ordered tuples."""
    got = describer.describe(list(subjects))
    out = {}
    for s in subjects:
        texts = got.get(s.track_id, [])
        if isinstance(texts, str):
            raise TypeError(f"describer {getattr(describer, 'name', '?')!r} returned a string for track {s.track_id}")
        out[s.track_id] = tuple(order_texts(list(texts), exclude=[s.label]))
    return out
