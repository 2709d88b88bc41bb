"""The job service end to end: ``trackref3d serve`` on 127.0.0.1 over a real Ray head (``ray_head``):
submit, poll to completion, read the dataset and its overlays, query the trained field, logs,
cancel, a failing job, and ``serve`` with its own local Ray."""

from __future__ import annotations

import io
import shutil
import subprocess
import time

import numpy as np
import pytest
from PIL import Image
from service_fixtures import CLI, call, service_env

from trackref3d.dataset import read_dataset
from trackref3d.dataset.store import mask_array


def png_array(body: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(body)))


def test_label_job_runs_to_completion_with_progress(labelled_service):
    job = labelled_service.label_job
    assert job["kind"] == "label" and job["error"] is None
    assert job["started_at"] and job["finished_at"] and job["created_at"] <= job["started_at"] <= job["finished_at"]
    p = job["progress"]
    assert (p["views_done"], p["views_total"], p["scenes_done"], p["scenes_total"]) == (12, 12, 1, 1)
    assert p["scenes"][0]["status"] == "published" and p["scenes"][0]["scene_id"] == "kitchen"
    ds_uri = str(labelled_service.root / "datasets" / "kitchen-ds")
    assert job["outputs"]["dataset"] == {"name": "kitchen-ds", "uri": ds_uri}
    # While it ran, the records said so, and progress only went forward.
    states = [j["state"] for j in labelled_service.label_polls]
    assert "running" in states
    done = [j["progress"]["views_done"] for j in labelled_service.label_polls]
    assert done == sorted(done)
    # A retry with the same idempotency key is the same job, not a second one.
    r = labelled_service.service.api(
        "/v1/jobs",
        "POST",
        token=labelled_service.token,
        body={
            "kind": "label",
            "inputs": [str(labelled_service.scene_dir)],
            "idempotency_key": "label-kitchen",
            "config": {
                "out": str(labelled_service.root / "datasets"),
                "dataset": "kitchen-ds",
                "detector": "simulated",
                "segmenter": "simulated?latency=0.25",
            },
        },
    )
    assert (r.status, r.json()["id"]) == (200, job["id"])


def test_the_scene_reads_back_as_published(labelled_service):
    s, token = labelled_service.service, labelled_service.token
    listing = s.api("/v1/datasets", token=token).json()["datasets"]
    assert [(d["name"], d["scenes"], d["fields"]) for d in listing] == [
        ("kitchen-ds", ["kitchen"], [{"id": "kitchen-ds:kitchen", "scene_id": "kitchen"}])
    ]
    detail = s.api("/v1/datasets/kitchen-ds/kitchen", token=token).json()
    ds = read_dataset(str(labelled_service.root / "datasets" / "kitchen-ds" / "kitchen"))
    assert [
        (t["track_id"], t["canonical_label"], t["agreement"], t["label_histogram"], t["descriptions"]) for t in detail["tracks"]
    ] == [
        (t.track_id, t.canonical_label, pytest.approx(t.agreement), dict(t.label_histogram), list(t.descriptions))
        for t in ds.tracks
    ]
    assert len(detail["views"]) == 12 and detail["field"] == {
        "id": "kitchen-ds:kitchen",
        "query_url": "/v1/fields/kitchen-ds:kitchen/query",
    }
    assert detail["counts"] == ds.counts()
    # The overlay colours exactly the masked pixels of the view (labels aside): compare with the plain image.
    view = max(detail["views"], key=lambda v: v["masks"])
    plain = png_array(s.api(view["image_url"], token=token).body).astype(int)
    r = s.api(view["overlay_url"] + "?labels=false", token=token)
    assert r.status == 200 and r.headers["content-type"] == "image/png"
    shown = png_array(r.body).astype(int)
    assert shown.shape == plain.shape == (72, 96, 3)
    masked = np.zeros((72, 96), bool)
    for m in ds.masks:
        if m.view_id == view["view_id"] and m.rle is not None:
            masked |= mask_array(ds, m)
    changed = np.abs(shown - plain).sum(-1) > 0
    assert masked.any() and changed[masked].mean() > 0.9 and not changed[~masked].any()
    # Highlighting a track dims the rest; its thumbnail is a small PNG.
    track = detail["tracks"][0]
    assert s.api(view["overlay_url"] + f"?track={track['track_id']}", token=token).status == 200
    thumb = png_array(s.api(track["thumbnail_url"], token=token).body)
    assert thumb.ndim == 3 and max(thumb.shape[:2]) <= 160
    assert s.api("/v1/datasets/kitchen-ds/kitchen/views/nope/overlay.png", token=token).status == 404
    assert s.api("/v1/datasets/kitchen-ds/no-such-scene", token=token).status == 404


