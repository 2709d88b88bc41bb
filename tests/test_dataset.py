"""The consensus dataset: publishing and reading (local and S3), atomicity, schema errors,
unpublished scenes, reproducibility, and the COCO / Ref-LERF exports read back.

The TrackSet and the Consensus here are built by hand (tracks from the ground truth, a plain
majority vote), so these tests exercise only the dataset module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from cli_runner import run_in_process

from trackref3d import ConfigError, FormatError, StorageError, storage
from trackref3d.consensus.records import Consensus, MaskLabel, TrackConsensus
from trackref3d.dataset import (
    FEW_VIEWS,
    SCHEMA_VERSION,
    NotPublishedError,
    TrackRecord,
    build_dataset,
    certainty_ranks,
    few_views,
    least_certain_first,
    list_scenes,
    read_dataset,
    read_manifest,
    to_coco,
    write_coco,
    write_dataset,
    write_ref_lerf,
)
from trackref3d.dataset.summary import summarize
from trackref3d.perception.precomputed import parse_coco, read_precomputed
from trackref3d.perception.records import ViewDetections
from trackref3d.rle import RLE
from trackref3d.synth import SimulatedDetector, load_synthref
from trackref3d.synth.stats import assign_objects
from trackref3d.tracking.records import UNTRACKED, GaussianSupport, TrackSet

from synth_fixtures import make_tiny_synthref


def _masks(view: ViewDetections) -> tuple[RLE, ...]:
    """The masks of a segmented view (the simulated detector always segments)."""
    assert view.masks is not None
    return view.masks


def oracle_labels(synth, dets: dict[str, ViewDetections]) -> tuple[TrackSet, Consensus]:
    """Tracks = ground-truth objects (false positives untracked), labels by majority vote."""
    assignment = {}
    for vid in synth.view_ids:
        obj, _ = assign_objects(synth, dets[vid])
        a = np.where(obj > 0, obj, UNTRACKED).astype(np.int64)
        seen: set[int] = set()
        for i, o in enumerate(a):  # at most one mask per track per view
            if o in seen:
                a[i] = UNTRACKED
            seen.add(int(o))
        assignment[vid] = a
    fields = {
        o.id: {"support": GaussianSupport(np.arange(3) + 10 * o.id, np.full(3, 0.5)), "centroid": o.centroid, "extent": o.size}
        for o in synth.objects
        if o.id != 4  # one track without geometry, as from a flow tracker
    }
    tracks = TrackSet.from_assignment(synth.view_ids, assignment, "oracle", fields=fields)
    tracks.stats = {"merges": 0, "note": np.int64(3)}
    by_track = {}
    masks = []
    for tid, t in tracks.tracks.items():
        raw = [dets[v].labels[d] for v, d in t.members]
        hist = Counter(raw)
        winner = sorted(hist.items(), key=lambda kv: (-kv[1], kv[0]))[0][0]
        areas = [_masks(dets[v])[d].area() for v, d in t.members]
        by_track[tid] = TrackConsensus(
            tid,
            winner,
            hist[winner] / len(raw),
            dict(hist),
            dict(hist),
            tuple(sorted(set(raw) - {winner}))[:2],
            t.members[int(np.argmax(areas))][0],
            (f"the {winner}", f"the {winner} seen in {len(t)} views"),
            len(t),
            float(sum(dets[v].scores[d] for v, d in t.members)),
        )
    for vid in synth.view_ids:
        for d, tid in enumerate(tracks.assignment[vid]):
            if tid != UNTRACKED:
                label = dets[vid].labels[d]
                masks.append(MaskLabel(vid, d, int(tid), label, label, by_track[int(tid)].canonical_label))
    clusters = {m.raw_label: m.raw_label for m in masks}
    return tracks, Consensus(by_track, clusters, masks, {"tau_sem": 0.85, "sigma": 100.0, "keyframe": "weighted"})


@pytest.fixture(scope="module")
def labelled(tmp_path_factory):
    root = make_tiny_synthref(tmp_path_factory.mktemp("tiny"), views=12)
    synth = load_synthref(str(root), load_gaussians=False)
    det = SimulatedDetector(synth, profile="paper-like", seed=0, false_positives=1.0)
    found = det.detect([synth.scene.load_image(v) for v in synth.view_ids], synth.view_ids)
    dets = {d.view_id: d for d in found}
    dets["0005"] = ViewDetections.empty("0005", dets["0005"].image_size).with_masks(np.zeros((0, 48, 64), bool))
    tracks, consensus = oracle_labels(synth, dets)
    backends = {"detector": "simulated?profile=paper-like", "tracker": "oracle", "versions": {"trackref3d": "x"}}
    ds = build_dataset(synth.scene, dets, tracks, consensus, name="v1", backends=backends, timings={"detect": 0.5})
    return synth, dets, tracks, consensus, ds


def test_round_trip_local(tmp_path, labelled):
    synth, dets, tracks, consensus, ds = labelled
    assert any(not m.tracked for m in ds.masks) and any(t.centroid is None for t in ds.tracks)
    uri = write_dataset(ds, str(tmp_path / "out"))
    assert uri == str(tmp_path / "out" / "v1" / synth.scene.scene_id)
    assert sorted(p.name for p in (tmp_path / "out" / "v1" / synth.scene.scene_id).iterdir()) == [
        "_SUCCESS",
        "manifest.json",
        "masks.parquet",
        "tracks.parquet",
        "views.parquet",
    ]
    assert [p.name for p in (tmp_path / "out" / "v1").iterdir()] == [synth.scene.scene_id]  # no staging left
    back = read_dataset(uri)
    assert back == ds and back.timings == {"detect": 0.5}
    m = read_manifest(uri)
    assert m["schema_version"] == SCHEMA_VERSION and m["scene"]["content_hash"] == synth.scene.content_hash()
    assert m["consensus"]["tau_sem"] == 0.85 and m["tracking"]["stats"]["note"] == 3
    n = sum(len(d) for d in dets.values())
    assert m["counts"]["detections"] == n == len(back.masks) and m["counts"]["tracks"] == len(tracks) == len(back.tracks)
    assert m["counts"]["untracked_masks"] == sum(int((a == UNTRACKED).sum()) for a in tracks.assignment.values()) > 0
    assert (
        json.loads((tmp_path / "out" / "v1" / synth.scene.scene_id / "_SUCCESS").read_text())["content_hash"] == m["content_hash"]
    )
    # Masks, labels and geometry survive exactly.
    for rec in back.masks:
        d = dets[rec.view_id]
        assert rec.rle == d.masks[rec.mask_id] and rec.raw_label == d.labels[rec.mask_id]
        assert np.array_equal(np.float32(rec.bbox), d.boxes[rec.mask_id]) and rec.score == float(d.scores[rec.mask_id])
        if rec.tracked:
            assert rec.canonical_label == consensus.tracks[rec.track_id].canonical_label
    v = back.view("0003")
    assert np.allclose(np.asarray(v.K), synth.scene.view("0003").camera.K)
    assert np.array_equal(np.asarray(v.world_to_camera), synth.scene.view("0003").camera.world_to_camera)
    t = back.track(1)
    assert t.support_size == 3 and t.centroid == tuple(synth.object(1).centroid) and len(back.masks_of(1)) == t.n_views
    # Other tools read the files directly.
    table = pq.read_table(tmp_path / "out" / "v1" / synth.scene.scene_id / "tracks.parquet")
    assert table.num_rows == len(ds.tracks) and table.column("agreement").to_pylist() == [t.agreement for t in ds.tracks]


def test_same_inputs_write_the_same_parquet(tmp_path, labelled):
    *_, ds = labelled
    a = write_dataset(ds, str(tmp_path / "a"))
    ds.timings = {"detect": 9.0}
    try:
        b = write_dataset(ds, str(tmp_path / "b"))
    finally:
        ds.timings = {"detect": 0.5}
    for name in ("views.parquet", "masks.parquet", "tracks.parquet"):
        assert storage.read_bytes(storage.join(a, name)) == storage.read_bytes(storage.join(b, name))
    ma, mb = read_manifest(a), read_manifest(b)
    assert ma["content_hash"] == mb["content_hash"] and ma["timings"] != mb["timings"]


def test_overwrite_and_listing(tmp_path, labelled):
    *_, ds = labelled
    root = str(tmp_path / "out")
    uri = write_dataset(ds, root)
    with pytest.raises(StorageError, match="already published"):
        write_dataset(ds, root)
    assert write_dataset(ds, root, overwrite=True) == uri and read_dataset(uri) == ds
    assert list_scenes(storage.join(root, "v1")) == [ds.scene_id]
    with pytest.raises(ConfigError, match="not a usable name"):
        write_dataset(type(ds)(**{**ds.__dict__, "name": "../up"}), root)


def test_failed_write_publishes_nothing(tmp_path, labelled, monkeypatch):
    *_, ds = labelled
    root = str(tmp_path / "out")
    real = storage.write_bytes

    def failing(uri, data):
        if uri.endswith("tracks.parquet"):
            raise OSError("disk full")
        return real(uri, data)

    monkeypatch.setattr(storage, "write_bytes", failing)
    with pytest.raises(OSError, match="disk full"):
        write_dataset(ds, root)
    assert list_scenes(storage.join(root, "v1")) == [] and list((tmp_path / "out" / "v1").iterdir()) == []
    monkeypatch.setattr(storage, "write_bytes", real)
    uri = write_dataset(ds, root)
    before = {p.name: p.read_bytes() for p in (tmp_path / "out" / "v1" / ds.scene_id).iterdir()}
    monkeypatch.setattr(storage, "write_bytes", failing)
    with pytest.raises(OSError):
        write_dataset(ds, root, overwrite=True)  # a failed replacement leaves the published one as it was
    monkeypatch.setattr(storage, "write_bytes", real)
    assert {p.name: p.read_bytes() for p in (tmp_path / "out" / "v1" / ds.scene_id).iterdir()} == before
    assert read_dataset(uri) == ds


def test_unpublished_scene_is_ignored_and_refused(tmp_path, labelled):
    *_, ds = labelled
    root = str(tmp_path / "out")
    uri = write_dataset(ds, root)
    (tmp_path / "out" / "v1" / ds.scene_id / "_SUCCESS").unlink()
    assert list_scenes(storage.join(root, "v1")) == []
    with pytest.raises(NotPublishedError, match="not a published dataset.*no _SUCCESS"):
        read_dataset(uri)
    with pytest.raises(StorageError, match="does not exist"):
        read_dataset(str(tmp_path / "nothing"))


def _rewrite(uri: str, name: str, table: pa.Table) -> None:
    """Replace one file and fix the manifest's checksum, as a careless tool would."""
    sink = io.BytesIO()
    pq.write_table(table, sink)
    storage.write_bytes(storage.join(uri, name), sink.getvalue())
    m = storage.read_json(storage.join(uri, "manifest.json"))
    m["files"][name]["sha256"] = hashlib.sha256(sink.getvalue()).hexdigest()
    storage.write_json(storage.join(uri, "manifest.json"), m)


