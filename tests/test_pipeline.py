"""The Ray-free parts of :mod:`trackref3d.pipeline`, called directly: the failed-view limit and the
job's configuration, which scenes ``--scenes`` names, the per-view stage cache and its fingerprints,
the perception stages (what each actor runs) with the cache, picklable errors (how Ray sends them
from workers), the job summary, and quarantined views in the published dataset.

Nothing here starts Ray; ``tests/test_pipeline_ray.py`` runs the whole job on a real Ray head."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from trackref3d import storage
from trackref3d.errors import ConfigError, FormatError, SceneFormatError, StorageError, TrackRef3DError
from trackref3d.perception.records import ViewDetections, to_table
from trackref3d.perception.registry import spec_for_scene
from trackref3d.pipeline import JobSummary, LabelJobConfig, SceneReport, resolve_scenes
from trackref3d.pipeline.cache import StageCache, backend_fingerprint, cache_root, count_entries
from trackref3d.pipeline.options import failed_view_limit
from trackref3d.pipeline.stages import Chunk, DetectStage, SegmentStage, StageOutput
from trackref3d.pipeline.summary import PUBLISHED, error_message, write_snapshot
from trackref3d.pipeline.train_job import FieldReport, trained_line
from trackref3d.synth.generate import SceneParams, make_scene

BATCH = 4
N_VIEWS = 16
SIZE = (72, 96)  # (height, width) of the scene's views


@pytest.fixture(scope="module")
def scene_uri(tmp_path_factory) -> str:
    out = str(tmp_path_factory.mktemp("pipeline-scenes") / "s0")
    make_scene(out, SceneParams.profile("tiny", seed=0, objects=4, views=N_VIEWS, width=SIZE[1], height=SIZE[0]))
    return out


@pytest.fixture(scope="module")
def scene(scene_uri):
    from trackref3d.scene import load_scene

    return load_scene(scene_uri)


def chunks_of(scene, batch_size: int = BATCH) -> list[Chunk]:
    """The scene's views as the job chunks them: consecutive runs of ``batch_size`` in capture order."""
    views = [v for v in scene.views if v.image_uri is not None]
    h = scene.content_hash()
    return [Chunk(scene.uri, h, i // batch_size, tuple(views[i : i + batch_size])) for i in range(0, len(views), batch_size)]


def fingerprints(scene, batch_size: int = BATCH) -> tuple[str, str]:
    """The detect and segment fingerprints of the bare ``simulated`` specs, as ``prepare_scene`` makes them."""
    det = backend_fingerprint(spec_for_scene("simulated", scene.uri).text, batch_size=batch_size, device=None)
    seg = backend_fingerprint(spec_for_scene("simulated", scene.uri).text, batch_size=batch_size, device=None, upstream=det)
    return det, seg


@pytest.fixture(scope="module")
def detections(scene) -> list[StageOutput]:
    """The detect stage's output per chunk, without a cache: what every cached run must equal."""
    stage = DetectStage("simulated", batch_size=BATCH, num_cpus=1)
    return [stage(c) for c in chunks_of(scene)]


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    """The stages set torch's threads and OMP_NUM_THREADS from their CPU request: put both back."""
    import torch

    monkeypatch.setenv("OMP_NUM_THREADS", os.environ.get("OMP_NUM_THREADS", "1"))
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def as_dict(outputs: list[StageOutput]) -> dict[str, ViewDetections]:
    return {d.view_id: d for out in outputs for d in out.detections}


# --------------------------------------------------------------------------- the failed-view limit and the config


@pytest.mark.parametrize(
    ("limit", "n", "expected"),
    [
        ("10%", 16, 1),
        ("0", 16, 0),
        ("3", 16, 3),
        ("100%", 16, 16),
        ("100%", 7, 7),
        ("0%", 16, 0),
        (3, 16, 3),
        ("12.5%", 16, 2),
        (" 2 ", 5, 2),
        ("10%", 9, 0),
    ],
)
def test_failed_view_limit(limit, n, expected):
    assert failed_view_limit(limit, n) == expected


@pytest.mark.parametrize("limit", ["-1", "abc", "150%", "-5%", "", "%", "2.5", "nan%", "1e9999%"])
def test_failed_view_limit_rejects(limit):
    with pytest.raises(ConfigError) as exc:
        failed_view_limit(limit, 16)
    assert exc.value.where == "--max-failed-views" and repr(limit) in exc.value.problem


@pytest.mark.parametrize(
    ("options", "option"),
    [
        ({"workers": 0}, "--workers"),
        ({"batch_size": 0}, "--batch-size"),
        ({"cpus_per_worker": -1}, "--cpus-per-worker"),
        ({"gpus_per_worker": -0.5}, "--gpus-per-worker"),
        ({"retries": -1}, "--retries"),
        ({"max_failed_views": "abc"}, "--max-failed-views"),
        ({"max_failed_views": "-1"}, "--max-failed-views"),
        ({"max_failed_views": "150%"}, "--max-failed-views"),
    ],
)
def test_label_job_config_rejects(options, option):
    with pytest.raises(ConfigError) as exc:
        LabelJobConfig(out="/tmp/out", detector="simulated", **options)
    assert option in exc.value.where


def test_label_job_config_pools():
    base = LabelJobConfig(out="/tmp/out", detector="simulated", workers=3, cpus_per_worker=2, scene_cpus=1.5)
    assert base.pools == ["detect"]
    assert base.cluster_cpus() == 3 * 2 * 1 + 2 * 1.5
    assert dataclasses.replace(base, segmenter="simulated").pools == ["detect", "segment"]
    assert dataclasses.replace(base, captioner="vlm:/m").pools == ["detect", "caption"]
    full = dataclasses.replace(base, segmenter="simulated", captioner="vlm:/m")
    assert full.pools == ["detect", "segment", "caption"] and full.cluster_cpus() == 3 * 2 * 3 + 2 * 1.5
    ok = LabelJobConfig(out="/tmp/out", detector="simulated", max_failed_views="0", cpus_per_worker=0, retries=0)
    assert ok.max_failed_views == "0"


# --------------------------------------------------------------------------- which scenes a job labels


def test_resolve_scenes_from_a_listing_file(tmp_path):
    (tmp_path / "lists").mkdir()
    listing = tmp_path / "lists" / "scenes.txt"
    listing.write_text(
        "# scenes to label\n"
        "\n"
        "batch1/a\n"
        "   batch1/b   # the second one\n"
        "\t\n"
        "/data/scenes/c\n"
        "s3://bucket/scenes/d\n"
        "  # indented comment\n"
    )
    assert resolve_scenes(str(listing)) == [
        str(tmp_path / "lists" / "batch1" / "a"),
        str(tmp_path / "lists" / "batch1" / "b"),
        "/data/scenes/c",
        "s3://bucket/scenes/d",
    ]


def test_resolve_scenes_rejects_a_duplicate_line(tmp_path):
    listing = tmp_path / "scenes.txt"
    listing.write_text("# header\na\nb\n\na\n")
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(str(listing))
    assert exc.value.where == f"{listing}:5" and "'a'" in exc.value.problem and "twice" in exc.value.problem
    absolute = tmp_path / "abs.txt"
    absolute.write_text(f"a\n{tmp_path / 'a'}\n")  # the same scene, relative then absolute
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(str(absolute))
    assert exc.value.where == f"{absolute}:2"


def test_resolve_scenes_rejects_the_same_scene_spelled_twice(tmp_path):
    listing = tmp_path / "scenes.txt"
    listing.write_text("s0\n./s0/\n")
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(str(listing))
    assert exc.value.where == f"{listing}:2"


def test_resolve_scenes_rejects_an_empty_listing(tmp_path):
    listing = tmp_path / "scenes.txt"
    listing.write_text("# nothing yet\n\n   \n")
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(str(listing))
    assert exc.value.where == str(listing) and "lists no scenes" in exc.value.problem
    empty = tmp_path / "empty.txt"
    empty.write_text("")
    with pytest.raises(ConfigError, match="lists no scenes"):
        resolve_scenes(str(empty))


@pytest.fixture
def scenes_folder(scene_uri, tmp_path) -> Path:
    """A folder of two scenes (a full copy, a Gaussian model alone) beside things that are not scenes."""
    root = tmp_path / "scenes"
    shutil.copytree(scene_uri, root / "zeta")  # transforms.json, images and gaussians.ply
    (root / "alpha").mkdir()
    shutil.copy(Path(scene_uri) / "gaussians.ply", root / "alpha" / "gaussians.ply")
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("not a scene")
    for ignored in (".hidden", "_cache"):  # scenes, but hidden / internal
        (root / ignored).mkdir()
        shutil.copy(Path(scene_uri) / "transforms.json", root / ignored / "transforms.json")
    (root / "listing.txt").write_text("zeta\n")  # a file, not a sub-folder
    return root


def test_resolve_scenes_from_a_folder_of_scenes(scenes_folder):
    assert resolve_scenes(str(scenes_folder)) == [str(scenes_folder / "alpha"), str(scenes_folder / "zeta")]


def test_resolve_scenes_from_a_relative_folder_gives_absolute_uris(scenes_folder, monkeypatch):
    """Like a scene named directly and the entries of a listing file, a relative folder's scenes come
    back absolute: the job reads them in Ray workers, whose working directory is not the caller's."""
    monkeypatch.chdir(scenes_folder.parent)
    assert resolve_scenes("scenes/zeta") == [str(scenes_folder / "zeta")]
    assert resolve_scenes("scenes") == [str(scenes_folder / "alpha"), str(scenes_folder / "zeta")]


def test_resolve_scenes_of_a_scene_is_the_scene(scene_uri):
    assert resolve_scenes(scene_uri) == [scene_uri]
    assert resolve_scenes(scene_uri + "/") == [scene_uri]


def test_resolve_scenes_errors(tmp_path, scene_uri):
    missing = str(tmp_path / "missing")
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(missing)
    assert exc.value.where == missing and "does not exist" in exc.value.problem
    none = tmp_path / "none"
    (none / "notes").mkdir(parents=True)
    (none / "notes" / "readme.txt").write_text("not a scene")
    (none / ".hidden").mkdir()
    shutil.copy(Path(scene_uri) / "transforms.json", none / ".hidden" / "transforms.json")
    (none / "file.txt").write_text("x")
    with pytest.raises(ConfigError) as exc:
        resolve_scenes(str(none))
    assert exc.value.where == str(none) and "holds no scenes" in exc.value.problem
    (tmp_path / "bare").mkdir()
    with pytest.raises(ConfigError, match="holds no scenes"):
        resolve_scenes(str(tmp_path / "bare"))


# --------------------------------------------------------------------------- the stage cache


def hand_made(view_id: str = "0001") -> ViewDetections:
    masks = np.zeros((2, *SIZE), bool)
    masks[0, 10:20, 5:30] = True
    masks[1, 40:71, 60:96] = True
    boxes = np.array([[5, 10, 30, 20], [60, 40, 96, 71]], np.float32)
    scores = np.array([0.9, 0.25], np.float32)
    return ViewDetections(view_id, SIZE, boxes, ("mug", "coffee table"), scores).with_masks(masks)


def test_stage_cache_round_trip(tmp_path):
    cache = StageCache(str(tmp_path / "_cache"), "segment", "ab" * 32, "f" * 64)
    det = hand_made("0001")
    empty = ViewDetections.empty("0002", SIZE)
    unmasked = ViewDetections("0003", SIZE, [[1, 2, 3, 4]], ["cup"], [0.5])
    assert cache.get("0001") is None and count_entries(cache.root, "segment") == 0
    for d in (det, empty, unmasked):
        cache.put(d)
    got = cache.get("0001")
    assert got == det and got.masks is not None and np.array_equal(got.mask_array(), det.mask_array())
    assert cache.get("0002") == empty and len(cache.get("0002")) == 0
    assert cache.get("0003") == unmasked and cache.get("0003").masks is None
    assert cache.get_many(["0003", "0009", "0001"]) == {"0003": unmasked, "0001": det}
    assert count_entries(cache.root, "segment") == 3 and count_entries(cache.root, "detect") == 0
    Path(cache.uri("0004") + ".tmp-deadbeef").write_bytes(b"half a write")  # what a writer killed mid-write leaves
    assert count_entries(cache.root, "segment") == 3 and cache.get("0004") is None
    assert cache.uri("0001").startswith(os.path.join(cache.root, "segment", "ab" * 8) + os.sep)
    assert cache.uri("0001").endswith(".parquet") and len({cache.uri(v) for v in ("0001", "0002", "0003")}) == 3


def test_stage_cache_misses_for_another_fingerprint_scene_or_stage(tmp_path):
    root = str(tmp_path / "_cache")
    cache = StageCache(root, "detect", "ab" * 32, "f" * 64)
    cache.put(hand_made("0001"))
    assert cache.get("0001") == hand_made("0001")
    for other in (
        StageCache(root, "detect", "ab" * 32, "e" * 64),  # another backend
        StageCache(root, "detect", "ab" * 31 + "cd", "f" * 64),  # same folder (hash[:16]), another scene
        StageCache(root, "detect", "cd" * 32, "f" * 64),
        StageCache(root, "segment", "ab" * 32, "f" * 64),
    ):
        assert other.get("0001") is None and other.uri("0001") != cache.uri("0001")
    assert count_entries(root, "detect") == 1 and count_entries(str(tmp_path / "nothing"), "detect") == 0


def test_a_damaged_cache_entry_is_a_missing_one(tmp_path):
    cache = StageCache(str(tmp_path / "_cache"), "detect", "ab" * 32, "f" * 64)
    cache.put(hand_made("0001"))
    cache.put(hand_made("0002"))
    storage.write_bytes(cache.uri("0001"), b"PAR1 not really a parquet file")
    assert cache.get("0001") is None and cache.get("0002") == hand_made("0002")
    Path(cache.uri("0002")).write_bytes(Path(cache.uri("0002")).read_bytes()[:-20])  # truncated
    assert cache.get("0002") is None
    storage.write_parquet(cache.uri("0002"), to_table([hand_made("0005")]))  # a readable entry of another view
    assert cache.get("0002") is None
    assert cache.get_many(["0001", "0002"]) == {}


def test_backend_fingerprint():
    base = backend_fingerprint("florence2:/models/florence", batch_size=4, device=None)
    assert base == backend_fingerprint("florence2:/models/florence", batch_size=4, device=None)
    assert len(base) == 64 and int(base, 16) >= 0
    others = [
        backend_fingerprint("florence2:/models/florence2", batch_size=4, device=None),
        backend_fingerprint("florence2:/models/florence?threshold=0.3", batch_size=4, device=None),
        backend_fingerprint("florence2:/models/florence", batch_size=8, device=None),
        backend_fingerprint("florence2:/models/florence", batch_size=4, device="cpu"),
        backend_fingerprint("florence2:/models/florence", batch_size=4, device="cuda"),
        backend_fingerprint("florence2:/models/florence", batch_size=4, device=None, upstream="1" * 64),
        backend_fingerprint("florence2:/models/florence", batch_size=4, device=None, upstream="2" * 64),
    ]
    assert len({base, *others}) == len(others) + 1


def test_backend_fingerprint_follows_a_local_weights_folder(tmp_path):
    weights = tmp_path / "weights"
    (weights / "sub").mkdir(parents=True)
    (weights / "config.json").write_text("{}")
    model = weights / "sub" / "model.safetensors"
    model.write_bytes(b"x" * 100)
    spec = f"florence2:{weights}"

    def fp() -> str:
        return backend_fingerprint(spec, batch_size=4, device=None)

    first = fp()
    assert fp() == first
    stat = model.stat()
    model.write_bytes(b"x" * 101)
    os.utime(model, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # the size alone changes
    assert fp() != first
    model.write_bytes(b"x" * 100)
    os.utime(model, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert fp() == first  # back as it was
    (weights / "tokenizer.json").write_text("{}")
    assert fp() != first
    single = backend_fingerprint(f"florence2:{model}", batch_size=4, device=None)  # a weights file
    model.write_bytes(b"y" * 7)
    assert backend_fingerprint(f"florence2:{model}", batch_size=4, device=None) != single


def test_cache_root():
    assert cache_root("/data/out", "ds") == os.path.join("/data/out", "ds", "_cache")
    assert cache_root("s3://bucket/out/", "ds") == "s3://bucket/out/ds/_cache"
    with pytest.raises(ConfigError):
        cache_root("/data/out", "../up")


# --------------------------------------------------------------------------- the perception stages, Ray-free


def test_detect_stage_with_the_cache(scene, detections, tmp_path):
    root = str(tmp_path / "_cache")
    fp, _ = fingerprints(scene)
    chunks = chunks_of(scene)
    stage = DetectStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    first = [stage(c, fp) for c in chunks]
    assert [(o.computed, o.cached) for o in first] == [(BATCH, 0)] * (N_VIEWS // BATCH)
    assert [[d.view_id for d in o.detections] for o in first] == [c.view_ids for c in chunks]
    assert as_dict(first) == as_dict(detections) and all(d.masks is not None for d in as_dict(first).values())
    assert count_entries(root, "detect") == N_VIEWS and count_entries(root, "segment") == 0

    # A new actor: every view is cached, so it loads no model at all.
    fresh = DetectStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    second = [fresh(c, fp) for c in chunks]
    assert [(o.computed, o.cached) for o in second] == [(0, BATCH)] * (N_VIEWS // BATCH)
    assert as_dict(second) == as_dict(first) and fresh.loads == 0
    assert [[d.view_id for d in o.detections] for o in second] == [c.view_ids for c in chunks]

    # One view's entry lost (deleted) and another's damaged: the chunk runs whole, only they are computed.
    cache = StageCache(root, "detect", scene.content_hash(), fp)
    os.remove(cache.uri("0005"))
    storage.write_bytes(cache.uri("0010"), b"garbage")
    third = [fresh(c, fp) for c in chunks]
    assert [(o.computed, o.cached) for o in third] == [(0, 4), (1, 3), (1, 3), (0, 4)]
    assert as_dict(third) == as_dict(first) and fresh.loads == 1
    assert [[d.view_id for d in o.detections] for o in third] == [c.view_ids for c in chunks]
    assert cache.get("0005") == as_dict(first)["0005"] and cache.get("0010") == as_dict(first)["0010"]
    assert count_entries(root, "detect") == N_VIEWS

    # Another fingerprint (batch size) misses everything; no fingerprint means no cache.
    other = backend_fingerprint(spec_for_scene("simulated", scene.uri).text, batch_size=8, device=None)
    assert (fresh(chunks[0], other).computed, fresh(chunks[0], None).computed) == (BATCH, BATCH)
    assert count_entries(root, "detect") == N_VIEWS + BATCH


def test_segment_stage_with_the_cache(scene, detections, tmp_path):
    root = str(tmp_path / "_cache")
    _, fp = fingerprints(scene)
    chunks = chunks_of(scene)
    stage = SegmentStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    first = [stage(c, o.detections, fp) for c, o in zip(chunks, detections)]
    assert [(o.computed, o.cached) for o in first] == [(BATCH, 0)] * (N_VIEWS // BATCH)
    segmented, detected = as_dict(first), as_dict(detections)
    assert list(segmented) == list(detected)
    for vid, d in segmented.items():  # the detector's boxes, labels and scores, with the segmenter's masks
        assert d.masks is not None and len(d.masks) == len(d) == len(detected[vid])
        assert np.array_equal(d.boxes, detected[vid].boxes) and d.labels == detected[vid].labels
    assert count_entries(root, "segment") == N_VIEWS and count_entries(root, "detect") == 0

    fresh = SegmentStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    second = [fresh(c, o.detections, fp) for c, o in zip(chunks, detections)]
    assert [(o.computed, o.cached) for o in second] == [(0, BATCH)] * (N_VIEWS // BATCH)
    assert as_dict(second) == segmented and fresh.loads == 0

    cache = StageCache(root, "segment", scene.content_hash(), fp)
    os.remove(cache.uri("0007"))
    third = fresh(chunks[1], detections[1].detections, fp)
    assert (third.computed, third.cached) == (1, BATCH - 1)
    assert [d.view_id for d in third.detections] == chunks[1].view_ids
    assert third.detections == first[1].detections and cache.get("0007") == segmented["0007"]
    assert count_entries(root, "segment") == N_VIEWS


@pytest.fixture
def corrupt_scene(scene_uri, tmp_path):
    """A copy of the scene whose view 0006 is a truncated PNG."""
    from trackref3d.scene import load_scene

    copy = tmp_path / "corrupt"
    shutil.copytree(scene_uri, copy)
    png = copy / "images" / "0006.png"
    png.write_bytes(png.read_bytes()[:200])
    return load_scene(str(copy)), str(png)


def test_a_corrupt_image_fails_its_chunk(corrupt_scene, detections, tmp_path):
    scene, png = corrupt_scene
    chunks = chunks_of(scene)
    assert "0006" in chunks[1].view_ids
    fp, seg_fp = fingerprints(scene)
    root = str(tmp_path / "_cache")
    det = DetectStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    with pytest.raises(SceneFormatError) as exc:
        det(chunks[1], fp)
    assert exc.value.where == png and "0006.png" in str(exc.value)
    assert count_entries(root, "detect") == 0  # nothing of the failed chunk is written
    assert det(chunks[0], fp).computed == BATCH  # the scene's other chunks are fine
    single = dataclasses.replace(chunks[1], index=(1, 2), views=(chunks[1].views[2],))
    assert single.view_ids == ["0006"]
    with pytest.raises(SceneFormatError) as exc:
        det(single, fp)
    assert exc.value.where == png
    seg = SegmentStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    with pytest.raises(SceneFormatError) as exc:
        seg(chunks[1], detections[1].detections, seg_fp)
    assert exc.value.where == png


def test_stage_ready_and_model_loads(scene, scene_uri, tmp_path):
    per_scene = DetectStage("simulated", batch_size=BATCH, num_cpus=1)
    assert per_scene.per_scene and per_scene.ready() == {"loads": 0, "threads": 1, "pid": os.getpid(), "scene_reads": 0}
    per_scene(chunks_of(scene)[0])
    per_scene(chunks_of(scene)[1])
    assert per_scene.ready()["loads"] == 1  # one backend per scene, kept
    other = str(tmp_path / "other")
    shutil.copytree(scene_uri, other)
    per_scene.backend(other)
    per_scene.backend(scene_uri)
    assert per_scene.loads == 2  # both kept (two backends per actor)

    fixed = SegmentStage(f"simulated:{scene_uri}", batch_size=BATCH, num_cpus=2.7)
    assert not fixed.per_scene and fixed.ready() == {"loads": 1, "threads": 2, "pid": os.getpid(), "scene_reads": 0}
    assert os.environ["OMP_NUM_THREADS"] == "2"
    fixed.backend(other)  # a fixed spec is the same backend for every scene
    assert fixed.loads == 1
    with pytest.raises(TrackRef3DError):  # a bad fixed spec fails when the actor starts
        DetectStage(f"simulated:{tmp_path / 'missing'}", num_cpus=1)
    DetectStage("simulated?profile=nope", num_cpus=1)  # per scene: nothing is loaded yet ...
    with pytest.raises(ConfigError, match="nope"):  # ... until a scene's chunk comes
        DetectStage("simulated?profile=nope", num_cpus=1)(chunks_of(scene)[0])


# --------------------------------------------------------------------------- errors cross process boundaries


def all_error_classes() -> list[type]:
    import trackref3d.dataset.store  # noqa: F401  (define every subclass)
    import trackref3d.eval.queryfile  # noqa: F401
    import trackref3d.pipeline.local  # noqa: F401

    out: list[type] = []
    todo: list[type] = [TrackRef3DError]
    while todo:
        cls = todo.pop()
        out.append(cls)
        todo.extend(cls.__subclasses__())
    return out


def test_every_error_class_is_checked():
    names = {c.__name__ for c in all_error_classes()}
    assert names >= {
        "TrackRef3DError",
        "FormatError",
        "SceneFormatError",
        "StorageError",
        "ConfigError",
        "NothingToLabelError",
        "NotPublishedError",
        "QueryFileError",
    }


@pytest.mark.parametrize("cls", all_error_classes(), ids=lambda c: c.__name__)
def test_errors_survive_pickling(cls):
    exc = cls("s3://bucket/scenes/s0/images/0005.png", "not a readable image (truncated)")
    try:
        raise exc
    except TrackRef3DError as raised:  # with a traceback, as in a worker
        back = pickle.loads(pickle.dumps(raised))
    assert type(back) is cls and isinstance(back, TrackRef3DError)
    assert (back.where, back.problem) == (exc.where, exc.problem)
    assert str(back) == str(exc) == "s3://bucket/scenes/s0/images/0005.png: not a readable image (truncated)"
    assert back.args == exc.args


def test_query_file_error_keeps_its_entry():
    from trackref3d.eval.queryfile import QueryFileError

    for entry in (3, 0, None):
        back = pickle.loads(pickle.dumps(QueryFileError("queries.json", "'views' must be a list", entry)))
        assert type(back) is QueryFileError and isinstance(back, FormatError)
        assert (back.where, back.problem, back.entry) == ("queries.json", "'views' must be a list", entry)
    nested = pickle.loads(pickle.dumps({"error": StorageError("s3://b/k", "denied"), "n": 1}))
    assert isinstance(nested["error"], StorageError) and nested["error"].where == "s3://b/k"


# --------------------------------------------------------------------------- the job summary


def reports() -> list[SceneReport]:
    return [
        SceneReport(
            "/s/a",
            "published",
            "a",
            "/out/d/a",
            views=16,
            computed=10,
            cached=6,
            quarantined={"0003": "detect: boom"},
            counts={"tracks": 5},
            timings={"total": 2.0},
        ),
        SceneReport("/s/b", "failed", "b", error="transforms.json: invalid JSON", views=0),
        SceneReport("/s/c", "skipped", "c", "/out/d/c"),
        SceneReport(
            "/s/d", "published", "d", "/out/d/d", views=8, computed=8, quarantined={"0001": "segment: x", "0002": "detect: y"}
        ),
    ]


def test_job_summary_totals():
    s = JobSummary(
        "job-1", "d", "/out", reports(), workers=2, backends={"detector": "simulated"}, seconds=4.0, perception_seconds=3.0
    )
    assert s.totals() == {
        "scenes": 4,
        "published": 2,
        "failed": 1,
        "skipped": 1,
        "views": 24,
        "computed": 18,
        "cached": 6,
        "quarantined": 3,
        "supports_computed": 0,
        "supports_cached": 0,
        "fitted": 0,
        "fit_cached": 0,
        "views_per_second": 4.5,
        "perception_seconds": 3.0,
        "perception_views_per_second": 6.0,
    }
    assert not s.ok and [r.uri for r in s.by_status("published")] == ["/s/a", "/s/d"]
    d = s.to_dict()
    assert d["job_id"] == "job-1" and d["dataset"] == "d" and d["out"] == "/out" and d["workers"] == 2
    assert d["backends"] == {"detector": "simulated"} and d["seconds"] == 4.0 and d["totals"] == s.totals()
    assert [r["status"] for r in d["scenes"]] == ["published", "failed", "skipped", "published"]
    assert d["scenes"][0] == {
        "uri": "/s/a",
        "status": "published",
        "scene_id": "a",
        "dataset_uri": "/out/d/a",
        "error": None,
        "views": 16,
        "computed": 10,
        "cached": 6,
        "supports_computed": 0,
        "supports_cached": 0,
        "supports_in_finish": 0,
        "quarantined": {"0003": "detect: boom"},
        "fit": None,
        "counts": {"tracks": 5},
        "timings": {"total": 2.0},
    }
    assert d["scenes"][1]["error"] == "transforms.json: invalid JSON"
    import json

    assert json.loads(json.dumps(d)) == d


def test_job_summary_ok_and_no_time():
    good = JobSummary("j", "d", "/out", [r for r in reports() if r.status != "failed"], 1, {})
    assert good.ok and good.totals()["views_per_second"] == 0.0 and good.totals()["failed"] == 0
    empty = JobSummary("j", "d", "/out", [], 1, {}, seconds=3.0)
    assert empty.ok and empty.totals() == {
        "scenes": 0,
        "published": 0,
        "failed": 0,
        "skipped": 0,
        "views": 0,
        "computed": 0,
        "cached": 0,
        "quarantined": 0,
        "supports_computed": 0,
        "supports_cached": 0,
        "fitted": 0,
        "fit_cached": 0,
        "views_per_second": 0.0,
        "perception_seconds": 0.0,
        "perception_views_per_second": 0.0,
    }
    pending = JobSummary("j", "d", "/out", [SceneReport("/s/x")], 1, {}, seconds=1.0)
    assert pending.ok and pending.totals()["scenes"] == 1 and pending.totals()["published"] == 0
    a, b = SceneReport("/a"), SceneReport("/b")
    a.quarantined["0001"] = "x"
    assert b.quarantined == {} and b.counts == {} and b.timings == {}  # no shared defaults


def test_error_message_unwraps_and_shortens():
    class Wrapped(Exception):  # what Ray raises for a task's failure: the worker's exception as ``cause``
        def __init__(self, cause):
            super().__init__("ray.exceptions.RayTaskError: traceback ...")
            self.cause = cause

    assert error_message(Wrapped(ConfigError("scene.json", "bad pose"))) == "scene.json: bad pose"
    assert error_message(ValueError("Traceback\n  line 3\nValueError: the last line")) == "ValueError: the last line"
    assert error_message(KeyError()) == "KeyError" and error_message(RuntimeError("  ")) == "RuntimeError"
    assert error_message(RuntimeError("x" * 600)) == "x" * 500


def test_write_snapshot_logs_a_failed_write(tmp_path):
    logged = []
    summary = JobSummary("j", "d", "/out", [SceneReport("/s/x")], 1, {}, state="running")
    uri = str(tmp_path / "_jobs" / "j.json")
    write_snapshot(uri, summary, logged.append)
    assert storage.read_json(uri)["state"] == "running" and logged == []
    (tmp_path / "file").write_text("not a folder")
    blocked = str(tmp_path / "file" / "j.json")
    write_snapshot(blocked, summary, logged.append)
    assert len(logged) == 1 and logged[0].startswith(f"warning: could not write the progress snapshot to {blocked}: ")


def test_trained_line_with_and_without_a_final_loss():
    """A trainer with an empty history (0 steps) has no final loss: the job's log line says so
    instead of failing the job driver."""
    rep = FieldReport("/d/s0", "s0", "/d/_fields/s0/field.pt", PUBLISHED, steps=120, final_loss=0.123456, seconds=3.04)
    assert trained_line(rep) == "trained s0: 120 steps, final loss 0.1235 in 3.0 s; wrote /d/_fields/s0/field.pt"
    none = dataclasses.replace(rep, steps=0, final_loss=None)
    assert trained_line(none) == "trained s0: 0 steps, final loss n/a in 3.0 s; wrote /d/_fields/s0/field.pt"


def test_the_train_plan_trains_resumes_and_skips_without_ray():
    from trackref3d.field.config import TrainConfig
    from trackref3d.pipeline.options import TrainJobConfig
    from trackref3d.pipeline.train_job import RESUME, SKIP, TRAIN, FieldSeen, plan_train_job

    seen = {
        "a": FieldSeen(),  # nothing there
        "b": FieldSeen(trained=(6.0, 84)),  # published for the epochs asked
        "c": FieldSeen(trained=(6.0, 84), staged=True),  # published, and a retrain was interrupted
        "e": FieldSeen(trained=(2.0, 28)),  # published for fewer epochs
        "f": FieldSeen(busy=True),  # another run trains it now
        "g": FieldSeen(partial=True),  # an unfinished checkpoint of the kind written before publishing
    }

    def look(uri: str) -> FieldSeen:
        assert uri == f"/d/_fields/{uri.split('/')[-2]}/field.pt"
        return seen[uri.split("/")[-2]]

    found = [("/d", sid) for sid in seen]
    plan = plan_train_job(["/d"], TrainJobConfig(training=TrainConfig(epochs=6)), found, look, job_id="j")
    assert [f.action for f in plan.fields] == [TRAIN, SKIP, RESUME, RESUME, SKIP, RESUME]
    assert plan.summary_uri == "/d/_fields/_jobs/j.json" and [f.scene_id for f in plan.todo] == ["a", "c", "e", "g"]
    assert plan.fields[0].dataset_uri == "/d/a" and plan.config.epochs == 6
    over = plan_train_job(["/d"], TrainJobConfig(training=TrainConfig(epochs=6), overwrite=True), found, look, job_id="j")
    assert [f.action for f in over.fields] == [TRAIN, TRAIN, TRAIN, TRAIN, SKIP, TRAIN]
    assert "stays until the new one replaces it" in over.fields[1].reason
    elsewhere = plan_train_job(["/d"], TrainJobConfig(out="/o"), found[:1], lambda uri: FieldSeen(), job_id="k")
    assert elsewhere.fields[0].field_uri == "/o/a/field.pt" and elsewhere.summary_uri == "/o/_jobs/k.json"


def test_a_snapshot_whose_driver_died_reads_lost(tmp_path):
    import subprocess
    import sys
    import time

    from trackref3d.pipeline.summary import RUNNING, LiveSummary, observed_state
    from trackref3d.pipeline.train_job import TrainJobSummary

    uri = str(tmp_path / "j.json")
    summary = TrainJobSummary("j", "/d", "/d/_fields", [FieldReport("/d/s0", "s0", "/d/_fields/s0/field.pt", RUNNING)])
    with LiveSummary(uri, print, every=0.05) as live:
        live.running(summary)
        first = storage.read_json(uri)
        assert first["state"] == "running" and first["driver"]["pid"] == os.getpid() and observed_state(first) == "running"
        time.sleep(0.3)
        assert storage.read_json(uri)["driver"]["heartbeat_at"] > first["driver"]["heartbeat_at"]  # the heartbeat
        live.finish(summary)
    final = storage.read_json(uri)
    assert final["state"] == "finished" and "driver" not in final and observed_state(final) == "finished"
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    dead = {**first, "driver": {**first["driver"], "pid": int(gone.stdout)}}  # this host, a process that exited
    assert observed_state(dead) == "lost"
    beat = {"host": "another-host", "pid": os.getpid()}
    assert observed_state({**first, "driver": {**beat, "heartbeat_at": time.time() - 3600}}) == "lost"
    assert observed_state({**first, "driver": {**beat, "heartbeat_at": time.time()}}) == "running"
    assert observed_state({k: v for k, v in first.items() if k != "driver"}) == "running"  # no record: cannot tell


# --------------------------------------------------------------------------- quarantined views in the dataset


class HashEncoder:
    """A text encoder with no model: a fixed random unit vector per text."""

    name = "hash"

    def encode_sentences(self, texts):
        import torch

        out = []
        for t in texts:
            rng = np.random.default_rng(int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little"))
            v = rng.standard_normal(32)
            out.append(v / np.linalg.norm(v))
        return torch.tensor(np.asarray(out).reshape(-1, 32), dtype=torch.float32)

    def encode_words(self, texts):  # pragma: no cover - unused by the consensus
        return self.encode_sentences(texts)


@pytest.fixture(scope="module")
def quarantined_dataset(scene, detections):
    from trackref3d.pipeline.local import label_detections

    dets = {vid: d for vid, d in as_dict(detections).items() if vid != "0003"}
    result = label_detections(
        scene,
        dets,
        tracker="flow",
        text_encoder=HashEncoder(),
        quarantined={"0003": "detect: boom"},
        backends={"detector": "simulated"},
    )
    return result, result.to_dataset("pipe")


def test_the_dataset_records_quarantined_views(quarantined_dataset, tmp_path):
    from trackref3d.dataset import read_dataset, read_manifest, write_dataset

    result, ds = quarantined_dataset
    assert result.quarantined == {"0003": "detect: boom"} and ds.quarantined == {"0003": "detect: boom"}
    assert "0003" in [v.view_id for v in ds.views] and ds.masks_in("0003") == [] and ds.tracks
    assert ds.counts()["quarantined_views"] == 1
    uri = write_dataset(ds, str(tmp_path))
    back = read_dataset(uri)
    assert back == ds and back.quarantined == {"0003": "detect: boom"}
    manifest = read_manifest(uri)
    assert manifest["quarantined"] == {"0003": "detect: boom"} and manifest["counts"]["quarantined_views"] == 1
    clean = dataclasses.replace(ds, quarantined={})
    assert clean != ds and clean.counts()["quarantined_views"] == 0
    clean_uri = write_dataset(clean, str(tmp_path / "clean"))
    assert read_dataset(clean_uri).quarantined == {} and read_manifest(clean_uri)["counts"]["quarantined_views"] == 0


def test_dataset_equality_ignores_timings_only(quarantined_dataset):
    _, ds = quarantined_dataset
    stats = ds.tracking["stats"]
    assert "seconds" in stats and "opened" in stats
    timed = dataclasses.replace(
        ds,
        tracking={
            **ds.tracking,
            "stats": {
                **stats,
                "seconds": stats["seconds"] + 60,
                "supports_s": 12.5,
                "params": {**stats["params"], "warp_s": 1.0},
            },
        },
        timings={k: v + 1.0 for k, v in ds.timings.items()},
    )
    assert timed == ds and ds == timed
    for changed in (
        {**stats, "opened": stats["opened"] + 1},
        {**stats, "params": {**stats["params"], "iou_threshold": 0.25}},
        {**stats, "extra": 1},
    ):
        assert dataclasses.replace(ds, tracking={**ds.tracking, "stats": changed}) != ds
    assert dataclasses.replace(ds, tracking={**ds.tracking, "tracker": "gaussian"}) != ds


# --------------------------------------------------------------------------- the supports stage


def _same_tracks(a, b) -> bool:
    same = a.assignment.keys() == b.assignment.keys() and a.tracks.keys() == b.tracks.keys()
    same = same and all(np.array_equal(a.assignment[v], b.assignment[v]) for v in a.assignment)
    return same and all(
        np.array_equal(t.support.ids, b.tracks[k].support.ids)
        and np.array_equal(t.support.weights, b.tracks[k].support.weights)
        and t.centroid == b.tracks[k].centroid
        for k, t in a.tracks.items()
    )


def test_the_supports_stage_caches_each_view_and_the_tracker_reads_them_back(scene, detections, tmp_path):
    from trackref3d.pipeline.cache import read_supports
    from trackref3d.pipeline.supports import SceneHandle, SupportParams, SupportsReader
    from trackref3d.tracking import track_scene
    from trackref3d.tracking.supports import scene_supports

    chunk = detections[1].detections  # one chunk's views (the tracker gets no others)
    dets = {d.view_id: d for d in chunk}
    masked = [v for v, d in dets.items() if len(d)]
    root = str(tmp_path / "_cache")
    stage = DetectStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1)
    handle = SceneHandle(scene.content_hash(), scene)
    out = stage.supports(chunk, handle, 48)
    assert (out.computed, out.cached) == (len(masked), 0) and len(masked) >= 3
    assert sorted(out.entries) == sorted(masked) and count_entries(root, "supports") == len(masked)
    # The entries hold exactly what the tracker would compute.
    v = masked[0]
    want, got = scene_supports(scene, dets, view_ids=[v], support_size=48)[v], read_supports(out.entries[v], v)
    assert got is not None and len(got) == len(want) and read_supports(out.entries[v], "another view") is None
    assert np.array_equal(got.visible.ids, want.visible.ids) and np.array_equal(got.visible.weights, want.visible.weights)
    for a, b in zip(got.supports, want.supports):
        assert np.array_equal(a.ids, b.ids) and np.array_equal(a.weights, b.weights) and a.weights.dtype == b.weights.dtype
    # A second run (a resubmitted job, another worker) finds every view cached and computes none.
    again = DetectStage("simulated", batch_size=BATCH, cache_root=root, num_cpus=1).supports(chunk, handle, 48)
    assert (again.computed, again.cached, again.entries) == (0, len(masked), out.entries)
    # Other settings are other entries; the worker fetched the scene once for both.
    assert stage.supports([dets[v]], handle, 32).computed == 1 and stage.ready()["scene_reads"] == 1
    # The tracker reading them tracks as the tracker computing them.
    computed = track_scene(scene, dets, tracker="gaussian", support_size=48)
    reader = SupportsReader(scene, dets, out.entries, SupportParams.of(48))
    assert _same_tracks(track_scene(scene, dets, tracker="gaussian", support_size=48, supports=reader), computed)
    assert (reader.read, reader.computed) == (len(masked), 0)
    # A damaged or missing entry: the reader computes that view itself.
    storage.write_bytes(out.entries[masked[0]], b"not an npz")
    os.remove(out.entries[masked[1]])
    reader = SupportsReader(scene, dets, out.entries, SupportParams.of(48))
    assert _same_tracks(track_scene(scene, dets, tracker="gaussian", support_size=48, supports=reader), computed)
    assert (reader.read, reader.computed) == (len(masked) - 2, 2)
    with pytest.raises(ConfigError, match="stage cache"):
        DetectStage("simulated", batch_size=BATCH, num_cpus=1).supports(chunk, handle, 48)