def test_a_field_query_segments_the_object_it_names(labelled_service):
    s, token = labelled_service.service, labelled_service.token
    assert labelled_service.train_job["progress"]["scenes"][0]["status"] == "trained"
    ds = read_dataset(str(labelled_service.root / "datasets" / "kitchen-ds" / "kitchen"))
    track = max(ds.tracks, key=lambda t: t.n_views)
    view = track.keyframe_view
    target = next(mask_array(ds, m) for m in ds.masks if m.view_id == view and m.track_id == track.track_id)
    r = s.api(
        f"/v1/fields/{labelled_service.field_id}/query", "POST", token=token, body={"text": track.canonical_label, "view": view}
    )
    assert r.status == 200, r.body
    got = r.json()
    import base64

    mask = png_array(base64.b64decode(got["mask_png"])) > 127
    overlay = png_array(base64.b64decode(got["overlay_png"]))
    assert mask.shape == target.shape and overlay.shape == (*target.shape, 3)
    assert got["stats"]["pixels"] == int(mask.sum()) and 0 < got["stats"]["max"] <= 1
    assert got["resolved"]["how"] == "trained" and got["resolved"]["answers"] == [track.canonical_label]
    assert got["calibration"] == "field" and isinstance(got["logit_offset"], float)  # the field's own, chosen in training
    iou = (mask & target).sum() / max(1, (mask | target).sum())
    assert iou > 0.3, (track.canonical_label, got["stats"], iou)
    r = s.api(f"/v1/fields/{labelled_service.field_id}/query", "POST", token=token, body={"text": "mug", "view": "9999"})
    assert r.status == 404 and "no view" in r.error["message"]
    assert s.api("/v1/fields/kitchen-ds:nothing/query", "POST", token=token, body={"text": "a", "view": view}).status == 404


def test_logs_cancel_and_a_failing_job(labelled_service, tmp_path):
    s, token, root = labelled_service.service, labelled_service.token, labelled_service.root
    # A slow job, cancelled while it runs: its Ray job is stopped.
    r = s.api(
        "/v1/jobs",
        "POST",
        token=token,
        body={
            "kind": "label",
            "inputs": [str(labelled_service.scene_dir)],
            "config": {"out": str(root / "slow"), "detector": "simulated?latency=2", "segmenter": "simulated"},
        },
    )
    job_id = r.json()["id"]
    deadline = time.monotonic() + 120
    while s.api(f"/v1/jobs/{job_id}", token=token).json()["progress"]["views_total"] == 0:
        assert time.monotonic() < deadline, s.api(f"/v1/jobs/{job_id}/logs", token=token).body
        time.sleep(0.5)
    logs = s.api(f"/v1/jobs/{job_id}/logs?tail=50", token=token)
    assert logs.status == 200 and "label-bulk" in logs.body.decode()
    r = s.api(f"/v1/jobs/{job_id}/cancel", "POST", token=token)
    assert r.status == 200 and r.json()["state"] == "cancelled"
    assert [sc["status"] for sc in r.json()["progress"]["scenes"]] == ["cancelled"]  # not left "running"
    from ray.job_submission import JobSubmissionClient

    client = JobSubmissionClient(s.ray_dashboard)
    deadline = time.monotonic() + 60
    while str(client.get_job_status(job_id).value) != "STOPPED":
        assert time.monotonic() < deadline
        time.sleep(0.5)
    assert s.api(f"/v1/jobs/{job_id}/cancel", "POST", token=token).status == 409
    # A scene with unreadable poses: the job fails and says which file and why.
    bad = root / "scenes" / "bad-poses"
    shutil.copytree(labelled_service.scene_dir, bad)
    (bad / "transforms.json").write_text("{ not json")
    r = s.api(
        "/v1/jobs",
        "POST",
        token=token,
        body={
            "kind": "label",
            "inputs": [str(bad)],
            "config": {"out": str(root / "datasets"), "dataset": "kitchen-ds", "detector": "simulated"},
        },
    )
    job = s.wait(token, r.json()["id"])
    assert job["state"] == "failed"
    assert "transforms.json" in job["error"] and job["progress"]["scenes"][0]["status"] == "failed"
    assert s.api("/v1/jobs?state=failed", token=token).json()["total"] == 1
    assert {j["id"] for j in s.api("/v1/jobs?state=succeeded", token=token).json()["jobs"]} == {
        labelled_service.label_job["id"],
        labelled_service.train_job["id"],
    }


