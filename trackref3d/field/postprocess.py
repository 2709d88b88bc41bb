"""Post-processing of a field's answers: an ordered list of steps between the raw per-Gaussian
responses and the rendered logits.

Each step acts at one stage:

- ``responses``: per-Gaussian values ``(n, T)`` before rendering (:class:`NeighbourMedian`, the
  spatial median of :mod:`trackref3d.field.smoothing`). Such a step may read other Gaussians than the
  ones asked (a median reads each one's neighbours): :meth:`ResponseStep.inputs` names them, so a
  view's query computes only its visible Gaussians and what the steps read of them.
- ``logits``: rendered ``(T, H, W)`` logits (:class:`Calibration`, whose offset
  :func:`choose_calibration` takes from a checkpoint: :mod:`trackref3d.field.predict` says how).

:func:`run_responses` and :func:`run_logits` apply a list's steps of their stage in the list's order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Protocol, cast

import torch
from torch import Tensor

from trackref3d.errors import ConfigError
from trackref3d.field.smoothing import check_neighbours, nearest_neighbours, neighbour_median

#: The share of ``log(pos_weight)`` subtracted from rendered logits by the ``constant`` calibration, and
#: for fields whose checkpoint records no calibration of their own (:mod:`trackref3d.field.predict` says why half).
CALIBRATION = 0.5
#: Where a predictor's logit offset comes from: the field's own calibration, or the constant.
CALIBRATIONS = ("field", "constant")
DEFAULT_CALIBRATION = "field"


class ResponseStep(Protocol):
    """A step on per-Gaussian responses."""

    stage: ClassVar[str]  # "responses"

    def inputs(self, index: Tensor | None) -> tuple[Tensor | None, Tensor]:
        """``(needed, rows)``: the Gaussians whose values the step reads to answer the Gaussians ``index``
        (None: all, then ``needed`` is None too) and, per Gaussian of ``index``, the rows of ``needed``
        it reads."""
        ...

    def apply(self, values: Tensor, rows: Tensor) -> Tensor:
        """(n, T) values of the asked Gaussians from ``values`` (m, T) of the needed ones."""
        ...


class LogitStep(Protocol):
    """A step on rendered logits."""

    stage: ClassVar[str]  # "logits"

    def apply(self, logits: Tensor) -> Tensor:
        """(T, H, W) logits -> (T, H, W) logits."""
        ...


Step = ResponseStep | LogitStep


@dataclass
class NeighbourMedian:
    """Each Gaussian's response becomes the median over its ``k`` nearest Gaussians, itself included
    (:func:`~trackref3d.field.smoothing.neighbour_median`; neighbours computed on first use).

    Attributes:
        means: (N, 3) Gaussian centres; the neighbour indices live on their device.
        k: neighbours per Gaussian (odd, > 1; 1 would be no step at all).
    """

    stage: ClassVar[str] = "responses"
    means: Tensor
    k: int
    _index: Tensor | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        check_neighbours(self.k)

    def neighbourhoods(self) -> Tensor:
        """(N, k') int64: each Gaussian's nearest Gaussians, itself first."""
        if self._index is None:
            self._index = nearest_neighbours(self.means, self.k).to(self.means.device)
        return self._index

    def inputs(self, index: Tensor | None) -> tuple[Tensor | None, Tensor]:
        nb = self.neighbourhoods()
        if index is None:
            return None, nb
        need, rows = torch.unique(nb[index.to(nb.device)], return_inverse=True)
        return need, rows

    def apply(self, values: Tensor, rows: Tensor) -> Tensor:
        return neighbour_median(values, rows)


@dataclass(frozen=True)
class Calibration:
    """Adds ``offset`` to every rendered logit (:func:`choose_calibration`: :mod:`trackref3d.field.predict` says why)."""

    stage: ClassVar[str] = "logits"
    offset: float

    def apply(self, logits: Tensor) -> Tensor:
        return logits + self.offset


def constant_offset(pos_weight: float) -> float:
    """The ``constant`` calibration's offset: ``-CALIBRATION * log(pos_weight)``."""
    return -CALIBRATION * math.log(float(pos_weight))


def check_calibration(calibration: str) -> str:
    """``calibration`` if it is one of :data:`CALIBRATIONS`, else ConfigError naming them."""
    if calibration not in CALIBRATIONS:
        raise ConfigError("calibration", f"unknown calibration {calibration!r} (choose from {', '.join(CALIBRATIONS)})")
    return calibration


def choose_calibration(state: dict, calibration: str = DEFAULT_CALIBRATION) -> tuple[float, str]:
    """``(offset, source)`` of a checkpoint dictionary's logit offset under ``calibration`` (``field`` or
    ``constant``): its own (source ``field``) when asked and recorded, else the constant (source ``constant``)."""
    own = state.get("calibration") if check_calibration(calibration) == "field" else None
    if isinstance(own, dict) and own.get("offset") is not None:
        return float(own["offset"]), "field"
    return constant_offset(float(state.get("config", {}).get("pos_weight", 1.0))), "constant"


def run_responses(steps: Sequence[Step], index: Tensor | None, compute: Callable[[Tensor | None], Tensor]) -> Tensor:
    """(n, T) responses of the Gaussians ``index`` (None: all) after the ``responses`` steps of ``steps``
    in order; ``compute(needed)`` gives the raw (m, T) responses of the Gaussians ``needed`` (None: all)."""
    plan = []
    needed = index
    for step in reversed([cast(ResponseStep, s) for s in steps if s.stage == "responses"]):
        needed, rows = step.inputs(needed)
        plan.append((step, rows))
    values = compute(needed)
    for step, rows in reversed(plan):
        values = step.apply(values, rows)
    return values


def run_logits(steps: Sequence[Step], logits: Tensor) -> Tensor:
    """``logits`` after the ``logits`` steps of ``steps`` in order."""
    for step in steps:
        if step.stage == "logits":
            logits = cast(LogitStep, step).apply(logits)
    return logits