def test_schema_errors_name_the_file(tmp_path, labelled):
    *_, ds = labelled
    uri = write_dataset(ds, str(tmp_path / "out"))
    masks = pq.read_table(storage.join(uri, "masks.parquet"))
    manifest_uri = storage.join(uri, "manifest.json")
    original = storage.read_json(manifest_uri)

    m = json.loads(json.dumps(original))
    m["schema_version"] = SCHEMA_VERSION + 1
    storage.write_json(manifest_uri, m)
    with pytest.raises(FormatError, match=r"manifest\.json: schema version 2 \(newer"):
        read_dataset(uri)
    storage.write_json(manifest_uri, {**original, "format": "something-else"})
    with pytest.raises(FormatError, match=r"manifest\.json: not a consensus dataset"):
        read_dataset(uri)
    storage.write_json(manifest_uri, original)

    storage.write_bytes(storage.join(uri, "views.parquet"), b"PAR1 truncated")
    with pytest.raises(FormatError, match=r"views\.parquet: content does not match the manifest's sha256"):
        read_dataset(uri)
    write_dataset(ds, str(tmp_path / "out"), overwrite=True)

    _rewrite(uri, "masks.parquet", masks.drop_columns(["canonical_label", "rle"]))
    with pytest.raises(FormatError, match=r"masks\.parquet: missing column\(s\) canonical_label, rle"):
        read_dataset(uri)
    _rewrite(uri, "masks.parquet", masks.set_column(6, "score", pa.array([str(v) for v in masks.column("score").to_pylist()])))
    with pytest.raises(FormatError, match=r"masks\.parquet: column 'score' has type string, expected float"):
        read_dataset(uri)
    views = masks.column("view_id").to_pylist()
    _rewrite(uri, "masks.parquet", masks.set_column(0, "view_id", pa.array(["9999"] + views[1:])))
    with pytest.raises(FormatError, match=r"masks\.parquet: row 0: view '9999' is not in views\.parquet"):
        read_dataset(uri)
    rles = masks.column("rle").to_pylist()
    _rewrite(uri, "masks.parquet", masks.set_column(9, "rle", pa.array(["3"] + rles[1:])))
    with pytest.raises(FormatError, match=r"masks\.parquet: row 0: RLE counts sum to 3"):
        read_dataset(uri)


