"""The Ray pipeline on a real Ray head (``ray start --head`` on 127.0.0.1, the ``ray_head`` fixture):
label jobs submitted through ``JobSubmissionClient``, S3 through ``moto_server``, a driver killed
halfway and resumed from the cache (with a perception actor and the finishing task killed in the
resumed job), a bulk job with broken scenes, bulk training, and ``trackref3d label`` on its own
local Ray."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from trackref3d import storage
from trackref3d.dataset import read_dataset, read_manifest
from trackref3d.pipeline.cache import cache_root, count_entries
from trackref3d.synth.generate import SceneParams, make_scene

ROOT = Path(__file__).resolve().parents[1]
LABEL_JOB = str(ROOT / "jobs" / "label_scenes.py")
TRAIN_JOB = str(ROOT / "jobs" / "train_fields.py")
CLI = [sys.executable, "-m", "trackref3d.cli"]
ENV = {
    **os.environ,
    "OMP_NUM_THREADS": "1",
    "HF_HUB_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
}
#: Emulated model time per view (simulated backends), so that a job runs long enough to be hurt.
SLOW = "latency=0.25"
N_VIEWS = 16


def clean_dataset(scene: str, detector: str, segmenter: str, name: str = "default"):
    """The dataset the in-process labeller (no Ray) makes: what every Ray run must equal."""
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    return label_scene(load_scene(scene), detector=detector, segmenter=segmenter, batch_size=4).to_dataset(name)


def submit(ray_head, *args: str, script: str = LABEL_JOB) -> str:
    return ray_head.client.submit_job(
        entrypoint=" ".join([sys.executable, script, *[f"'{a}'" for a in args]]),
        runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}},
    )


def job_summary(root: str, dataset: str = "default") -> dict:
    jobs = storage.join(root, dataset, "_jobs")
    newest = sorted(storage.list_dir(jobs))[-1]
    return storage.read_json(storage.join(jobs, newest))


@pytest.fixture(scope="module")
def slow_scene(tmp_path_factory) -> dict:
    """A 16-view SynthRef scene and the clean in-process dataset for the slow simulated specs."""
    scene = str(tmp_path_factory.mktemp("ray-scenes") / "slow")
    make_scene(scene, SceneParams.profile("tiny", seed=3, objects=4, views=N_VIEWS, width=64, height=48))
    det, seg = f"simulated:{scene}?{SLOW}", f"simulated:{scene}?{SLOW}"
    return {"scene": scene, "detector": det, "segmenter": seg, "clean": clean_dataset(scene, det, seg)}


@pytest.mark.s3
def test_label_job_submitted_to_a_ray_head_with_s3_storage(ray_head, s3_bucket, tmp_path):
    scenes = f"{s3_bucket}/scenes"
    make_scene(f"{scenes}/s0", SceneParams.profile("tiny", seed=0, objects=4, views=8, width=64, height=48))
    # A capture without its model (posed images only), which --fit fits as a Ray task first; s0 has its model.
    make_scene(f"{scenes}/s1", SceneParams.profile("tiny", seed=5, objects=2, views=6, width=48, height=36))
    storage.remove(f"{scenes}/s1/gaussians.ply")
    out = f"{s3_bucket}/datasets"
    fit = ["--fit", "--fit-steps", "6", "--fit-size", "32", "--fit-init-gaussians", "150", "--no-fit-densify"]
    args = ["--scenes", scenes, "--out", out, "--detector", "simulated", "--segmenter", "simulated", *fit]
    job = submit(ray_head, *args)
    assert ray_head.wait(job) == "SUCCEEDED", ray_head.client.get_job_logs(job)[-4000:]
    summary = job_summary(out)
    rates = {"views_per_second": 0, "perception_seconds": 0, "perception_views_per_second": 0}
    assert summary["totals"] | rates == {
        "scenes": 2,
        "published": 2,
        "failed": 0,
        "skipped": 0,
        "views": 14,
        "computed": 14,
        "cached": 0,
        "quarantined": 0,
        "supports_computed": summary["totals"]["supports_computed"],
        "supports_cached": 0,
        "fitted": 1,
        "fit_cached": 0,
        **rates,
    }
    by_id = {s["scene_id"]: s for s in summary["scenes"]}
    # Each view's supports, once, by the segmenter's workers (into the cache on S3): none by the finishing task.
    assert 0 < summary["totals"]["supports_computed"] <= 14 and all(s["supports_in_finish"] == 0 for s in by_id.values())
    assert by_id["s0"]["fit"] == {"fitted": False}  # it has its model: labelled with it
    fitted = read_manifest(f"{out}/default/s1")["backends"]["fit"]
    assert fitted["source_uri"] == f"{scenes}/s1" and fitted["gaussians"] == 150 and fitted["cached"] is False
    assert storage.exists(f"{fitted['model_uri']}/gaussians.ply")  # the fitted model, in the job's cache on S3
    assert summary["totals"]["perception_views_per_second"] > summary["totals"]["views_per_second"] > 0
    got = read_dataset(f"{out}/default/s0")
    assert got == clean_dataset(f"{scenes}/s0", "simulated", "simulated")
    assert got.backends["detector"] == f"simulated:{scenes}/s0"
    assert storage.exists(f"{out}/default/_cache/segment")  # the per-view cache lives in S3 too
    # Submitted again: the scenes are already published and are skipped, nothing is recomputed or fitted.
    job = submit(ray_head, *args)
    assert ray_head.wait(job) == "SUCCEEDED"
    again = job_summary(out)["totals"]
    assert again["skipped"] == 2 and again["computed"] == 0 and again["fitted"] == again["fit_cached"] == 0


def finish_tasks(ray_head, state: str) -> list:
    """The head's ``finish_scene`` tasks (every job's) in ``state``."""
    from ray.util.state import list_tasks

    return list_tasks(address=ray_head.dashboard, filters=[("name", "=", "finish_scene"), ("state", "=", state)])


def test_a_killed_driver_resumes_from_the_cache_and_killed_workers_change_nothing(ray_head, slow_scene, tmp_path):
    """A driver stopped halfway, then in the resubmitted job a perception actor killed while it works
    and the scene's finishing task killed mid-scene: the dataset is the in-process one, no view is
    computed twice and no support is recomputed."""
    out = str(tmp_path / "out")
    args = [
        "--scenes",
        slow_scene["scene"],
        "--out",
        out,
        "--detector",
        slow_scene["detector"],
        "--segmenter",
        slow_scene["segmenter"],
    ]
    job = submit(ray_head, *args)
    cache = cache_root(out, "default")
    deadline = time.monotonic() + 120
    while count_entries(cache, "segment") < 4:
        assert time.monotonic() < deadline, ray_head.client.get_job_logs(job)[-4000:]
        time.sleep(0.1)
    ray_head.client.stop_job(job)
    assert ray_head.wait(job) == "STOPPED"
    deadline = time.monotonic() + 60  # the driver's actors die with it; wait until none writes any more
    while ray_head.actors("DetectStage") or ray_head.actors("SegmentStage"):
        assert time.monotonic() < deadline
        time.sleep(0.2)
    kept = count_entries(cache, "segment")
    assert 4 <= kept < N_VIEWS and not storage.is_published(f"{out}/default/slow")
    retried_before = sum(t.attempt_number >= 1 for t in finish_tasks(ray_head, "FINISHED"))
    job = submit(ray_head, *args)
    # The resubmitted job's detector actor is killed once it has taken its first chunks (a chunk costs
    # 1 s here): Ray restarts it and the driver sends its chunk again.
    deadline = time.monotonic() + 120
    while not (actors := ray_head.actors("DetectStage")):
        assert time.monotonic() < deadline, ray_head.client.get_job_logs(job)[-4000:]
        time.sleep(0.2)
    time.sleep(1.5)
    assert ray_head.client.get_job_status(job).value == "RUNNING"
    os.kill(actors[0].pid, signal.SIGKILL)
    # Its finishing task is killed too, once it runs (every view's supports are in the cache by then):
    # Ray runs it again, and that attempt reads them all back.
    running: list = []
    while not running:
        assert time.monotonic() < deadline, ray_head.client.get_job_logs(job)[-4000:]
        running = [t for t in finish_tasks(ray_head, "RUNNING") if t.worker_pid]
        time.sleep(0.1)
    os.kill(running[0].worker_pid, signal.SIGKILL)  # mid-scene: before its tracking, consensus and publish
    assert ray_head.wait(job) == "SUCCEEDED", ray_head.client.get_job_logs(job)[-4000:]
    assert sum(t.attempt_number >= 1 for t in finish_tasks(ray_head, "FINISHED")) == retried_before + 1
    s = job_summary(out)["scenes"][0]
    assert (s["status"], s["cached"], s["computed"]) == ("published", kept, N_VIEWS - kept)
    assert count_entries(cache, "segment") == N_VIEWS
    # Each view's supports computed once across both jobs, by the mask pool; none by a finishing task.
    assert s["supports_in_finish"] == 0, s
    assert s["supports_computed"] + s["supports_cached"] == count_entries(cache, "supports") > 0, s
    assert read_dataset(f"{out}/default/slow") == slow_scene["clean"]
    from ray.util.state import get_actor

    assert int(get_actor(actors[0].actor_id, address=ray_head.dashboard).num_restarts) >= 1  # it did die and come back
    assert s["quarantined"] == {}


@pytest.fixture(scope="module")
def bulk(ray_head, tmp_path_factory) -> dict:
    """A three-scene bulk job through the CLI: a good scene, one with a corrupt image, one with an
    unreadable pose file."""
    base = tmp_path_factory.mktemp("bulk")
    scenes = base / "scenes"
    make_scene(str(scenes / "good"), SceneParams.profile("tiny", seed=4, objects=4, views=8, width=64, height=48))
    shutil.copytree(scenes / "good", scenes / "corrupt-image")
    (scenes / "corrupt-image" / "images" / "0005.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    shutil.copytree(scenes / "good", scenes / "bad-poses")
    (scenes / "bad-poses" / "transforms.json").write_text('{"frames": [ {"file_path": ')
    listing = base / "scenes.txt"
    listing.write_text("# three scenes\nscenes/good\nscenes/corrupt-image\nscenes/bad-poses\n")
    out = str(base / "out")
    r = subprocess.run(
        [
            *CLI,
            "label-bulk",
            "--scenes",
            str(listing),
            "--out",
            out,
            "--detector",
            "simulated",
            "--segmenter",
            "simulated",
            "--ray-address",
            ray_head.address,
            "--workers",
            "2",
            "--max-failed-views",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=ENV,
    )
    return {"out": out, "run": r, "scenes": scenes}


def test_bulk_job_publishes_good_scenes_and_reports_the_bad_one(bulk):
    r, out = bulk["run"], bulk["out"]
    assert r.returncode == 1, r.stderr  # a scene failed
    assert "2 published, 0 skipped, 1 failed of 3 scenes" in r.stderr and "Traceback" not in r.stderr
    summary = job_summary(out)
    by_id = {s["scene_id"] or s["uri"]: s for s in summary["scenes"]}
    bad = next(s for s in summary["scenes"] if s["uri"].endswith("bad-poses"))
    assert bad["status"] == "failed" and "transforms.json" in bad["error"] and "invalid JSON" in bad["error"]
    assert f"error: {bad['uri']}" in r.stderr
    assert by_id["good"]["status"] == "published" and by_id["good"]["quarantined"] == {}
    corrupt = by_id["corrupt-image"]
    assert corrupt["status"] == "published" and list(corrupt["quarantined"]) == ["0005"]
    assert "0005.png" in corrupt["quarantined"]["0005"] and corrupt["computed"] == 7
    ds = read_dataset(f"{out}/default/corrupt-image")
    assert list(ds.quarantined) == ["0005"] and ds.masks_in("0005") == [] and "0005" in [v.view_id for v in ds.views]
    manifest = json.loads(Path(out, "default", "corrupt-image", "manifest.json").read_text())
    assert manifest["quarantined"] == ds.quarantined and manifest["counts"]["quarantined_views"] == 1
    assert not Path(out, "default", "bad-poses").exists()


def test_too_many_failed_views_do_not_publish(ray_head, bulk, tmp_path):
    out = str(tmp_path / "out")
    scene = str(bulk["scenes"] / "corrupt-image")
    r = subprocess.run(
        [
            *CLI,
            "label-bulk",
            "--scenes",
            scene,
            "--out",
            out,
            "--detector",
            "simulated",
            "--segmenter",
            "simulated",
            "--ray-address",
            ray_head.address,
            "--max-failed-views",
            "0",
            "--retries",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=ENV,
    )
    assert r.returncode == 1 and "1 of 8 views failed (limit 0)" in r.stderr
    assert not storage.exists(f"{out}/default/corrupt-image")


def test_train_bulk_trains_one_field_per_published_scene(ray_head, bulk):
    from trackref3d.field import load_predictor

    datasets = f"{bulk['out']}/default"
    args = ["--datasets", datasets, "--epochs", "1", "--ray-address", ray_head.address]
    r = subprocess.run([*CLI, "train-bulk", *args], capture_output=True, text=True, timeout=600, env=ENV)
    assert r.returncode == 0, r.stderr
    assert "2 trained, 0 skipped, 0 failed of 2 scenes" in r.stderr
    for sid in ("corrupt-image", "good"):
        predictor = load_predictor(f"{datasets}/_fields/{sid}/field.pt")
        assert predictor is not None
    again = subprocess.run([*CLI, "train-bulk", *args], capture_output=True, text=True, timeout=600, env=ENV)
    assert again.returncode == 0 and "0 trained, 2 skipped" in again.stderr


def test_label_command_starts_its_own_local_ray_and_captions_through_the_pool(tmp_path):
    """``trackref3d label`` without --ray-address: a local Ray on 127.0.0.1, three pools (detector,
    segmenter and a tiny Florence-2 captioner whose keyframe captions come back through its pool)."""
    from trackref3d.pipeline.local import label_scene
    from trackref3d.scene import load_scene

    from perception_models import build_florence2

    scene = str(tmp_path / "s")
    make_scene(scene, SceneParams.profile("tiny", seed=5, objects=3, views=8, width=64, height=48))
    captioner = f"florence2:{build_florence2(tmp_path / 'florence2', seed=2)}?max_new_tokens=8"
    # Not even the loopback variable: the command sets it itself, before Ray is imported.
    env = {k: v for k, v in ENV.items() if k not in ("RAY_ADDRESS", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")}
    r = subprocess.run(
        [
            *CLI,
            "label",
            "--scene",
            scene,
            "--out",
            str(tmp_path / "out"),
            "--detector",
            "simulated",
            "--segmenter",
            "simulated",
            "--captioner",
            captioner,
            "--workers",
            "1",  # one actor per pool: the pools, not their width, are under test
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert r.returncode == 0, r.stderr
    assert "1 published, 0 skipped, 0 failed of 1 scenes" in r.stderr
    ray = job_summary(str(tmp_path / "out"))["ray"]
    assert ray["started_here"] and ray["address"].startswith("127.0.0.1:")  # a local Ray on loopback
    got = read_dataset(str(tmp_path / "out" / "default" / "s"))
    assert got.backends["describer"] == "captioner" and got.backends["captioner"] == captioner
    clean = label_scene(load_scene(scene), detector="simulated", segmenter="simulated", captioner=captioner, batch_size=4)
    assert got == clean.to_dataset("default")
    # The keyframe of every track seen in 2+ views (ConsensusConfig.describe_min_views) went to the
    # captioner pool (the tiny random model's captions come out empty, so both runs agree on that).
    scene_report = job_summary(str(tmp_path / "out"))["scenes"][0]
    assert scene_report["counts"]["captioner_calls"] == sum(t.n_views >= 2 for t in got.tracks) > 0
