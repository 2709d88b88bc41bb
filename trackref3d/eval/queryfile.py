"""User query files (JSON; the format is documented in ``docs/eval.md``).

::

    {"format": "trackref3d.queries", "version": 1,          (both optional)
     "views": ["0007", "0015"],                             (optional: the default views)
     "queries": [
       {"text": "the red mug", "objects": [3]},             SynthRef object ids
       {"text": "mug", "category": "mug"},                  SynthRef: every instance of the category
       {"text": "the lamp", "masks": {"0007": "gt/lamp_0007.png"}},
       {"text": "the lamp", "polygons": {"0007": [[x0, y0, x1, y1, ...]]}},
       {"text": "the lamp", "rle": {"0007": {"size": [h, w], "counts": "..."}}},
       ... each with optional "id", "group", "views", "target", "category"]}

A bare list is read as the ``queries`` list. Every problem raises :class:`QueryFileError`
naming the file, the entry (``queries[2]``) and what is wrong.
"""

from __future__ import annotations

from trackref3d import storage
from trackref3d.errors import FormatError
from trackref3d.eval.base import Query
from trackref3d.eval.groundtruth import fill_polygons, read_mask_image, resolve, rle_mask
from trackref3d.scene import Scene

FORMAT = "trackref3d.queries"
VERSION = 1
TARGETS = ("objects", "category", "masks", "polygons", "rle")
OPTIONAL = ("id", "group", "views", "target")
TOP_LEVEL = ("format", "version", "views", "queries")


class QueryFileError(FormatError):
    """A query file is malformed or does not fit the scene; ``entry`` is the query's index, or None."""

    def __init__(self, where: str, problem: str, entry: int | None = None):
        self.entry = entry
        super().__init__(where, problem)

    def __reduce__(self):
        return (type(self), (self.where, self.problem, self.entry))


def _views(value: object, uri: str, what: str, scene: Scene, entry: int | None) -> tuple[str, ...]:
    if not isinstance(value, list) or not value or not all(isinstance(v, str) and v for v in value):
        raise QueryFileError(uri, f"{what}: 'views' must be a non-empty list of view ids", entry)
    known = {v.view_id for v in scene.views}
    unknown = [v for v in value if v not in known]
    if unknown:
        ids = [v.view_id for v in scene.views]
        raise QueryFileError(
            uri, f"{what}: unknown view id(s) {', '.join(map(repr, unknown[:5]))} (the scene has {ids[0]}..{ids[-1]})", entry
        )
    return tuple(dict.fromkeys(value))


def read_query_file(uri: str, scene: Scene, synth=None) -> list[Query]:
    """Read a query file against a scene (and, for object and category targets, its SynthRef ground truth).

    Args:
        uri: the JSON file (any storage URI); relative mask paths are relative to its folder.
        scene: the evaluated scene: view ids and image sizes.
        synth: the :class:`~trackref3d.synth.SynthRef` for ``objects`` / ``category`` targets.

    Raises:
        QueryFileError: malformed JSON or entries, unknown views, objects or categories,
            masks of the wrong size; the message names the file and the entry.
        StorageError: the file cannot be read.
    """
    uri = storage.normalize(uri)
    try:
        raw = storage.read_json(uri)
    except FormatError as exc:
        raise QueryFileError(uri, exc.problem) from exc
    if isinstance(raw, list):
        raw = {"queries": raw}
    if not isinstance(raw, dict):
        raise QueryFileError(uri, 'expected an object {"queries": [...]} or a list of queries')
    extra = sorted(set(raw) - set(TOP_LEVEL))
    if extra:
        raise QueryFileError(uri, f"unknown top-level key(s) {extra} (allowed: {', '.join(TOP_LEVEL)})")
    if raw.get("format", FORMAT) != FORMAT or raw.get("version", VERSION) != VERSION:
        raise QueryFileError(
            uri,
            f'unsupported format {raw.get("format")!r} version {raw.get("version")!r} (expected "{FORMAT}" version {VERSION})',
        )
    entries = raw.get("queries")
    if not isinstance(entries, list) or not entries:
        raise QueryFileError(uri, "'queries' must be a non-empty list")
    default_views = _views(raw["views"], uri, "top level", scene, None) if "views" in raw else None
    out: list[Query] = []
    ids: dict[str, int] = {}  # query id -> index of its entry
    for i, entry in enumerate(entries):
        q = _query(entry, i, uri, scene, synth, default_views)
        if q.label in ids:
            raise QueryFileError(uri, f"queries[{i}]: id {q.label!r} is already used by queries[{ids[q.label]}]", i)
        ids[q.label] = i
        out.append(q)
    return out