def test_build_rejects_records_that_disagree(labelled):
    synth, dets, tracks, consensus, _ = labelled
    partial = Consensus({k: v for k, v in consensus.tracks.items() if k != 2}, consensus.clusters, consensus.masks)
    with pytest.raises(ValueError, match=r"only in the TrackSet \[2\]"):
        build_dataset(synth.scene, dets, tracks, partial)
    mislabelled = Consensus(consensus.tracks, consensus.clusters, [m for m in consensus.masks if m.track_id != 3])
    with pytest.raises(ValueError, match="in track 3 but the consensus has no label"):
        build_dataset(synth.scene, dets, tracks, mislabelled)


@pytest.mark.parametrize("compressed", [True, False])
def test_coco_export_reads_back_with_precomputed(tmp_path, labelled, compressed):
    synth, dets, tracks, consensus, ds = labelled
    doc = to_coco(ds, compressed=compressed)
    assert [c["name"] for c in doc["categories"]] == sorted({t.canonical_label for t in consensus.tracks.values()})
    seg = doc["annotations"][0]["segmentation"]
    assert isinstance(seg["counts"], str if compressed else list) and seg["size"] == [48, 64]
    uri = write_coco(ds, str(tmp_path / "coco.json"))
    back = read_precomputed(uri)
    assert sorted(back) == sorted(synth.view_ids)
    for vid in synth.view_ids:
        tracked = [i for i, t in enumerate(tracks.assignment[vid]) if t != UNTRACKED]
        got = back[vid]
        assert len(got) == len(tracked)
        assert got.labels == tuple(consensus.tracks[int(tracks.assignment[vid][i])].canonical_label for i in tracked)
        assert np.array_equal(got.boxes, dets[vid].boxes[tracked]) and np.array_equal(got.scores, dets[vid].scores[tracked])
        if tracked:
            assert got.masks == tuple(dets[vid].masks[i] for i in tracked)
    names = {c["id"]: c["name"] for c in doc["categories"]}
    for ann in doc["annotations"]:
        assert names[ann["category_id"]] == consensus.tracks[ann["track_id"]].canonical_label
    assert {t["track_id"] for t in doc["tracks"]} == set(consensus.tracks)
    assert parse_coco(json.loads(json.dumps(doc)), "mem")  # plain JSON, nothing numpy left


