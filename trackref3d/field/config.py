"""``TrainConfig``: every hyper-parameter of field training, with the defaults used and why."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from trackref3d.errors import ConfigError
from trackref3d.field.losses import LAMBDA_CON, RATIO_DECAY, RATIO_EVERY, RATIO_FLOOR, RATIO_START, TAU
from trackref3d.field.model import FEATURE_DIM, WIDTH
from trackref3d.field.texts import check_objective

WHERE = "train"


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

    objective: str = "hts"
    epochs: int = 6
    max_steps: int | None = 720
    texts_per_step: int = 64
    feature_lr: float = 1e-2
    mlp_lr: float = 3e-3
    lambda_con: float = LAMBDA_CON
    tau: float = TAU
    pos_weight: float = 4.0
    ratio_start: float = RATIO_START
    ratio_decay: float = RATIO_DECAY
    ratio_every: int = RATIO_EVERY
    ratio_floor: float = RATIO_FLOOR
    pixels_per_step: int | None = None
    max_pixels_per_step: int | None = 65536
    max_gaussians_per_step: int | None = 65536
    patch_size: int = 16
    train_size: int | None = 320
    max_views: int | None = 64
    weight_share: float = 0.999
    max_contributors: int | None = None
    aliases: bool = True
    min_track_views: int = 2
    sentence_token: bool = False
    word_dropout: float = 0.0
    feature_dim: int = FEATURE_DIM
    width: int = WIDTH
    hidden: int = WIDTH
    attn_dim: int | None = 32
    text_encoder: str = "minilm"
    seed: int = 0

    def __post_init__(self) -> None:
        check_objective(self.objective, f"{WHERE}.objective")
        for name in ("epochs", "texts_per_step", "ratio_every", "feature_dim", "width", "hidden", "patch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{WHERE}.{name}", f"must be a whole number >= 1, got {v!r}")
        for name in (
            "attn_dim",
            "max_steps",
            "pixels_per_step",
            "max_pixels_per_step",
            "max_gaussians_per_step",
            "train_size",
            "max_views",
            "max_contributors",
        ):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{WHERE}.{name}", f"must be a whole number >= 1 or None, got {v!r}")
        for name in ("feature_lr", "mlp_lr", "tau", "pos_weight"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{WHERE}.{name}", f"must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.word_dropout < 1:
            raise ConfigError(f"{WHERE}.word_dropout", f"must be in [0, 1), got {self.word_dropout!r}")
        if not 0 < self.weight_share <= 1:
            raise ConfigError(f"{WHERE}.weight_share", f"must be in (0, 1], got {self.weight_share!r}")
        if not self.lambda_con >= 0:
            raise ConfigError(f"{WHERE}.lambda_con", f"must be >= 0, got {self.lambda_con!r}")
        if not (0 < self.ratio_floor <= self.ratio_start <= 1 and 0 < self.ratio_decay <= 1):
            raise ConfigError(f"{WHERE}.ratio", "need 0 < ratio_floor <= ratio_start <= 1 and 0 < ratio_decay <= 1")
        for name in ("aliases", "sentence_token"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{WHERE}.{name}", f"must be true or false, got {getattr(self, name)!r}")
        v = self.min_track_views
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{WHERE}.min_track_views", f"must be a whole number >= 1, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"{WHERE}.seed", f"must be a whole number, got {self.seed!r}")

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
