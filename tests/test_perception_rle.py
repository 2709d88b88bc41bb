"""COCO RLE (encode/decode, compressed strings, polygons) and ViewDetections records."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from trackref3d import rle as R
from trackref3d.errors import FormatError
from trackref3d.perception.records import ViewDetections, from_table, to_table
from trackref3d.rle import RLE, decode, encode, polygons_to_mask


def test_known_counts_column_major():
    m = np.array([[0, 1], [1, 1], [0, 0]], dtype=bool)  # column-major: 0 1 0 | 1 1 0
    r = encode(m)
    assert r.counts.tolist() == [1, 1, 1, 2, 1]
    assert r.area() == 3 and r.bbox() == (0, 0, 2, 2)
    assert np.array_equal(decode(r), m)
    # A mask starting with foreground begins with an empty run of zeros.
    assert encode(np.ones((2, 2), bool)).counts.tolist() == [0, 4]
    assert encode(np.zeros((2, 3), bool)).counts.tolist() == [6]


def test_random_round_trips_and_bbox():
    rng = np.random.default_rng(0)
    for _ in range(300):
        h, w = rng.integers(1, 25, 2)
        m = rng.random((h, w)) < rng.random()
        r = encode(m)
        assert np.array_equal(decode(r), m)
        assert r.area() == m.sum()
        assert np.array_equal(R.decompress_counts(R.compress_counts(r.counts)), r.counts)
        assert R.from_coco(r.to_coco(compressed=True)) == r == R.from_coco(r.to_coco(compressed=False))
        if m.any():
            ys, xs = np.nonzero(m)
            assert r.bbox() == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
        else:
            assert r.bbox() == (0, 0, 0, 0)


def test_encode_is_vectorised_on_a_large_mask():
    m = np.zeros((1080, 1920), bool)
    m[100:900, 300:1500] = True
    r = encode(m)
    assert r.counts.size == 2 * 1200 + 1 and r.area() == 800 * 1200


def test_compressed_string_matches_pycocotools_algorithm():
    # Hand-derived with rleToString: 5-bit groups, continuation bit 0x20, +48; from the 4th count on, the delta to counts[i-2].
    assert R.compress_counts([5, 3, 2]) == "532"
    assert R.compress_counts([100]) == "T3"  # 100 = 4 + 3*32 -> (4|0x20)+48 'T', 3+48 '3'
    # The 4th count is stored as 1 - 2 = -1: one group 0x1f (sign bit 0x10 set, no continuation) -> 31 + 48 = 'O'.
    assert R.compress_counts([1, 2, 3, 1]) == "123O"
    assert R.decompress_counts("123O").tolist() == [1, 2, 3, 1]
    assert R.decompress_counts("T3").tolist() == [100]
    assert R.decompress_counts(R.compress_counts([7, 40, 7, 1000, 3])).tolist() == [7, 40, 7, 1000, 3]


def test_malformed_rle_is_a_format_error():
    with pytest.raises(FormatError, match="sum to 5"):
        R.from_coco({"size": [2, 3], "counts": [2, 3]}, "ann")
    with pytest.raises(FormatError, match="invalid character"):
        R.from_coco({"size": [2, 3], "counts": "6 "}, "ann")
    with pytest.raises(FormatError, match="size"):
        R.from_coco({"size": [2], "counts": [2]}, "ann")
    with pytest.raises(FormatError, match="ends in the middle"):
        R.decompress_counts("T", "ann")


def test_polygons_sample_pixel_centres():
    box = polygons_to_mask([[10, 20, 30, 20, 30, 40, 10, 40]], 60, 50)
    expected = np.zeros((60, 50), bool)
    expected[20:40, 10:30] = True  # a w x h box polygon covers exactly w * h pixels, as in COCO's area
    assert np.array_equal(box, expected)
    tri = polygons_to_mask([[0, 0, 40, 0, 0, 40]], 50, 50)
    assert abs(tri.sum() - 800) < 40 and tri[1, 1] and not tri[35, 35]
    # Two polygons of one object are united; a polygon outside the image is clipped.
    two = polygons_to_mask([[0, 0, 4, 0, 4, 4, 0, 4], [-10, 6, 100, 6, 100, 8, -10, 8]], 10, 10)
    assert two.sum() == 16 + 20
    with pytest.raises(ValueError, match="at least 3"):
        polygons_to_mask([[0, 0, 1, 1]], 4, 4)


def _dets(view="0001", masks=True):
    boxes = np.array([[1, 2, 10, 12], [0, 0, 5, 5]], np.float32)
    m = np.zeros((2, 16, 20), bool)
    m[0, 2:12, 1:10] = True
    m[1, :5, :5] = True
    d = ViewDetections(view, (16, 20), boxes, ("cup", "red mug"), np.array([0.9, 0.5], np.float32))
    return d.with_masks(m) if masks else d


def test_view_detections_validate():
    with pytest.raises(ValueError, match="2 boxes but 1 labels"):
        ViewDetections("v", (4, 4), np.zeros((2, 4)), ("a",), np.ones(2))
    with pytest.raises(ValueError, match="x2 >= x1"):
        ViewDetections("v", (4, 4), np.array([[3, 0, 1, 1]]), ("a",), np.ones(1))
    with pytest.raises(ValueError, match="mask is 3x3 but the image is 4x4"):
        ViewDetections("v", (4, 4), np.zeros((1, 4)), ("a",), np.ones(1), (encode(np.ones((3, 3))),))
    d = _dets()
    assert d.boxes.dtype == np.float32 and d.scores.dtype == np.float32 and len(d) == 2
    assert d.mask_array().shape == (2, 16, 20) and d.mask_array()[0].sum() == 90


def test_parquet_round_trip_keeps_empty_views(tmp_path):
    from trackref3d import storage

    views = [_dets("0001"), ViewDetections.empty("0002", (16, 20)), _dets("0003", masks=False)]
    storage.write_parquet(str(tmp_path / "d.parquet"), to_table(views))
    table = storage.read_parquet(str(tmp_path / "d.parquet"))
    assert table.num_rows == 4 and table.schema.field("rle_counts").type == pa.list_(pa.uint32())
    back = from_table(table, "d.parquet")
    assert list(back) == ["0001", "0002", "0003"]
    for v in views:
        assert back[v.view_id] == v
    assert back["0003"].masks is None and len(back["0002"]) == 0


def test_from_table_reports_bad_tables():
    with pytest.raises(FormatError, match="missing column"):
        from_table(pa.table({"view_id": ["a"]}), "x.parquet")
    t = to_table([_dets()])
    bad = t.set_column(t.column_names.index("width"), "width", pa.array([20, 21], pa.int32()))
    with pytest.raises(FormatError, match="disagrees"):
        from_table(bad, "x.parquet")


def test_rle_equality_ignores_empty_interior_runs():
    assert RLE(1, 4, np.array([1, 0, 0, 2, 1])) == RLE(1, 4, np.array([1, 2, 1]))  # 0 | | 0 11 0 -> 0 11 0
    assert RLE(1, 4, np.array([3, 1])) != RLE(1, 4, np.array([2, 2]))
