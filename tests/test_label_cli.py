"""``trackref3d label`` and ``trackref3d dataset show`` as a user runs them (subprocesses), end to end
on a small generated SynthRef scene with simulated perception and the geometry describer."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from wordnet_db import require_wordnet

from trackref3d import storage
from trackref3d.dataset import FEW_VIEWS, least_certain_first, read_dataset, read_manifest
from trackref3d.perception import to_table
from trackref3d.perception.records import ViewDetections
from trackref3d.synth import SimulatedDetector, load_synthref
from trackref3d.synth.generate import SceneParams, make_scene
from trackref3d.synth.stats import assign_objects

CLI = Path(sys.executable).with_name("trackref3d")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(CLI), *args], capture_output=True, text=True, timeout=300, env=ENV)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> str:
    out = str(tmp_path_factory.mktemp("synth") / "s0")
    make_scene(out, SceneParams(seed=0, objects=4, views=16, width=96, height=72))
    return out


@pytest.fixture(scope="module")
def labelled(scene, tmp_path_factory) -> tuple[str, subprocess.CompletedProcess]:
    require_wordnet()  # the lexicon is on by default
    root = str(tmp_path_factory.mktemp("datasets"))
    r = run(
        "label",
        "--scene",
        scene,
        "--out",
        root,
        "--dataset",
        "t6",
        "--detector",
        "simulated?profile=paper-like&seed=1",
        "--in-process",
    )
    return root, r


def accuracy(synth, ds, which: str) -> float:
    """Share of tracked masks whose ``which`` label is their object's category."""
    ok = n = 0
    for vid in synth.view_ids:
        rows = [m for m in ds.masks_in(vid) if m.tracked]
        if not rows:
            continue
        boxes = np.array([m.bbox for m in rows], np.float32)
        scores = np.array([m.score for m in rows], np.float32)
        det = ViewDetections(vid, (72, 96), boxes, tuple(m.raw_label for m in rows), scores)
        obj, _ = assign_objects(synth, det.with_masks([m.rle for m in rows]))
        for m, o in zip(rows, obj):
            if o > 0:
                n += 1
                ok += getattr(m, which) == synth.object(int(o)).category
    return ok / n


def test_label_end_to_end(scene, labelled):
    root, r = labelled
    assert r.returncode == 0, r.stderr
    assert "labeled 16 views" in r.stderr and "tracks" in r.stderr and "\x1b[" not in r.stderr
    uri = storage.join(root, "t6", "s0")
    assert uri in r.stderr
    ds = read_dataset(uri)
    synth = load_synthref(scene)
    m = read_manifest(uri)
    assert m["scene"]["content_hash"] == synth.scene.content_hash()
    assert m["backends"]["detector"] == f"simulated:{synth.uri}?profile=paper-like&seed=1"
    assert m["backends"]["tracker"] == "gaussian" and m["backends"]["describer"] == "geometry"
    assert m["consensus"] and set(m["timings"]) >= {"detect", "track", "consensus", "total"}
    assert [v.view_id for v in ds.views] == synth.view_ids and ds.tracks
    # The consensus repairs labels: canonical labels beat the raw per-view ones.
    raw, final = accuracy(synth, ds, "raw_label"), accuracy(synth, ds, "canonical_label")
    assert final > raw and final >= 0.8, (raw, final)
    for t in ds.tracks:
        views = [x.view_id for x in ds.masks_of(t.track_id)]
        assert len(views) == t.n_views == len(set(views)) and t.keyframe_view in views
        assert t.descriptions and t.centroid is not None and t.support_size
        assert sum(t.label_histogram.values()) == t.n_views
    # The lexicon is on by default: every confirmed track of a tabletop category has its WordNet sense,
    # whose words are training texts and whose heads name it in some descriptions.
    assert m["consensus"]["lexicon"] == {"source": "wordnet-3.0", "aliases": "cosine", "hypernym_levels": 3, "split": "all"}
    sensed = [t for t in ds.tracks if t.n_views >= 2]
    assert sensed and all(t.sense is not None and t.sense.label == t.canonical_label for t in sensed)
    assert any(t.sense.hypernyms for t in sensed) and all(t.sense.plurals for t in sensed)
    assert any(h in d for t in sensed for h in t.sense.heads for d in t.descriptions)


def test_no_paraphrase_is_a_training_text(scene, labelled):
    """The held-out paraphrases are never read by the lexicon, the describer or training."""
    from trackref3d.field.texts import training_texts

    root, r = labelled
    assert r.returncode == 0, r.stderr
    ds = read_dataset(storage.join(root, "t6", "s0"))
    texts = {" ".join(t.lower().split()) for t in training_texts(ds, [v.view_id for v in ds.views]).texts}
    paraphrases = {" ".join(p.lower().split()) for o in load_synthref(scene).objects for p in o.paraphrases}
    assert paraphrases and len(texts) > 50
    assert not texts & paraphrases, sorted(texts & paraphrases)


