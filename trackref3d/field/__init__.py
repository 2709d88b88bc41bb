"""The referring field (METHOD.md Stage 3): a learned feature per frozen Gaussian, small MLPs and
one cross-attention block, trained with the Hybrid Training Strategy; queries render masks for
any camera and select Gaussians in 3D.

- :class:`ReferringField` (:mod:`.model`), the losses (:mod:`.losses`), the training texts
  (:mod:`.texts`), :class:`TrainConfig`, :class:`Trainer` and :func:`train_field`,
  checkpoints (:mod:`.checkpoint`), publishing (:mod:`.publish`), :class:`FieldPredictor` and :func:`load_predictor`,
  the per-field calibration of the logits (:mod:`.calibrate`, :func:`calibrate_published`).

Importing this package imports none of its modules: each name is imported from its module the first
time it is asked for, so reading a field's publication state (:mod:`.publish`) loads no torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from trackref3d.lazy import lazy_names

if TYPE_CHECKING:
    from trackref3d.field.checkpoint import load_checkpoint, save_checkpoint
    from trackref3d.field.config import OBJECTIVES, TrainConfig
    from trackref3d.field.losses import contrastive_loss, positive_pairs, segmentation_loss, select_top, top_ratio
    from trackref3d.field.model import ReferringField
    from trackref3d.field.predict import FieldPredictor, load_field, load_predictor
    from trackref3d.field.publish import FieldNotPublishedError, field_state, load_published
    from trackref3d.field.texts import TrainingTexts, mask_texts, training_texts
    from trackref3d.field.trainer import Trainer, calibrate_published, train_field, train_view_ids

#: Where each public name lives.
_WHERE = {
    "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "TrainConfig": "config",
    "contrastive_loss": "losses",
    "positive_pairs": "losses",
    "segmentation_loss": "losses",
    "select_top": "losses",
    "top_ratio": "losses",
    "ReferringField": "model",
    "FieldPredictor": "predict",
    "load_field": "predict",
    "load_predictor": "predict",
    "FieldNotPublishedError": "publish",
    "field_state": "publish",
    "load_published": "publish",
    "OBJECTIVES": "config",
    "TrainingTexts": "texts",
    "mask_texts": "texts",
    "training_texts": "texts",
    "Trainer": "trainer",
    "train_field": "trainer",
    "calibrate_published": "trainer",
    "train_view_ids": "trainer",
}

__getattr__, __dir__ = lazy_names(__name__, _WHERE)


__all__ = [
    "OBJECTIVES",
    "FieldNotPublishedError",
    "FieldPredictor",
    "ReferringField",
    "TrainConfig",
    "Trainer",
    "TrainingTexts",
    "calibrate_published",
    "contrastive_loss",
    "field_state",
    "load_checkpoint",
    "load_field",
    "load_predictor",
    "load_published",
    "mask_texts",
    "positive_pairs",
    "save_checkpoint",
    "segmentation_loss",
    "select_top",
    "top_ratio",
    "train_field",
    "train_view_ids",
    "training_texts",
]