def _query(entry: object, i: int, uri: str, scene: Scene, synth, default_views) -> Query:
    what = f"queries[{i}]"
    if not isinstance(entry, dict):
        raise QueryFileError(uri, f"{what}: expected an object with 'text' and a target, got {type(entry).__name__}", i)
    text = entry.get("text")
    if not isinstance(text, str) or not text.strip():
        raise QueryFileError(uri, f"{what}: 'text' must be a non-empty string", i)
    what = f"queries[{i}] ({text!r})"
    unknown = sorted(set(entry) - {"text", *TARGETS, *OPTIONAL})
    if unknown:
        raise QueryFileError(
            uri, f"{what}: unknown key(s) {unknown} (targets: {', '.join(TARGETS)}; options: {', '.join(OPTIONAL)})", i
        )
    given = [t for t in TARGETS if t in entry]
    # "category" beside a mask target is the breakdown label, not a target.
    if len(given) > 1 and "category" in given:
        given.remove("category")
    if len(given) != 1:
        raise QueryFileError(uri, f"{what}: needs exactly one target of {', '.join(TARGETS)}, got {given or 'none'}", i)
    kind = given[0]
    for key in ("id", "group", "target", "category"):
        if key in entry and (not isinstance(entry[key], str) or not entry[key].strip()):
            raise QueryFileError(uri, f"{what}: '{key}' must be a non-empty string", i)
    # The file's "views" are the default of object and category targets; masks bring their own views.
    views: tuple[str, ...] | None
    if "views" in entry:
        views = _views(entry["views"], uri, what, scene, i)
    else:
        views = default_views if kind in ("objects", "category") else None
    common = {"text": text, "id": entry.get("id", f"q{i}"), "source": f"{uri}: {what}"}
    if kind in ("objects", "category"):
        if synth is None:
            raise QueryFileError(uri, f"{what}: '{kind}' targets need a SynthRef scene; give masks, polygons or rle", i)
        objects = _objects(entry, kind, what, uri, synth, i)
        cats = {synth.object(o).category for o in objects}
        category = entry.get("category") or (cats.pop() if len(cats) == 1 else None)
        # A category target's category is entry["category"] (checked by _objects).
        default_target: str = (
            entry["category"] if kind == "category" else " + ".join(f"{o} {synth.object(o).name}" for o in objects)
        )
        return Query(
            group=entry.get("group", "category" if kind == "category" else "custom"),
            objects=objects,
            views=views,
            target=entry.get("target", default_target),
            category=category,
            **common,
        )
    masks = _masks(entry[kind], kind, what, uri, scene, i)
    if views is not None:
        missing = [v for v in views if v not in masks]
        if missing:
            raise QueryFileError(uri, f"{what}: no ground truth for view(s) {missing[:5]} listed in 'views'", i)
    return Query(
        group=entry.get("group", "custom"),
        masks=masks,
        views=views,
        target=entry.get("target", text),
        category=entry.get("category"),
        **common,
    )


def _objects(entry: dict, kind: str, what: str, uri: str, synth, i: int) -> tuple[int, ...]:
    if kind == "category":
        cat = entry["category"]
        if not isinstance(cat, str):
            raise QueryFileError(uri, f"{what}: 'category' must be a string", i)
        ids = tuple(o.id for o in synth.objects if o.category == cat)
        if not ids:
            cats = sorted({o.category for o in synth.objects})
            raise QueryFileError(uri, f"{what}: the scene has no object of category {cat!r} (it has {', '.join(cats)})", i)
        return ids
    given = entry["objects"]
    if isinstance(given, int) and not isinstance(given, bool):
        given = [given]
    if not isinstance(given, list) or not given or not all(isinstance(v, int) and not isinstance(v, bool) for v in given):
        raise QueryFileError(
            uri, f"{what}: 'objects' must be a non-empty list of integer object ids, got {entry['objects']!r}", i
        )
    known = {o.id for o in synth.objects}
    bad = [v for v in given if v not in known]
    if bad:
        raise QueryFileError(uri, f"{what}: unknown object id(s) {bad} (the scene's objects are 1..{len(known)})", i)
    return tuple(sorted(set(given)))


def _masks(value: object, kind: str, what: str, uri: str, scene: Scene, i: int) -> dict:
    if not isinstance(value, dict) or not value:
        raise QueryFileError(uri, f"{what}: '{kind}' must be a non-empty object {{view id: ground truth}}", i)
    _views(list(value), uri, what, scene, i)
    out = {}
    for view_id, item in value.items():
        cam = scene.view(view_id).camera
        h, w = cam.height, cam.width
        at = f"{what}: {kind}[{view_id!r}]"
        try:
            if kind == "masks":
                if not isinstance(item, str):
                    raise ValueError("must be the path of a mask image")
                out[view_id] = read_mask_image(resolve(uri, item), h, w)
            elif kind == "polygons":
                out[view_id] = fill_polygons(item, h, w)
            else:
                out[view_id] = rle_mask(item, h, w, at)
        except FormatError as exc:
            raise QueryFileError(uri, f"{at}: {exc.problem if exc.where == at else exc}", i) from exc
        except ValueError as exc:
            raise QueryFileError(uri, f"{at}: {exc}", i) from exc
    return out