def test_lexicon_none_is_the_dataset_without_a_lexicon(scene, labelled, tmp_path):
    """``--lexicon none`` writes byte for byte what the consensus without a lexicon gives (nothing new is
    computed or written); the lexicon only adds to it."""
    import dataclasses

    from trackref3d.consensus import run_consensus
    from trackref3d.dataset import write_dataset
    from trackref3d.perception.registry import load_text_encoder
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    root, r = labelled
    assert r.returncode == 0, r.stderr
    s = load_scene(scene)
    result = label_scene(s, detector="simulated?profile=paper-like&seed=1", lexicon="none")  # what `label --lexicon none` runs
    write_dataset(result.to_dataset("none"), str(tmp_path))
    plain = run_consensus(result.tracks, result.detections, encoder=load_text_encoder("minilm"), images=s.load_image)
    write_dataset(dataclasses.replace(result, consensus=plain).to_dataset("plain"), str(tmp_path))
    a, b, lexical = (Path(tmp_path) / "none" / "s0", Path(tmp_path) / "plain" / "s0", Path(root) / "t6" / "s0")
    for name in ("views.parquet", "masks.parquet", "tracks.parquet"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    ma, mb = read_manifest(str(a)), read_manifest(str(b))
    assert "lexicon" not in ma["consensus"] and ma["content_hash"] == mb["content_hash"]
    for key in ("consensus", "backends", "counts", "files", "scene", "schema_version"):
        assert ma[key] == mb[key], key
    import pyarrow.parquet as pq

    assert "sense" not in pq.read_schema(a / "tracks.parquet").names
    assert "sense" in pq.read_schema(lexical / "tracks.parquet").names
    assert (a / "masks.parquet").read_bytes() == (lexical / "masks.parquet").read_bytes()  # perception and tracking alike
    off, on = read_dataset(str(a)), read_dataset(str(lexical))
    for t0, t1 in zip(off.tracks, on.tracks):
        assert t0.canonical_label == t1.canonical_label and t0.sense is None
        assert set(t0.descriptions) <= set(t1.descriptions)


def test_dataset_show(labelled):
    root, r = labelled
    assert r.returncode == 0, r.stderr
    uri = storage.join(root, "t6", "s0")
    shown = run("dataset", "show", uri)
    assert shown.returncode == 0, shown.stderr
    ds = read_dataset(uri)
    assert "least certain first" in shown.stdout and "simulated:" in shown.stdout and "gaussian" in shown.stdout
    for t in ds.tracks:
        assert t.canonical_label in shown.stdout
    js = run("dataset", "show", storage.join(root, "t6"), "--json")  # a dataset folder with one scene
    assert js.returncode == 0, js.stderr
    s = json.loads(js.stdout)
    assert [t["track_id"] for t in s["tracks"]] == [t.track_id for t in least_certain_first(ds.tracks)]
    assert [t["n_views"] for t in s["tracks"]] == [t.n_views for t in least_certain_first(ds.tracks)]
    assert s["few_view_tracks"] == sum(t["few_views"] for t in s["tracks"]) == sum(t.n_views < FEW_VIEWS for t in ds.tracks)
    assert "tracks seen in fewer than" in shown.stdout
    assert s["counts"]["tracks"] == len(ds.tracks) and s["backends"]["tracker"] == "gaussian"
    senses = {t.track_id: t.sense for t in ds.tracks if t.sense is not None}
    shown_senses = {r["track_id"]: r["sense"] for r in s["tracks"] if r["sense"]}
    assert senses and shown_senses == {k: json.loads(json.dumps(v.to_dict())) for k, v in senses.items()}
    assert "sense" in shown.stdout  # the table's column (its cells are cut to an 80-column terminal)
    # Labelling again into a published scene is refused before any work.
    again = run("label", "--scene", s["scene"]["uri"], "--out", root, "--dataset", "t6", "--detector", "simulated")
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--overwrite" in again.stderr


@pytest.fixture(scope="module")
def detections(scene) -> dict[str, ViewDetections]:
    synth = load_synthref(scene, load_gaussians=False)
    det = SimulatedDetector(synth, profile="paper-like", seed=1)
    return {d.view_id: d for d in det.detect([synth.scene.load_image(v) for v in synth.view_ids], synth.view_ids)}


def test_no_detections_at_all_is_an_error(scene, detections, tmp_path):
    empty = tmp_path / "empty.parquet"
    storage.write_parquet(str(empty), to_table(ViewDetections.empty(v, d.image_size) for v, d in detections.items()))
    r = run(
        "label",
        "--scene",
        scene,
        "--out",
        str(tmp_path / "out"),
        "--detector",
        f"precomputed:{empty}",
        "--tracker",
        "flow",
        "--in-process",
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "found no objects in any of the 16 views" in r.stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").rglob("_SUCCESS"))


class WithoutView:
    """A detector that passes on another's detections except in one view, where it finds nothing."""

    def __init__(self, inner, view_id: str):
        self.inner, self.view_id, self.where = inner, view_id, f"{inner.where} without view {view_id}"

    def detect(self, images, view_ids):
        found = self.inner.detect(images, view_ids)
        return [d if d.view_id != self.view_id else ViewDetections.empty(d.view_id, d.image_size).with_masks([]) for d in found]


def test_a_view_without_detections_is_labelled(scene, tmp_path):
    from trackref3d.dataset import write_dataset
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    s = load_scene(scene)
    det = WithoutView(SimulatedDetector(scene, profile="paper-like", seed=1), "0003")
    calls = []
    result = label_scene(s, detector=det, tracker="flow", batch_size=5, progress=lambda *a: calls.append(a))
    assert [c for c in calls if c[0] == "detect"] == [("detect", n, 16) for n in (0, 5, 10, 15, 16)]
    assert [c[0] for c in calls] == ["detect"] * 5 + ["track"] * 2 + ["consensus"] * 2
    assert set(result.timings) == {"load", "detect", "track", "consensus", "total"}
    assert result.backends["detector"] == det.where and result.backends["tracker"] == "flow"
    ds = read_dataset(write_dataset(result.to_dataset("api"), str(tmp_path)))
    assert "0003" in [v.view_id for v in ds.views] and ds.masks_in("0003") == []
    assert len(ds.masks) == sum(len(d) for d in result.detections.values()) and ds.tracking["tracker"] == "flow"
    assert all(t.centroid is None for t in ds.tracks)  # no geometry without the gaussian tracker
    assert [t.descriptions for t in ds.tracks] == [tuple(result.consensus.tracks[t.track_id].descriptions) for t in ds.tracks]


def test_label_at_a_working_resolution(scene, tmp_path, capsys):
    root = str(tmp_path / "out")
    code, stderr = main_exit(
        capsys,
        "label",
        "--scene",
        scene,
        "--out",
        root,
        "--dataset",
        "w",
        "--detector",
        "simulated?profile=paper-like&seed=1",
        "--support-size",
        "48",
        "--in-process",
    )
    assert code in (0, None), stderr
    m = read_manifest(storage.join(root, "w", "s0"))
    assert m["backends"]["tracker"] == "gaussian" and m["backends"]["tracker_options"] == {"support_size": 48}
    code, stderr = main_exit(
        capsys, "label", "--scene", scene, "--out", root, "--detector", "simulated", "--support-size", "8", "--in-process"
    )
    assert code == 2 and "--support-size" in stderr


def main_exit(capsys, *args: str) -> tuple[int, str]:
    """Run the real command in this process (the subprocesses above cover the installed entry point)."""
    from trackref3d.cli import main

    with pytest.raises(SystemExit) as exc:
        main(list(args))
    code = exc.value.code
    assert isinstance(code, int), f"exit code {code!r}"
    return code, capsys.readouterr().err


def test_bad_input_is_one_line(scene, tmp_path, capsys):
    out = str(tmp_path / "out")
    r = run("label", "--scene", str(tmp_path / "missing"), "--out", out, "--detector", "simulated")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "does not exist" in r.stderr and "Traceback" not in r.stderr
    cases = [
        (["--detector", "simulated", "--tracker", "bogus"], "unknown tracker 'bogus'"),
        (["--detector", "simulated", "--lexicon", "verbnet"], "verbnet"),
        (["--detector", "yolo:/x"], "unknown detector 'yolo'"),
        (["--detector", "simulated", "--dataset", "../up"], "not a usable name"),
        (["--detector", "simulated?profile=nope"], "nope"),
    ]
    for extra, message in cases:
        code, stderr = main_exit(capsys, "label", "--scene", scene, "--out", out, "--in-process", *extra)
        assert code == 2 and stderr.count("\n") == 1 and message in stderr, (extra, stderr)
    assert not (tmp_path / "out").exists()
    (tmp_path / "half" / "d" / "s").mkdir(parents=True)
    (tmp_path / "half" / "d" / "s" / "manifest.json").write_text("{}")
    code, stderr = main_exit(capsys, "dataset", "show", str(tmp_path / "half" / "d" / "s"))
    assert code == 2 and "not a published dataset" in stderr and stderr.count("\n") == 1
    code, stderr = main_exit(capsys, "dataset", "show", str(tmp_path / "half"))
    assert code == 2 and "holds no published scene" in stderr


def test_missing_wordnet_is_one_line_naming_the_fix(scene, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("TRACKREF3D_WORDNET", str(tmp_path / "no-wordnet"))
    out = str(tmp_path / "out")
    code, stderr = main_exit(capsys, "label", "--scene", scene, "--out", out, "--detector", "simulated", "--in-process")
    assert code == 2 and stderr.count("\n") == 1, stderr
    assert "no-wordnet" in stderr and "wordnet-base" in stderr and "--lexicon none" in stderr
    assert not (tmp_path / "out").exists()
