"""Fitting a 3DGS model to posed images (CPU, the torch renderer with geometry gradients).

- :class:`FitConfig` (:mod:`.config`), the views at the working resolution (:mod:`.views`), the
  initial model (:mod:`.init`), PSNR / SSIM and the loss (:mod:`.metrics`), the loop with gsplat's
  densification strategy (:mod:`.trainer`), the published scene (:mod:`.publish`) and
  :func:`fit_scene` (:mod:`.api`).

Importing this package imports none of its modules (no torch for the command line's options).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from trackref3d.lazy import lazy_names

if TYPE_CHECKING:
    from trackref3d.fit.api import fit_scene
    from trackref3d.fit.config import FitConfig
    from trackref3d.fit.publish import read_report

_WHERE = {"fit_scene": "api", "FitConfig": "config", "read_report": "publish"}
__all__ = ["FitConfig", "fit_scene", "read_report"]
__getattr__, __dir__ = lazy_names(__name__, _WHERE)