def test_ref_lerf_export_reads_back(tmp_path, labelled):
    synth, dets, tracks, consensus, ds = labelled
    out = write_ref_lerf(ds, str(tmp_path / "ref"))
    assert storage.is_published(out)
    files = sorted(p.name for p in (tmp_path / "ref" / "json").iterdir())
    assert files == [f"frame_{k:05d}.json" for k in range(1, len(synth.view_ids) + 1)]
    n_objects = 0
    for k, vid in enumerate(synth.view_ids, start=1):
        doc = json.loads((tmp_path / "ref" / "json" / f"frame_{k:05d}.json").read_text())
        assert doc["info"]["name"] == vid and (doc["info"]["width"], doc["info"]["height"]) == (64, 48)
        for obj in doc["objects"]:
            tc = consensus.tracks[obj["track_id"]]
            assert obj["category"] == tc.canonical_label and obj["sentence"] == list(tc.descriptions)
            det = [d for v, d in tracks.tracks[obj["track_id"]].members if v == vid][0]
            mask = storage.read_image(str(tmp_path / "ref" / obj["segmentation"])) > 0
            assert np.array_equal(mask, dets[vid].masks[det].decode())
            n_objects += 1
    assert n_objects == sum(1 for m in ds.masks if m.tracked)
    assert json.loads((tmp_path / "ref" / "json" / "frame_00006.json").read_text())["objects"] == []  # the empty view


@pytest.mark.s3
def test_round_trip_s3(s3_bucket, labelled):
    *_, ds = labelled
    uri = write_dataset(ds, f"{s3_bucket}/datasets")
    assert uri == f"{s3_bucket}/datasets/v1/{ds.scene_id}"
    assert read_dataset(uri) == ds and list_scenes(f"{s3_bucket}/datasets/v1") == [ds.scene_id]
    assert not [n for n in storage.list_dir(f"{s3_bucket}/datasets/v1") if n.startswith(".")]
    storage.remove(storage.join(uri, "_SUCCESS"))
    with pytest.raises(NotPublishedError, match=f"{uri}: is not a published dataset"):
        read_dataset(uri)
    write_dataset(ds, f"{s3_bucket}/datasets", overwrite=True)
    coco = write_coco(ds, f"{s3_bucket}/exports/coco.json")
    assert sum(len(v) for v in read_precomputed(coco).values()) == sum(1 for m in ds.masks if m.tracked)
    write_ref_lerf(ds, f"{s3_bucket}/exports/ref")
    assert storage.is_published(f"{s3_bucket}/exports/ref")


