"""``TrainConfig``: every hyper-parameter of field training, with the defaults used and why.

Each setting is declared once, with :func:`~trackref3d.options.option`: ``trackref3d train``,
``train-bulk`` and the service's train jobs offer them all from there (:mod:`trackref3d.options`).
This module imports no torch, so the command line and the service read it cheaply; the constants
the losses and the model default to live here for that reason.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from trackref3d.errors import ConfigError
from trackref3d.options import check, option

WHERE = "train"
#: The training objectives: HTS, and the ReferSplat-style baseline.
OBJECTIVES = ("hts", "descriptions-only")
#: The contrastive loss's weight and temperature (the paper's).
LAMBDA_CON = 0.1
TAU = 0.1
#: The share of Gaussians (by response) averaged into the contrastive query: 0.1, times 0.6 every
#: 2000 steps, at least 0.005 (the paper's schedule).
RATIO_START = 0.1
RATIO_DECAY = 0.6
RATIO_EVERY = 2000
RATIO_FLOOR = 0.005
#: The field's sizes: 16-d features per Gaussian, shared width 128.
FEATURE_DIM = 16
WIDTH = 128


@dataclass(frozen=True)
class TrainConfig:
    """Field training (METHOD.md Stage 3). Defaults are the paper's except where noted; the
    measurements behind the others, each with its command, are in ``docs/benchmarks.md#field``
    ("Training defaults").

    Attributes:
        objective: ``hts`` (canonical labels, aliases and descriptions; positives = the track's
            texts) or ``descriptions-only`` (the ReferSplat-style baseline; positives = texts of
            the same category).
        epochs: passes over the (view, text) pairs (paper: 5; default 6, chosen on SynthRef with
            ``benchmarks/field_bench.py``, command not recorded exactly).
        max_steps: at most this many optimiser steps in all (None: ``epochs`` full passes); 720 leaves
            SynthRef's 6 epochs whole and bounds a room-size capture (the train stage of
            ``benchmarks/large_scene_bench.py``).
        texts_per_step: texts of one view per optimiser step (the contrastive pool D); 64 makes
            about 2 steps per view, so the Gaussians' MLPs run once per 64 texts.
        feature_lr: Adam learning rate of the per-Gaussian features (paper 2.5e-3; default 1e-2,
            chosen with ``mlp_lr``).
        mlp_lr: Adam learning rate of the MLPs and the attention (paper 1e-4; default 3e-3, for the
            few hundred steps a scene gets; command not recorded).
        lambda_con, tau: weight and temperature of the contrastive loss (0.1, 0.1).
        pos_weight: weight of the mask pixels in the BCE (1: the paper's plain BCE; default 4, so that
            small objects and a label shared by two instances end positive; command not recorded).
        ratio_start, ratio_decay, ratio_every, ratio_floor: the share of Gaussians (by response)
            whose mean ``g'`` is ``f_q``: 0.1, times 0.6 every 2000 steps, at least 0.005.
        pixels_per_step: None trains the BCE on every pixel of the view (up to
            ``max_pixels_per_step``); a number samples that many pixels per step (shared by the
            step's texts). A sampled step reads only those pixels' contribution rows and embeds
            only the Gaussians that reach them: the BCE and its gradients are those of embedding
            every visible Gaussian, and the contrastive ``f_q`` takes its top share among them.
        max_pixels_per_step: with ``pixels_per_step`` None, a view with more pixels samples this many
            per step instead of training on the whole image (None: always the whole image). 65536
            leaves SynthRef's 160x120 views whole and bounds a 960x720 step
            (``benchmarks/field_scale_bench.py --scales large``).
        max_gaussians_per_step: with ``pixels_per_step`` None, a view whose kept Gaussians
            (``weight_share``) outnumber this trains each step on square patches of pixels instead of
            the whole image: one patch at a random pixel of each of the step's texts' targets, then one
            at a random pixel of the image, alternately, as many as keep the Gaussians reaching them
            within this number (at least one patch); a patch reaches fewer Gaussians per pixel than
            random pixels do. 65536 leaves SynthRef's views whole (command not recorded). None: never.
        patch_size: side of those patches, in pixels of the training view (16).
        train_size: the long side (pixels) of the working resolution of training views: each camera
            is scaled down to it (never up, :meth:`~trackref3d.scene.Camera.fit`) and the masks are
            area-resampled into coverages in [0, 1] (:func:`~trackref3d.scene.resample.area_resample`),
            the BCE's targets. None: full resolution. The features are per Gaussian, so queries still
            render at any resolution; 320 leaves SynthRef's 160x120 views as they are (command not recorded).
        max_views: train on at most this many views, evenly spaced along the training views' order
            (a capture's trajectory), when the training views are not given explicitly. A real capture's
            150-300 views see the same objects from neighbouring poses: each view costs its lists and
            its share of every epoch's steps. 64 keeps every SynthRef training view (42). None: all.
        weight_share: each training view keeps only the Gaussians holding this share of its blend
            weight (1: all visible Gaussians); fewer Gaussians make every step cheaper.
        max_contributors: keep only each pixel's ``k`` largest weights in the lists (None: the
            complete lists); steps then record the mean weight the cap dropped at their pixels.
        aliases: False leaves the aliases out of the hts texts (ablation).
        min_track_views: tracks seen in fewer views (``TrackRecord.n_views``, over every view of the
            capture) are left out of training: their masks are no text's target and their texts not
            queries (:func:`~trackref3d.field.texts.training_texts`; not applied to a dataset labelled
            without tracking). Default 2: a track seen once is mostly a detector's false positive
            whose label would be a training text (the consensus already leaves it undescribed). On
            SynthRef leaving those out kept paraphrases, descriptions and categories within the seeds'
            spread and raised lexical queries on the scene with most one-view tracks
            (``benchmarks/field_bench.py --seeds 2 --variants hts-min-views-1,hts-min-views-2``, seeds
            0 and 1 likewise: docs/benchmarks.md#field, "Few-view tracks"). There every few-view track
            is seen once, so 3 trains on the same tracks as 2; 2 keeps an object glimpsed in two views.
        sentence_token: give every text one more token, the encoder's mean-pooled sentence feature
            (off by default: it did not change held-out paraphrases; command not recorded).
        word_dropout: during training, each word of a text is left out with this probability (at least
            one word stays), so that no single word decides a text's mask. Default 0, as in the paper
            (``benchmarks/field_bench.py --seeds 0,1,2 --variants
            hts,hts-word-dropout,descriptions-only,descriptions-only-word-dropout``, not recorded exactly).
        feature_dim, width, hidden, attn_dim: sizes of the field: 16-d features, the shared width
            128, MLP hidden width 128, attention queries and keys 32-d (the attention over
            Gaussians x words is most of a step's time).
        text_encoder: spec of the frozen text encoder (the packaged MiniLM; the paper uses BERT).
        seed: seeds the initialisation, the order of (view, text) pairs and pixel sampling.
    """

    objective: str = option(
        "hts", "hts (labels, aliases and descriptions) or descriptions-only (the ReferSplat-style baseline).", choices=OBJECTIVES
    )
    epochs: int = option(6, "Passes over the (view, text) pairs.", minimum=1, maximum=1000)
    max_steps: int | None = option(
        720, "At most this many optimiser steps in all.", minimum=1, unbounded="every step of the epochs"
    )
    texts_per_step: int = option(64, "Texts of one view per optimiser step (the contrastive pool).", minimum=1)
    feature_lr: float = option(1e-2, "Adam learning rate of the per-Gaussian features.", greater_than=0)
    mlp_lr: float = option(3e-3, "Adam learning rate of the MLPs and the attention.", greater_than=0)
    lambda_con: float = option(LAMBDA_CON, "Weight of the contrastive loss.", minimum=0)
    tau: float = option(TAU, "Temperature of the contrastive loss.", greater_than=0)
    pos_weight: float = option(4.0, "Weight of the mask pixels in the BCE (1: the plain BCE).", greater_than=0)
    ratio_start: float = option(
        RATIO_START,
        "Share of the Gaussians (by response) whose mean is the contrastive query, at first.",
        greater_than=0,
        maximum=1,
    )
    ratio_decay: float = option(
        RATIO_DECAY, "The share is multiplied by this every --ratio-every steps.", greater_than=0, maximum=1
    )
    ratio_every: int = option(RATIO_EVERY, "Steps between two decays of the share.", minimum=1)
    ratio_floor: float = option(RATIO_FLOOR, "The share's least value (at most --ratio-start).", greater_than=0, maximum=1)
    pixels_per_step: int | None = option(
        None,
        "Pixels sampled per step, shared by the step's texts.",
        flag="--pixels",
        minimum=1,
        unbounded="every pixel of the view (up to --max-pixels-per-step)",
    )
    max_pixels_per_step: int | None = option(
        65536,
        "Training on every pixel, a view with more pixels samples this many per step.",
        minimum=1,
        unbounded="always the whole image",
    )
    max_gaussians_per_step: int | None = option(
        65536,
        "Training on every pixel, a view whose kept Gaussians outnumber this trains on patches of pixels.",
        minimum=1,
        unbounded="never patches",
    )
    patch_size: int = option(16, "Side of those patches, in pixels of the training view.", minimum=1)
    train_size: int | None = option(
        320, "Long side (px) of the training views' working resolution.", minimum=1, unbounded="full resolution"
    )
    max_views: int | None = option(
        64, "Train on at most this many evenly spaced views.", minimum=1, unbounded="every training view"
    )
    weight_share: float = option(
        0.999, "Each view keeps the Gaussians holding this share of its blend weight (1: all visible).", greater_than=0, maximum=1
    )
    max_contributors: int | None = option(
        None, "Keep only each pixel's this many largest weights in the lists.", minimum=1, unbounded="the complete lists"
    )
    aliases: bool = option(True, "Train on the tracks' aliases (--no-aliases leaves them out of the texts).")
    min_track_views: int = option(
        2, "Train only on tracks seen in at least this many views (fewer: their masks count as background).", minimum=1
    )
    sentence_token: bool = option(False, "Give every text one more token: the encoder's mean-pooled sentence feature.")
    word_dropout: float = option(
        0.0, "Probability that a word of a training text is left out (one word always stays).", minimum=0, less_than=1
    )
    feature_dim: int = option(FEATURE_DIM, "Size of each Gaussian's learned feature.", minimum=1)
    width: int = option(WIDTH, "The field's shared width.", minimum=1)
    hidden: int = option(WIDTH, "Hidden width of the MLPs.", minimum=1)
    attn_dim: int | None = option(32, "Width of the attention's queries and keys.", minimum=1, unbounded="the shared width")
    text_encoder: str = option("minilm", "Frozen text encoder spec.", kind="spec")
    seed: int = option(0, "Seeds initialisation, data order and pixel sampling.", minimum=0, maximum=2**31 - 1)

    def __post_init__(self) -> None:
        check(self)
        if not self.ratio_floor <= self.ratio_start:
            raise ConfigError("--ratio-floor", f"must be at most --ratio-start ({self.ratio_start:g}), got {self.ratio_floor:g}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = WHERE) -> TrainConfig:
        """A saved configuration (a checkpoint's); one without ``min_track_views`` was trained on every track."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(where, f"unknown training option(s) {', '.join(unknown)}")
        return cls(**{"min_track_views": 1, **d})
