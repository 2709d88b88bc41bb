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
    """Field training (METHOD.md Stage 3). Defaults are the paper's except where noted.

    Attributes:
        objective: ``hts`` (canonical labels, aliases and descriptions; positives = the track's
            texts) or ``descriptions-only`` (the ReferSplat-style baseline; positives = texts of
            the same category).
        epochs: passes over the (view, text) pairs. Paper: 5; default 6: on SynthRef scenes (6 objects,
            42 training views, about 85 steps per epoch) 3 epochs left the relational texts of some
            scenes unfitted (seeds 1 and 3: their own training descriptions at 0.70-0.78 mIoU on the test
            views); 6 brought them to 0.85-0.92, and held-out paraphrases (both query-time back-offs)
            from 0.78 to 0.84 mean over seeds 0-4, the second with calibrated logits
            (``benchmarks/field_bench.py``, README "Lexical knowledge").
        max_steps: at most this many optimiser steps in all (None: ``epochs`` full passes). 720 leaves
            SynthRef's 6 epochs (about 500 steps) whole and bounds a real capture's training: on the
            1.12M-Gaussian SynthRef room (64 views at 320 px, 317 texts, 274 steps per epoch, about 1.9 s
            a step on one CPU core) 720 steps took 22.9 min of CPU.
        texts_per_step: texts of one view per optimiser step (the contrastive pool D); 64 makes
            about 2 steps per view, so the Gaussians' MLPs run once per 64 texts.
        feature_lr: Adam learning rate of the per-Gaussian features (paper 2.5e-3; default 1e-2).
        mlp_lr: Adam learning rate of the MLPs and the attention (paper 1e-4; default 3e-3).
            A scene gets only about 250 steps here: with the paper's 1e-4 objects stay at IoU 0
            after an epoch (ENV-NOTES); 1e-3 / 2.5e-3 left short queries of some scenes at
            0.75-0.86 mIoU after 3 epochs, 3e-3 / 1e-2 reached 0.93-0.97.
        lambda_con, tau: weight and temperature of the contrastive loss (0.1, 0.1).
        pos_weight: weight of the mask pixels in the BCE (1: the paper's plain BCE; default 4).
            Objects cover 1-5 % of a SynthRef view: with plain BCE the positives stayed barely
            positive (logits +2 against -10 to -30 elsewhere) and a category label shared by two
            instances could end below 0 on both (seed 1 "cup": 0.01 mIoU); 4 fixed it
            (short queries 0.77 -> 0.95 on seed 1, 0.95-0.96 -> 0.96-0.97 on seeds 0 and 2).
        ratio_start, ratio_decay, ratio_every, ratio_floor: the share of Gaussians (by response)
            whose mean ``g'`` is ``f_q``: 0.1, times 0.6 every 2000 steps, at least 0.005.
        pixels_per_step: None trains the BCE on every pixel of the view (up to
            ``max_pixels_per_step``); a number samples that many pixels per step (shared by the
            step's texts). A sampled step reads only those pixels' contribution rows and embeds
            only the Gaussians that reach them: the BCE and its gradients are those of embedding
            every visible Gaussian, and the contrastive ``f_q`` takes its top share among them.
        max_pixels_per_step: with ``pixels_per_step`` None, a view with more pixels samples this
            many per step instead of training on the whole image (None: always the whole image).
            65536 leaves SynthRef's 160x120 views (19,200 px) whole, so their training is
            unchanged, and bounds a step of a 960x720 view (691,200 px). On a 970k-Gaussian
            SynthRef-like scene (benchmarks/field_scale_bench.py, 2 shared CPU cores, 52 texts) the
            whole image embeds the 576k visible Gaussians per step (38-56 s, 5.9 GB peak); 65536
            random pixels reach 298k of them (15-24 s, 2.3-2.6x less): each Gaussian covers about
            27 px, so random pixels still reach many (32768 px: 186k, 16384 px: 112k Gaussians).
        max_gaussians_per_step: with ``pixels_per_step`` None, a view whose kept Gaussians
            (``weight_share``) outnumber this trains each step on square patches of pixels instead of
            the whole image: one patch at a random pixel of each of the step's texts' targets, then one
            at a random pixel of the image, alternately, as many as keep the Gaussians reaching them
            within this number (at least one patch). A step's cost follows the Gaussians it embeds
            (forward and backward through the MLPs and the attention), and random pixels reach many
            (each Gaussian covers several pixels), a patch few per pixel: on a 1.1M-Gaussian SynthRef
            room at 320x240 (435k kept per view), 3.9k px in 16 patches of 16x16 reach 29k Gaussians
            where 4,096 random pixels reach 118k. 65536 leaves SynthRef's views (about 30k kept)
            whole, so their training is unchanged. None: never.
        patch_size: side of those patches, in pixels of the training view (16).
        train_size: the long side (pixels) of the working resolution of training views: each camera
            is scaled down to it (never up, :meth:`~trackref3d.scene.Camera.fit`) and the masks are
            area-resampled into coverages in [0, 1] (:func:`~trackref3d.scene.resample.area_resample`),
            the BCE's targets. None: full resolution. A real view (960x720 over a million Gaussians)
            takes about 9x less time and space for its lists at 320 (the field's features are per
            Gaussian, so queries still render at any resolution). 320 leaves SynthRef's 160x120
            views as they are.
        max_views: train on at most this many views, evenly spaced along the training views' order
            (a capture's trajectory), when the training views are not given explicitly. A real capture's
            150-300 views see the same objects from neighbouring poses: each view costs its lists and
            its share of every epoch's steps. 64 keeps every SynthRef training view (42). None: all.
        weight_share: each training view keeps only the Gaussians holding this share of its blend
            weight (1: all visible Gaussians). 0.999 drops about a fifth of them (their renders
            change by 0.1 % of the image's weight) and makes every step that much cheaper.
        max_contributors: keep only each pixel's ``k`` largest weights in the lists (None: the
            complete lists); steps then record the mean weight the cap dropped at their pixels.
        aliases: False leaves the aliases out of the hts texts (ablation).
        sentence_token: give every text one more token, the encoder's mean-pooled sentence feature
            (off: on SynthRef seed 0 it left held-out paraphrases where they were, 0.555 vs 0.558).
        word_dropout: during training, each word of a text is left out with this probability
            (at least one word stays), so that no single word decides a text's mask. Default 0
            (none, as in the paper): on clean consensus datasets (SynthRef seeds 0-2) 0.2 gave
            held-out paraphrases 0.670 against 0.691 without, and it hands the descriptions-only
            baseline shorter texts (its category mIoU 0.850 against 0.772). It had helped (0.49-0.59
            to 0.60-0.64 on seed 0) while one-view false positives were still described.
        feature_dim, width, hidden, attn_dim: sizes of the field: 16-d features, the shared width
            128, MLP hidden width 128, attention queries and keys 32-d (the attention over
            Gaussians x words is most of a step's time; 128 costs a quarter more per step).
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
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ConfigError(f"{WHERE}.seed", f"must be a whole number, got {self.seed!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = WHERE) -> TrainConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ConfigError(where, f"unknown training option(s) {', '.join(unknown)}")
        return cls(**d)
