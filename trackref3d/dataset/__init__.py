"""The consensus dataset: records, Parquet publishing and reading, COCO / Ref-LERF exports.

Masks are stored as the COCO-compatible run-length encodings of :mod:`trackref3d.rle`.

See :mod:`trackref3d.dataset.store` for the layout on disk or S3.
"""

from trackref3d.dataset.certainty import FEW_VIEWS, certainty_ranks, few_views, least_certain_first
from trackref3d.dataset.export import to_coco, write_coco, write_ref_lerf
from trackref3d.dataset.records import (
    DEFAULT_DATASET,
    ConsensusDataset,
    MaskRecord,
    TrackRecord,
    ViewRecord,
    build_dataset,
)
from trackref3d.dataset.store import (
    SCHEMA_VERSION,
    NotPublishedError,
    dataset_tables,
    list_scenes,
    read_dataset,
    read_manifest,
    scene_uri,
    write_dataset,
)

__all__ = [
    "DEFAULT_DATASET",
    "FEW_VIEWS",
    "SCHEMA_VERSION",
    "ConsensusDataset",
    "MaskRecord",
    "NotPublishedError",
    "TrackRecord",
    "ViewRecord",
    "build_dataset",
    "certainty_ranks",
    "dataset_tables",
    "few_views",
    "least_certain_first",
    "list_scenes",
    "read_dataset",
    "read_manifest",
    "scene_uri",
    "to_coco",
    "write_coco",
    "write_dataset",
    "write_ref_lerf",
]