def test_dataset_show_lists_the_scenes_of_a_dataset(tmp_path, labelled):
    *_, ds = labelled
    for scene_id in ("kitchen", "ramen"):
        write_dataset(dataclasses.replace(ds, scene_id=scene_id), str(tmp_path / "out"))
    (tmp_path / "out" / "v1" / "ramen" / "_SUCCESS").unlink()  # unpublished: not listed
    write_dataset(dataclasses.replace(ds, scene_id="teatime"), str(tmp_path / "out"))
    r = run_in_process("dataset", "show", str(tmp_path / "out" / "v1"), "--json")
    assert r.returncode == 0, r.stderr
    listed = json.loads(r.stdout)["scenes"]
    assert [s["scene"] for s in listed] == ["kitchen", "teatime"]
    assert all(s["counts"]["tracks"] == len(ds.tracks) for s in listed)
    r = run_in_process("dataset", "show", str(tmp_path / "out" / "v1"))
    assert r.returncode == 0 and "2 scenes" in r.stdout and "kitchen" in r.stdout and "ramen" not in r.stdout


def _export(*args: str) -> tuple[int, str, str]:
    """``trackref3d dataset export ...`` in this process, as the command line's entry point runs it."""
    r = run_in_process("dataset", "export", *args)
    return r.returncode, r.stdout, r.stderr


