"""The main job, end to end on one generated scene (``make demo`` / ``trackref3d demo``).

1. **Scene**: a SynthRef tabletop (:func:`trackref3d.synth.make_scene`): images, cameras, the 3DGS
   model and the ground truth, which only steps 5 and 6 read.
2. **Labeling**: simulated perception with the ``paper-like`` noise (detector and segmenter), the
   Gaussian-ID tracker, the Trajectory-aware Semantic Consensus and geometry descriptions, run as a
   Ray job (:func:`trackref3d.pipeline.run_label_job`: perception in actor pools, tracking and
   consensus as a task, on a local Ray started on 127.0.0.1 unless ``ray_address`` names a
   cluster), published as a consensus dataset. ``in_process`` runs
   :func:`trackref3d.pipeline.local.label_scene` in this process instead (same dataset).
3. **Field**: a referring field trained on that dataset with the Hybrid Training Strategy
   (:func:`trackref3d.field.train_field`) on the training views only.
4. **Queries**: a few short and long texts answered on test views.
5. **Evaluation**: the referring protocol on the test views (category names, the ground-truth
   descriptions and the held-out paraphrases the trainer never saw).
6. **Report**: ``report.html`` and ``report.md`` (tracks table, query overlays, mIoU table).

Everything lands under one output folder, each stage published atomically; a re-run replaces it.
Nothing here is specific to the demo but the choice of inputs: every step is the library call a
user would make.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from trackref3d import storage
from trackref3d.errors import ConfigError, TrackRef3DError

if TYPE_CHECKING:
    from trackref3d.eval.referring import Evaluation
    from trackref3d.field.config import TrainConfig

#: ``progress(stage, done, total)``; stages: scene, label, contributions, train, queries, eval.
Progress = Callable[[str, int, int], None]


@dataclass(frozen=True)
class DemoConfig:
    """What the demo builds (the defaults take about 5 minutes on a 2-core CPU).

    Attributes:
        seed: the scene's seed (and the detector's and the trainer's).
        objects, views, width, height: the SynthRef scene (6 objects, 48 views, 160x120).
        profile: the simulated perception's noise profile (``clean``, ``paper-like``, ``hard``).
        epochs: training epochs (None: the trainer's default).
        device: ``cpu``, ``cuda`` (None: CUDA when available).
        ray_address: the Ray cluster to label on (None: a local Ray on 127.0.0.1).
        workers: actors per perception pool.
        in_process: label without Ray.
    """

    seed: int = 0
    objects: int = 6
    views: int = 48
    width: int = 160
    height: int = 120
    profile: str = "paper-like"
    epochs: int | None = None
    device: str | None = None
    ray_address: str | None = None
    workers: int = 1
    in_process: bool = False


@dataclass
class DemoResult:
    """Where everything went, the headline numbers and the time of each stage (seconds)."""

    out: str
    scene_uri: str
    dataset_uri: str
    field_uri: str
    eval_uri: str
    report_html: str
    report_md: str
    miou: dict[str, float | None]
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ExampleQuery:
    """One answered query: the text, the view, the predicted mask, its ground truth and IoU."""

    text: str
    kind: str
    view_id: str
    pred: np.ndarray
    gt: np.ndarray
    probability_max: float

    @property
    def iou(self) -> float | None:
        union = int((self.pred | self.gt).sum())
        return None if union == 0 else int((self.pred & self.gt).sum()) / union


def example_texts(synth) -> list[tuple[str, str]]:
    """``(text, kind)``: two short queries (a repeated category first, where the scene has one) and
    two long ones (held-out paraphrases of other objects), all of which the scene can answer."""
    cats: dict[str, int] = {}
    for o in synth.objects:
        cats[o.category] = cats.get(o.category, 0) + 1
    short = sorted(cats, key=lambda c: (-cats[c], c))[:2]
    out = [(c, "short") for c in short]
    others = [o for o in synth.objects if o.category not in short] or list(synth.objects)
    for o in others[:2]:
        texts = list(o.paraphrases) or list(o.descriptions)
        if texts:
            out.append((max(texts, key=len), "long"))
    return out


def answer_examples(predictor, synth, texts: list[tuple[str, str]], view_ids: list[str]) -> list[ExampleQuery]:
    """Each text on each view, with the ground truth of its SynthRef query (a category: every instance)."""
    from trackref3d.eval.referring import synthref_queries

    targets: dict[str, tuple[int, ...]] = {}
    for q in synthref_queries(synth):  # categories first: a category name is its category's query
        targets.setdefault(q.text, q.objects)
    out = []
    for vid in view_ids:
        probs = predictor.predict(synth.scene.view(vid).camera, [t for t, _ in texts])
        inst = synth.instance_map(vid)
        for (text, kind), p in zip(texts, probs):
            gt = np.isin(inst, targets.get(text, ()))
            out.append(ExampleQuery(text, kind, vid, p >= 0.5, gt, float(p.max())))
    return out


def run_demo(out: str, config: DemoConfig = DemoConfig(), *, progress: Progress | None = None) -> DemoResult:
    """Run the six steps of the module docstring into ``out`` (local path or storage URI).

    Returns a :class:`DemoResult`; the report's location is ``result.report_html``.
    """
    from trackref3d.dataset import read_dataset
    from trackref3d.demo_report import write_demo_report
    from trackref3d.field import load_predictor
    from trackref3d.synth import SceneParams, load_synthref, make_scene

    if config.profile not in ("clean", "paper-like", "hard"):
        raise ConfigError("--profile", f"unknown noise profile {config.profile!r} (clean, paper-like, hard)")
    report: Progress = progress or (lambda stage, done, total: None)
    out = storage.normalize(out)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()

    scene_uri = storage.join(out, "scenes", f"synthref-s{config.seed}")  # the folder name is the scene id
    params = SceneParams(seed=config.seed, objects=config.objects, views=config.views, width=config.width, height=config.height)
    make_scene(scene_uri, params, overwrite=True, progress=lambda d, n: report("scene", d, n))
    synth = load_synthref(scene_uri)
    timings["scene"] = time.perf_counter() - t0

    t = time.perf_counter()
    dataset_uri = _label(synth, scene_uri, storage.join(out, "datasets"), config, report)
    dataset = read_dataset(dataset_uri)
    timings["label"] = time.perf_counter() - t

    t = time.perf_counter()
    field_uri = storage.join(out, "field", "field.pt")
    train_config = _train(dataset_uri, field_uri, scene_uri, config, report)
    timings["train"] = time.perf_counter() - t

    t = time.perf_counter()
    predictor = load_predictor(field_uri, scene_uri=scene_uri, device=config.device)
    test_views = list(synth.split.get("test", ()))
    if not test_views:
        raise ConfigError(scene_uri, "the scene has no test views to query and evaluate")
    shown = test_views[:: max(1, len(test_views) // 2)][:2]
    report("queries", 0, len(shown))
    examples = answer_examples(predictor, synth, example_texts(synth), shown)
    report("queries", len(shown), len(shown))
    timings["queries"] = time.perf_counter() - t

    t = time.perf_counter()
    eval_uri = storage.join(out, "eval")
    ev = _evaluate(predictor, synth, eval_uri, test_views, report)
    timings["eval"] = time.perf_counter() - t
    miou = {"all": ev.miou(), **{g: ev.miou(g) for g in ev.groups}}

    t = time.perf_counter()
    timings["total"] = time.perf_counter() - t0
    html, md = write_demo_report(
        out,
        synth=synth,
        dataset=dataset,
        examples=examples,
        evaluation=ev,
        config=config,
        train_config=train_config,
        timings=timings,
        links={"scene": scene_uri, "dataset": dataset_uri, "field": field_uri, "eval": eval_uri},
    )
    timings["report"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    return DemoResult(out, scene_uri, dataset_uri, field_uri, eval_uri, html, md, miou, timings)


def _label(synth, scene_uri: str, datasets_uri: str, config: DemoConfig, report: Progress) -> str:
    """Step 2: label the scene at ``scene_uri`` (``synth``, loaded) with the simulated detector and
    segmenter into the dataset ``demo`` under ``datasets_uri``, as a Ray job or, with
    ``config.in_process``, in this process; returns the published dataset's URI.

    Raises TrackRef3DError naming the scene when the job did not publish it.
    """
    spec = f"simulated:{scene_uri}?profile={config.profile}&seed={config.seed}"
    if config.in_process:
        from trackref3d.dataset import write_dataset
        from trackref3d.pipeline.local import label_scene

        result = label_scene(
            synth.scene,
            detector=spec,
            segmenter=f"simulated:{scene_uri}",
            device=config.device,
            progress=lambda stage, d, n: report("label", d, n) if stage == "detect" else None,
        )
        return write_dataset(result.to_dataset("demo"), datasets_uri, overwrite=True)
    from trackref3d.pipeline import LabelJobConfig, run_label_job

    job = LabelJobConfig(
        out=datasets_uri,
        dataset="demo",
        detector=spec,
        segmenter=f"simulated:{scene_uri}",
        device=config.device,
        workers=config.workers,
        overwrite=True,
    )
    summary = run_label_job(
        [scene_uri],
        job,
        ray_address=config.ray_address,
        progress=lambda stage, d, n: report("label", d, n) if stage == "views" else None,
    )
    labelled = summary.scenes[0]
    if labelled.status != "published":
        raise TrackRef3DError(scene_uri, f"labelling failed: {labelled.error}")
    assert labelled.dataset_uri is not None  # a published scene names its dataset
    return labelled.dataset_uri


def _train(dataset_uri: str, field_uri: str, scene_uri: str, config: DemoConfig, report: Progress) -> TrainConfig:
    """Step 3: train a referring field on the dataset at ``dataset_uri`` into ``field_uri`` on the
    training views; returns the ``TrainConfig`` it was trained with (``config``'s seed and epochs)."""
    from trackref3d.field import TrainConfig, train_field

    train_config = TrainConfig(seed=config.seed) if config.epochs is None else TrainConfig(seed=config.seed, epochs=config.epochs)
    train_field(
        dataset_uri,
        field_uri,
        train_config,
        scene_uri=scene_uri,
        device=config.device,
        progress=lambda stage, d, n, _rec: report(stage, d, n),
    )
    return train_config


def _evaluate(predictor, synth, eval_uri: str, test_views: list[str], report: Progress) -> Evaluation:
    """Step 5: the referring protocol's evaluation of ``predictor`` on ``test_views`` of ``synth``,
    written under ``eval_uri`` (replacing an older one); returns the evaluation (its mIoU by group)."""
    from trackref3d.eval.plan import EvalOptions, plan_eval, run_eval

    opts = EvalOptions(out=eval_uri, overwrite=True, views=test_views)
    ev, _ = run_eval(
        predictor, plan_eval(opts, synth.scene, synth), opts, synth=synth, progress=lambda d, n: report("eval", d, n)
    )
    return ev
