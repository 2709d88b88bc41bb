"""Per-view perception: protocols, records and backends chosen by spec strings.

Importing this package loads neither torch nor transformers; a backend's module is imported
when it is built (``load_detector("florence2:/models/Florence-2-large")``).
"""

from trackref3d.perception.base import Captioner, Detector, Segmenter, TextEncoder, select_device
from trackref3d.perception.records import ViewDetections, from_table, to_table
from trackref3d.perception.registry import (
    Spec,
    known,
    load_captioner,
    load_detector,
    load_segmenter,
    load_text_encoder,
    parse_spec,
    register,
    spec_for_scene,
)

__all__ = [
    "Captioner",
    "Detector",
    "Segmenter",
    "Spec",
    "TextEncoder",
    "ViewDetections",
    "from_table",
    "known",
    "load_captioner",
    "load_detector",
    "load_segmenter",
    "load_text_encoder",
    "parse_spec",
    "register",
    "spec_for_scene",
    "select_device",
    "to_table",
]