def test_serve_starts_and_stops_its_own_local_ray(tmp_path):
    from conftest import free_port

    port = free_port()
    log = tmp_path / "serve.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen(
            [
                *CLI,
                "serve",
                "--port",
                str(port),
                "--database",
                f"sqlite:///{tmp_path}/db.sqlite",
                "--ray-cpus",
                "2",
                "--max-running-jobs",
                "0",
            ],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=service_env(tmp_path),
        )
    try:
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, log.read_text()
            try:
                health = call(f"http://127.0.0.1:{port}/v1/health", timeout=2)
                if health.status == 200:
                    break
            except OSError:
                pass
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.5)
        ray = health.json()["ray"]
        assert ray["dashboard"].startswith("http://127.0.0.1:") and ray["address"].startswith("127.0.0.1:")
        from ray.job_submission import JobSubmissionClient

        assert JobSubmissionClient(ray["dashboard"]).list_jobs() == []  # its Jobs API answers
    finally:
        proc.terminate()
        proc.wait(60)
    temp_dir = next(line for line in log.read_text().splitlines() if "Ray Jobs API" in line)
    assert temp_dir
    # Every Ray process it started is gone with it (they all run under its own temp dir).
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True).stdout
    assert f"--dashboard-port={ray['dashboard'].rsplit(':', 1)[1]}" not in ps
    assert f"--gcs-address={ray['address']}" not in ps


@pytest.mark.s3
def test_a_team_on_s3_labels_and_browses_through_the_service(labelled_service, s3_bucket):
    """Scenes, dataset and token prefix on S3 (moto): the same flow, and another bucket is refused."""
    from trackref3d.synth.generate import SceneParams, make_scene

    s = labelled_service.service
    team = f"{s3_bucket}/team-a"
    make_scene(f"{team}/scenes/s3scene", SceneParams.profile("tiny", seed=2, objects=3, views=6, width=64, height=48))
    token = s.token(f"{team}/")
    body = {
        "kind": "label",
        "inputs": [f"{team}/scenes"],
        "config": {"out": f"{team}/datasets", "dataset": "s3-ds", "detector": "simulated", "segmenter": "simulated"},
    }
    r = s.api("/v1/jobs", "POST", token=token, body=body)
    assert r.status == 201, r.body
    job = s.wait(token, r.json()["id"])
    assert job["state"] == "succeeded", job
    assert job["outputs"]["dataset"] == {"name": "s3-ds", "uri": f"{team}/datasets/s3-ds"}
    assert [(sc["scene_id"], sc["status"], sc["done"]) for sc in job["progress"]["scenes"]] == [("s3scene", "published", 6)]
    detail = s.api("/v1/datasets/s3-ds/s3scene", token=token).json()
    assert detail["uri"] == f"{team}/datasets/s3-ds/s3scene" and detail["tracks"]
    overlay = png_array(s.api(detail["views"][0]["overlay_url"], token=token).body)
    plain = png_array(s.api(detail["views"][0]["image_url"], token=token).body)
    assert overlay.shape == plain.shape == (48, 64, 3) and plain.std() > 0  # the image itself came from S3
    other = dict(body, config=dict(body["config"], out="s3://another-bucket/datasets"))
    r = s.api("/v1/jobs", "POST", token=token, body=other)
    assert (r.status, r.error["code"]) == (403, "forbidden")
    # This team sees its dataset only; the kitchen dataset of the other token is not listed.
    assert [d["name"] for d in s.api("/v1/datasets", token=token).json()["datasets"]] == ["s3-ds"]
