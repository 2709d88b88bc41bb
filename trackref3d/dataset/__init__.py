"""The consensus dataset: masks as COCO-compatible run-length encodings (``rle``)."""

from trackref3d.dataset.rle import RLE, decode, encode, polygons_to_mask

__all__ = ["RLE", "decode", "encode", "polygons_to_mask"]
