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
        epochs: passes over the (view, text) pairs. Paper: 5; default 5.
        texts_per_step: texts of one view per optimiser step (the contrastive pool D).
        feature_lr: Adam learning rate of the per-Gaussian features (paper 2.5e-3).
        mlp_lr: Adam learning rate of the MLPs and the attention. The paper's 1e-4 does not
            converge in the few hundred steps a scene gets here (ENV-NOTES: objects left at
            IoU 0 after an epoch); 1e-3 converges within a few epochs, so it is the default.
        lambda_con, tau: weight and temperature of the contrastive loss (0.1, 0.1).
        ratio_start, ratio_decay, ratio_every, ratio_floor: the share of Gaussians (by response)
            whose mean ``g'`` is ``f_q``: 0.1, times 0.6 every 2000 steps, at least 0.005.
        pixels_per_step: None trains the BCE on every pixel of the view; a number samples that
            many pixels per step (shared by the step's texts).
        aliases: False leaves the aliases out of the hts texts (ablation).
        feature_dim, width, hidden, attn_dim: sizes of the field (16, 128, 128; attention queries
            and keys ``attn_dim`` wide, default ``width``).
        text_encoder: spec of the frozen text encoder (the packaged MiniLM; the paper uses BERT).
        seed: seeds the initialisation, the order of (view, text) pairs and pixel sampling.
    """

    objective: str = "hts"
    epochs: int = 5
    texts_per_step: int = 32
    feature_lr: float = 2.5e-3
    mlp_lr: float = 1e-3
    lambda_con: float = LAMBDA_CON
    tau: float = TAU
    ratio_start: float = RATIO_START
    ratio_decay: float = RATIO_DECAY
    ratio_every: int = RATIO_EVERY
    ratio_floor: float = RATIO_FLOOR
    pixels_per_step: int | None = None
    aliases: bool = True
    feature_dim: int = FEATURE_DIM
    width: int = WIDTH
    hidden: int = WIDTH
    attn_dim: int | None = None
    text_encoder: str = "minilm"
    seed: int = 0

    def __post_init__(self) -> None:
        check_objective(self.objective, f"{WHERE}.objective")
        for name in ("epochs", "texts_per_step", "ratio_every", "feature_dim", "width", "hidden"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ConfigError(f"{WHERE}.{name}", f"must be a whole number >= 1, got {v!r}")
        for name in ("attn_dim", "pixels_per_step"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise ConfigError(f"{WHERE}.{name}", f"must be a whole number >= 1 or None, got {v!r}")
        for name in ("feature_lr", "mlp_lr", "tau"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{WHERE}.{name}", f"must be > 0, got {getattr(self, name)!r}")
        if not self.lambda_con >= 0:
            raise ConfigError(f"{WHERE}.lambda_con", f"must be >= 0, got {self.lambda_con!r}")
        if not (0 < self.ratio_floor <= self.ratio_start <= 1 and 0 < self.ratio_decay <= 1):
            raise ConfigError(f"{WHERE}.ratio", "need 0 < ratio_floor <= ratio_start <= 1 and 0 < ratio_decay <= 1")
        if not isinstance(self.aliases, bool):
            raise ConfigError(f"{WHERE}.aliases", f"must be true or false, got {self.aliases!r}")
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
