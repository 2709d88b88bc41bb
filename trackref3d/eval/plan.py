"""Evaluation runs as the ``trackref3d eval`` command and the demo make them: :class:`EvalOptions`
(what was asked) resolved against a scene by :func:`plan_eval` into an :class:`EvalPlan` (queries
and their views, or the closed set), then :func:`run_eval` on any
:class:`~trackref3d.eval.MaskPredictor`, writing the report when asked.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

from trackref3d.errors import ConfigError

PROTOCOLS = ("referring", "lerf-ovs", "3d-ovs")


@dataclass
class EvalOptions:
    """What ``trackref3d eval`` was asked (all optional but the protocol)."""

    protocol: str = "referring"
    queries: str | None = None
    gt: str | None = None
    views: list[str] | None = None
    groups: tuple[str, ...] = ("category", "description", "paraphrase")
    threshold: float = 0.5
    background_threshold: float = 0.5
    out: str | None = None
    overlays: int | None = 32
    overwrite: bool = False


@dataclass
class EvalPlan:
    """The queries (referring, LERF-OVS) or the closed set (3D-OVS) to evaluate."""

    protocol: str
    queries: list | None = None
    classes: list[str] | None = None
    truth: dict | None = None

    def object_targets(self) -> dict[str, tuple[int, ...]]:
        """``text -> object ids`` of the queries with SynthRef targets (what the oracle must be told).

        The oracle answers per text, so one text with two different targets is a ConfigError.
        """
        out: dict[str, tuple[int, ...]] = {}
        for q in self.queries or ():
            if q.objects and out.setdefault(q.text, q.objects) != q.objects:
                raise ConfigError(q.source or "--queries", f"the text {q.text!r} has two targets: the ceiling cannot answer both")
        return out


def plan_eval(opts: EvalOptions, scene, synth=None) -> EvalPlan:
    """Resolve the options against the scene: queries and their views, or the closed set."""
    from trackref3d.eval.closed_set import read_3dovs, synthref_closed_set
    from trackref3d.eval.lerf import read_lerf_ovs
    from trackref3d.eval.queryfile import read_query_file
    from trackref3d.eval.referring import synthref_queries

    if opts.protocol not in PROTOCOLS:
        raise ConfigError("--protocol", f"unknown protocol {opts.protocol!r} (choose from {', '.join(PROTOCOLS)})")
    if opts.protocol == "3d-ovs":
        if opts.gt is not None:
            classes, truth = read_3dovs(opts.gt, scene)
        elif synth is not None:
            classes, truth = synthref_closed_set(synth, opts.views)
        else:
            raise ConfigError("--gt", "the 3d-ovs protocol needs --gt (a segmentations folder) or a SynthRef scene")
        return EvalPlan("3d-ovs", classes=classes, truth=truth)
    if opts.protocol == "lerf-ovs":
        if opts.gt is None:
            raise ConfigError("--gt", "the lerf-ovs protocol needs --gt, the folder of frame_XXXXX.json files")
        return EvalPlan("lerf-ovs", queries=read_lerf_ovs(opts.gt, scene))
    if opts.queries is not None:
        queries = read_query_file(opts.queries, scene, synth)
    elif synth is not None:
        queries = synthref_queries(synth, opts.groups)
    else:
        raise ConfigError("--queries", "the scene is not a SynthRef scene: give a query file with ground truth")
    if not queries:
        raise ConfigError("--groups", "no queries to evaluate")
    if not opts.views:  # queries without views of their own: the SynthRef test views
        lacking = [q for q in queries if q.views is None and q.masks is None]
        if lacking and synth is None:
            raise ConfigError(lacking[0].source or "--queries", "the query names no views: give --views or 'views'")
        if lacking:
            test = tuple(synth.split["test"])
            queries = [dataclasses.replace(q, views=test) if q.views is None and q.masks is None else q for q in queries]
    return EvalPlan("referring", queries=queries)


def run_eval(predictor, plan: EvalPlan, opts: EvalOptions, *, synth=None, progress: Callable[[int, int], None] | None = None):
    """Evaluate ``predictor`` on the plan; write the report when ``opts.out`` is set. Returns ``(Evaluation, out_uri)``."""
    from trackref3d.eval.closed_set import evaluate_closed_set
    from trackref3d.eval.referring import evaluate
    from trackref3d.eval.report import write_report

    keep = opts.out is not None and opts.overlays != 0
    if plan.protocol == "3d-ovs":
        if plan.classes is None or plan.truth is None:
            raise ValueError("a 3d-ovs EvalPlan needs its classes and truth")
        ev = evaluate_closed_set(
            predictor,
            plan.classes,
            plan.truth,
            views=opts.views or None,
            background_threshold=opts.background_threshold,
            keep_masks=keep,
            progress=progress,
        )
    else:
        if plan.queries is None:
            raise ValueError(f"a {plan.protocol} EvalPlan needs its queries")
        ev = evaluate(
            predictor,
            plan.queries,
            views=opts.views or None,
            instances=None if synth is None else synth.instance_map,
            threshold=opts.threshold,
            keep_masks=keep,
            protocol=plan.protocol,
            progress=progress,
        )
    written = None
    if opts.out is not None:
        written = write_report(
            ev, opts.out, load_image=image_loader(predictor.scene), overlays=opts.overlays, overwrite=opts.overwrite
        )
    return ev, written


def image_loader(scene):
    """``view_id -> image`` of the scene, or None when some view has no image file."""

    def load(view_id: str):
        return scene.load_image(view_id)

    return load if all(v.image_uri for v in scene.views) else None
