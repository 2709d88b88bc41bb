"""Evaluation of referring predictors (METHOD.md, "Evaluation"); see ``docs/eval.md``.

- :class:`MaskPredictor`: the protocol every evaluated predictor satisfies (the referring
  field's ``trackref3d.field.load_predictor`` and :class:`GaussianLabelPredictor`).
- :func:`evaluate`: the referring protocol over :class:`Query` lists, with
  :func:`synthref_queries` (SynthRef's default set), :func:`read_query_file` (user queries)
  and :func:`read_lerf_ovs` (LERF-OVS frame JSON).
- :func:`evaluate_closed_set`: the 3D-OVS-style closed set (:func:`read_3dovs`, :func:`synthref_closed_set`).
- :func:`write_report`: ``report.json``, ``report.md`` and overlay PNGs, published atomically.
"""

from trackref3d.eval.base import DEFAULT_GROUPS, THRESHOLD, MaskPredictor, PairResult, Query, mean_iou, pair_counts
from trackref3d.eval.closed_set import argmax_labels, evaluate_closed_set, read_3dovs, synthref_closed_set
from trackref3d.eval.lerf import read_lerf_ovs
from trackref3d.eval.oracle import GaussianLabelPredictor
from trackref3d.eval.queryfile import QueryFileError, read_query_file
from trackref3d.eval.referring import Evaluation, evaluate, synthref_queries
from trackref3d.eval.report import markdown, write_report
from trackref3d.eval.summary import report, summary

__all__ = [
    "DEFAULT_GROUPS",
    "THRESHOLD",
    "Evaluation",
    "GaussianLabelPredictor",
    "MaskPredictor",
    "PairResult",
    "Query",
    "QueryFileError",
    "argmax_labels",
    "evaluate",
    "evaluate_closed_set",
    "markdown",
    "mean_iou",
    "pair_counts",
    "read_3dovs",
    "read_lerf_ovs",
    "read_query_file",
    "report",
    "summary",
    "synthref_closed_set",
    "synthref_queries",
    "write_report",
]
