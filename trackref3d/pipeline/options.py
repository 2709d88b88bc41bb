"""Job options: one typed record per job kind (:mod:`trackref3d.options` says what each edge
derives from a record).

- :class:`LabelJobConfig`: ``trackref3d label-bulk``, ``label`` and the service's label jobs;
- :class:`TrainJobConfig`: ``trackref3d train-bulk`` and the service's train jobs; it embeds its
  fields' :class:`~trackref3d.field.config.TrainConfig`, whose options are the job's too.

The records check their own values on creation, so a Python caller, the command line and the
service refuse the same values with the same message.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from trackref3d.errors import ConfigError
from trackref3d.field.config import TrainConfig
from trackref3d.fit.config import FitConfig
from trackref3d.options import check, embed, option


def _trackers() -> tuple[str, ...]:
    from trackref3d.tracking import trackers

    return tuple(trackers())


#: ``cpu``, ``cuda`` or ``cuda:N``.
DEVICE_PATTERN = r"cpu|cuda(:[0-9]+)?"
#: A custom Ray resource's name (``perception``, ``accelerator_a10g``).
RESOURCE_PATTERN = r"[A-Za-z_][A-Za-z0-9_.-]{0,63}"
#: The resource name the cluster tests and ``deploy/`` give the nodes meant for perception actors.
PERCEPTION_RESOURCE = "perception"
#: ``max_failed_views``: a count (``3``) or a share of a scene's views (``10%``).
FAILED_VIEWS_PATTERN = r"[0-9]{1,6}%?"


def failed_view_limit(limit: int | str, n_views: int) -> int:
    """How many quarantined views a scene of ``n_views`` may have: ``limit`` as a count or ``"P%"``."""
    text = str(limit).strip()
    try:
        if text.endswith("%"):
            share = float(text[:-1])
            if not 0 <= share <= 100:
                raise ValueError
            return int(math.floor(n_views * share / 100.0))
        count = int(text)
        if count < 0:
            raise ValueError
        return count
    except ValueError:
        raise ConfigError("--max-failed-views", f"expected a count (3) or a share of the views (10%), got {limit!r}") from None


@dataclass(frozen=True)
class LabelJobConfig:
    """A label job's options (``trackref3d label-bulk``, ``label``, the service's label jobs).

    Attributes:
        out: dataset root (local path or ``s3://``); scenes publish at ``<out>/<dataset>/<scene id>``.
        detector, segmenter, captioner, text_encoder: backend specs (see :mod:`trackref3d.perception.registry`);
            a bare ``simulated`` means each SynthRef scene's own ground truth.
        tracker: ``gaussian``, ``flow``, ``none``, or a plugin's (``oracle``: SynthRef ground truth).
        support_size: the Gaussian tracker's working resolution, the long side in pixels (each view's
            camera scaled down to it and its masks area-resampled, :mod:`trackref3d.tracking.supports`);
            None: full resolution. Other trackers ignore it.
        batch_size: views per perception call (a chunk).
        device: for the backends (``cpu``, ``cuda``; None: CUDA where the actor has a GPU).
        workers: actors per perception pool, and perception workers: at most ``workers x pipeline_depth``
            chunks are in perception at once.
        pipeline_depth: chunks in flight per worker. 1: a chunk goes through the detector and the
            segmenter before the worker takes the next, so a worker keeps one model busy at a time
            (throughput scales with ``workers``, each worker's compute stays within one actor's
            CPUs/GPUs). 2: a worker's detector starts the next chunk while its segmenter works on
            the last (fills a GPU shared by the pools; on CPUs it runs two actors' compute at once).
        cpus_per_worker, gpus_per_worker: each actor's Ray resource request (GPUs may be fractional).
        max_failed_views: a scene with more quarantined views does not publish: a count (``3``) or a
            share of its views (``"10%"``).
        retries: extra attempts of a failing view before it is quarantined.
        actor_restarts: restarts of a perception actor whose process died (Ray retries its call).
        cache: read and write the per-view cache under ``<out>/<dataset>/_cache``.
        overwrite: re-label scenes already published (else they are skipped).
        max_active_scenes: scenes read and in perception at once (bounds the driver's memory).
        scene_cpus: CPUs of each scene's prepare and finish task.
        ready_timeout: seconds to wait for the pools' actors to be placed and load their models.
        perception_resource: a custom Ray resource each perception actor requests one unit of, so that
            actors are placed only on nodes started with it (``ray start --resources='{"perception": 4}'``
            offers room for four; :data:`PERCEPTION_RESOURCE` is the conventional name). None: CPUs and
            GPUs alone decide.
        shared_filesystem: the job's local paths are on a filesystem every node mounts at the same place.
            Without it a job on a multi-node cluster refuses local paths up front
            (:func:`~trackref3d.pipeline.cluster.check_reachable`).
        lexicon: ``wordnet`` (senses, lexical aliases and texts from WordNet 3.0:
            :mod:`trackref3d.language.lexicon`) or ``none`` (the dataset is what it was without one).
        fit: a scene without a 3DGS model (posed images only) is fitted first
            (:mod:`trackref3d.pipeline.fitting`) and the fitted scene is labelled; a scene with a
            model is labelled as it is. Without it such a scene fails (the Gaussian tracker needs a model).
        fitting: the fit's :class:`~trackref3d.fit.config.FitConfig`; its options are offered as the
            job's own after ``fit_`` (``fit_steps``, ``--fit-steps``).
    """

    out: str = option(help="Dataset root: writes <out>/<dataset>/<scene id>/ (local or s3://).", kind="uri")
    detector: str = option(help="Detector spec, e.g. florence2:/models/Florence-2-large; 'simulated' on SynthRef.", kind="spec")
    dataset: str = option("default", "Dataset name (a folder under --out).", kind="name")
    segmenter: str | None = option(
        None, "Segmenter spec (e.g. sam2:/models/sam2.1-hiera-large); 'none': the detector's masks.", kind="spec"
    )
    captioner: str | None = option(
        None, "Captioner spec for descriptions; 'none' describes from the scene's geometry.", kind="spec"
    )
    tracker: str = option(
        "gaussian", "gaussian (needs the 3DGS model), flow, none, or oracle (SynthRef ground truth).", choices=_trackers
    )
    support_size: int | None = option(
        None,
        "Gaussian tracker: compute mask supports at this long side in pixels "
        "(views scale down, never up; default: full resolution).",
        minimum=16,
    )
    text_encoder: str = option("minilm", "Text encoder spec for synonym clustering.", kind="spec")
    batch_size: int = option(4, "Views per perception call.", minimum=1, maximum=256)
    device: str | None = option(
        None,
        "cpu, cuda or cuda:N (default: CUDA where a worker has a GPU).",
        pattern=DEVICE_PATTERN,
        pattern_help="cpu, cuda or cuda:N",
    )
    workers: int = option(1, "Actors in each perception pool (detector, segmenter, captioner).", minimum=1, maximum=256)
    pipeline_depth: int = option(1, "Chunks in flight per worker (2: a worker's stages overlap).", minimum=1, maximum=8)
    cpus_per_worker: float = option(1.0, "CPUs each perception actor requests.", minimum=0, maximum=256)
    gpus_per_worker: float = option(0.0, "GPUs each perception actor requests (fractions share a GPU).", minimum=0, maximum=16)
    max_failed_views: int | str = option(
        "10%",
        "A scene with more failed views does not publish: a count or a share (10%).",
        pattern=FAILED_VIEWS_PATTERN,
        pattern_help="a count (3) or a share of the views (10%)",
    )
    retries: int = option(2, "Extra attempts of a failing view before it is quarantined.", minimum=0, maximum=10)
    actor_restarts: int = option(3, "Restarts of a perception actor whose process died.", minimum=0, maximum=10)
    cache: bool = option(True, "Read and write the per-view cache (--no-cache: neither).")
    overwrite: bool = option(False, "Re-label scenes already published (default: skip them).")
    max_active_scenes: int = option(
        4, "Scenes read and in perception at once (bounds the driver's memory).", minimum=1, maximum=64
    )
    scene_cpus: float = option(1.0, "CPUs of each scene's prepare and finish task.", minimum=0, maximum=256)
    ready_timeout: float = option(
        900.0, "Seconds to wait for the perception actors to be placed and loaded.", minimum=1, maximum=86400
    )
    perception_resource: str | None = option(
        None,
        "Custom Ray resource each perception actor requests one unit of "
        "(e.g. perception: actors go only to nodes that offer it).",
        pattern=RESOURCE_PATTERN,
        pattern_help="a Ray resource name",
    )
    shared_filesystem: bool = option(
        False, "Local paths are on a filesystem every Ray node mounts (else a multi-node cluster refuses them)."
    )
    lexicon: str = option(
        "wordnet", "Lexical knowledge: wordnet (senses, synonyms, hypernyms, plurals) or none.", choices=("wordnet", "none")
    )
    fit: bool = option(
        False,
        "Fit a 3DGS model (the --fit-* settings) to each scene that has none before labelling it; cached by the scene's hash.",
    )
    fitting: FitConfig = embed(FitConfig, prefix="fit_")

    def __post_init__(self) -> None:
        check(self)
        failed_view_limit(self.max_failed_views, 10)  # a share above 100 %

    def tracker_options(self) -> dict[str, Any]:
        """The keyword options of :func:`trackref3d.tracking.track_scene` this record sets (none at the defaults)."""
        if self.tracker == "gaussian" and self.support_size is not None:
            return {"support_size": self.support_size}
        return {}

    @property
    def pools(self) -> list[str]:
        return ["detect"] + (["segment"] if self.segmenter else []) + (["caption"] if self.captioner else [])

    def cluster_cpus(self) -> float:
        """Logical CPUs the job's actors and two scene tasks need at once (a local Ray gets at least this many)."""
        return self.workers * self.cpus_per_worker * len(self.pools) + 2 * self.scene_cpus


@dataclass(frozen=True)
class TrainJobConfig:
    """A train job's options (``trackref3d train-bulk``, the service's train jobs): one referring field
    per published scene of a dataset.

    Attributes:
        out: where fields go, ``<out>/<scene id>/field.pt`` (one dataset only; default
            ``<dataset>/_fields``).
        scenes: the scene ids to train (default: every published scene).
        training: each field's :class:`~trackref3d.field.config.TrainConfig`; its options are
            offered as the job's own (``--epochs``, ``epochs``).
        cpus_per_task, gpus_per_task: each training task's Ray resource request.
        device: ``cpu`` or ``cuda`` (default: CUDA if the task has one).
        retries: re-runs of a task whose worker died.
        overwrite: retrain scenes that already have a field for the configured epochs.
        shared_filesystem: as :attr:`LabelJobConfig.shared_filesystem`.
    """

    out: str | None = option(None, "Where fields go: <out>/<scene id>/field.pt (default <datasets>/_fields).", kind="uri")
    scenes: tuple[str, ...] | None = option(None, "Comma-separated scene ids (default: all published).", kind="name", many=True)
    training: TrainConfig = embed(TrainConfig)
    cpus_per_task: float = option(1.0, "CPUs each training task requests.", minimum=0, maximum=256)
    gpus_per_task: float = option(0.0, "GPUs each training task requests.", minimum=0, maximum=16)
    device: str | None = option(
        None,
        "cpu, cuda or cuda:N (default: CUDA if the task has one).",
        pattern=DEVICE_PATTERN,
        pattern_help="cpu, cuda or cuda:N",
    )
    retries: int = option(1, "Re-runs of a training task whose worker died.", minimum=0, maximum=10)
    overwrite: bool = option(False, "Retrain scenes that already have a field.")
    shared_filesystem: bool = option(
        False, "Local paths are on a filesystem every Ray node mounts (else a multi-node cluster refuses them)."
    )

    def __post_init__(self) -> None:
        if self.scenes is not None:
            object.__setattr__(self, "scenes", tuple(self.scenes))
        check(self)