def test_dataset_export_command_publishes_both_formats(tmp_path, labelled):
    from export_readers import check_coco, check_ref_lerf

    *_, ds = labelled
    scene = write_dataset(ds, str(tmp_path / "datasets"))
    coco = tmp_path / "exports" / "scene.json"
    cli = Path(sys.executable).with_name("trackref3d")
    r = subprocess.run(
        [str(cli), "dataset", "export", scene, "--format", "coco", "--out", str(coco)], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    counts = check_coco(coco, ds)
    assert (
        f"to {coco}: {counts['images']} images, {counts['annotations']} annotations, {counts['categories']} categories"
        in r.stdout
    )
    assert not [p for p in coco.parent.iterdir() if p.name != coco.name]  # no temporary file left beside it

    ref, summary = tmp_path / "exports" / "ref", tmp_path / "exports" / "summary.json"
    # A dataset folder with one scene names that scene.
    code, out, err = _export(
        str(tmp_path / "datasets" / "v1"), "--format", "ref-lerf", "--out", str(ref), "--summary", str(summary)
    )
    assert code == 0, err
    counts = check_ref_lerf(ref, ds)
    assert f"{counts['frames']} frames, {counts['objects']} object masks, {counts['categories']} categories" in out
    assert json.loads(summary.read_text()) == {
        "kind": "export",
        "format": "ref-lerf",
        "uri": str(ref),
        "dataset_uri": scene,
        "scene_id": ds.scene_id,
        "counts": counts,
    }
    assert list_scenes(str(tmp_path / "datasets" / "v1")) == [ds.scene_id]
    # An export kept inside the dataset folder is not taken for a scene of it.
    assert _export(scene, "--format", "ref-lerf", "--out", str(tmp_path / "datasets" / "v1" / "ref"))[0] == 0
    assert list_scenes(str(tmp_path / "datasets" / "v1")) == [ds.scene_id]

    # Taken outputs need --overwrite; then the export is replaced as a whole.
    before = coco.read_bytes()
    code, _, err = _export(scene, "--format", "coco", "--out", str(coco))
    assert code == 2 and f"error: {coco}: already exists (pass --overwrite" in err and coco.read_bytes() == before
    code, _, err = _export(scene, "--format", "ref-lerf", "--out", str(ref))
    assert code == 2 and "already exists" in err
    stale = ref / "gt_mask" / "frame_99999"
    stale.mkdir()
    assert _export(scene, "--format", "ref-lerf", "--out", str(ref), "--overwrite")[0] == 0
    assert not stale.exists() and check_ref_lerf(ref, ds) == counts
    assert _export(scene, "--format", "coco", "--out", str(coco), "--overwrite")[0] == 0


def test_dataset_export_command_refuses_with_one_line(tmp_path, labelled):
    *_, ds = labelled
    scene = write_dataset(ds, str(tmp_path / "datasets"))
    two = write_dataset(dataclasses.replace(ds, scene_id="other"), str(tmp_path / "datasets"))
    mine = tmp_path / "my-folder"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    unpublished = tmp_path / "unpublished"
    write_dataset(ds, str(unpublished))
    (unpublished / "v1" / ds.scene_id / "_SUCCESS").unlink()
    out = str(tmp_path / "x.json")
    cases = [
        ((scene, "--format", "voc", "--out", out), "--format: unknown export format 'voc' (known: coco, ref-lerf)"),
        ((str(tmp_path / "nowhere"), "--format", "coco", "--out", out), f"{tmp_path / 'nowhere'}: does not exist"),
        ((str(unpublished / "v1" / ds.scene_id), "--format", "coco", "--out", out), "is not a published dataset"),
        (
            (str(tmp_path / "datasets" / "v1"), "--format", "coco", "--out", out),
            f"holds 2 scenes ({', '.join(sorted([ds.scene_id, 'other']))})",
        ),
        ((scene, "--format", "coco", "--out", str(mine)), "is a folder; the output of a COCO export is the JSON file"),
        ((scene, "--format", "ref-lerf", "--out", str(mine), "--overwrite"), "holds notes.txt: not an earlier Ref-LERF export"),
        (
            (scene, "--format", "ref-lerf", "--out", str(mine / "notes.txt")),
            "is a file; the output of a Ref-LERF export is a folder",
        ),
    ]
    for args, words in cases:
        code, _, err = _export(*args)
        assert code == 2 and words in err and err.startswith("error:") and err.count("\n") == 1, (args, err)
    assert (mine / "notes.txt").read_text() == "keep me" and sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert not (tmp_path / "x.json").exists() and storage.is_published(two)


def test_view_count_column_is_written_and_read_back(tmp_path, labelled):
    _, _, tracks, _, ds = labelled
    uri = write_dataset(ds, str(tmp_path / "out"))
    table = pq.read_table(storage.join(uri, "tracks.parquet"))
    masks = pq.read_table(storage.join(uri, "masks.parquet")).to_pylist()
    seen: dict[int, set[str]] = {}
    for m in masks:
        if m["track_id"] >= 0:
            seen.setdefault(m["track_id"], set()).add(m["view_id"])
    stored = dict(zip(table.column("track_id").to_pylist(), table.column("n_views").to_pylist(), strict=True))
    assert stored == {tid: len(views) for tid, views in seen.items()} == {tid: len(t) for tid, t in tracks.tracks.items()}
    assert {t.track_id: t.n_views for t in read_dataset(uri).tracks} == stored
    # The column is required: a dataset without it is refused by name.
    _rewrite(uri, "tracks.parquet", table.drop_columns(["n_views"]))
    with pytest.raises(FormatError, match=r"tracks\.parquet: missing column\(s\) n_views"):
        read_dataset(uri)


def test_least_certain_first_puts_few_view_tracks_first(labelled):
    *_, ds = labelled

    def track(tid: int, n_views: int, agreement: float) -> TrackRecord:
        return TrackRecord(tid, f"t{tid}", agreement, {f"t{tid}": n_views}, ds.views[0].view_id, (), (), n_views)

    made = [track(1, 10, 0.5), track(2, 1, 1.0), track(3, 2, 1.0), track(4, 3, 1.0), track(5, 40, 0.9), track(6, 1, 0.5)]
    order = [t.track_id for t in least_certain_first(made)]
    # one view (lower agreement first), two views, then the rest by ascending agreement
    assert order == [6, 2, 3, 1, 5, 4]
    assert certainty_ranks(made) == {tid: i for i, tid in enumerate(order)}
    assert [t.track_id for t in made if few_views(t)] == [2, 3, 6] and FEW_VIEWS == 3
    s = summarize(dataclasses.replace(ds, tracks=tuple(made)), {}, "mem://x")
    assert [r["track_id"] for r in s["tracks"]] == order
    assert [r["few_views"] for r in s["tracks"]] == [True, True, True, False, False, False]
    assert [r["n_views"] for r in s["tracks"]] == [1, 1, 2, 10, 40, 3]
    assert s["few_view_tracks"] == 3 and s["few_views_below"] == FEW_VIEWS
