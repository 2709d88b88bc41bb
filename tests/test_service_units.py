"""The service's pure parts: URI rules and prefix checks, the Ray command line (quoting), progress
from job summaries, idempotent records under concurrent writers. No server, no Ray."""

from __future__ import annotations

import shlex
import threading

import pytest

from services.auth import ApiError, Caller, canonical_prefix, canonical_uri
from services.jobs import entrypoint, failure_of, progress_of, request_hash
from services.models import LabelJobRequest
from services.store import Grant, IdempotencyConflict, JobRecord, Store, Token, now


@pytest.mark.parametrize(
    "uri, canonical",
    [
        ("/data/team-a/x", "/data/team-a/x"),
        ("/data//team-a/x/", "/data/team-a/x"),
        ("file:///data/team-a", "/data/team-a"),
        ("s3://bucket-a/team-a/", "s3://bucket-a/team-a"),
        ("S3://bucket-a/k", "s3://bucket-a/k"),
        ("s3://bucket-a", "s3://bucket-a"),
    ],
)
def test_canonical_uris(uri, canonical):
    assert canonical_uri(uri, "x") == canonical


@pytest.mark.parametrize(
    "uri, words",
    [
        ("relative/path", "not absolute"),
        ("/data/a/../b", "traversal"),
        ("/data/./b", "traversal"),
        ("file://data/x", "not absolute"),
        ("s3://bucket-a/a//b", "empty"),
        ("s3://bucket-a/a/../b", "traversal"),
        ("s3://Bad_Bucket/x", "bucket name"),
        ("gs://bucket/x", "unsupported scheme 'gs'"),
        ("http://127.0.0.1/x", "unsupported scheme 'http'"),
        ("ftp:x", "unsupported scheme 'ftp'"),
        ("/data/a\x00b", "control characters"),
        ("/" + "a" * 3000, "longer than"),
        ("", "non-empty"),
    ],
)
def test_bad_uris_are_refused_with_the_reason(uri, words):
    with pytest.raises(ApiError) as err:
        canonical_uri(uri, "config.out")
    assert err.value.status == 400 and err.value.code == "bad_uri" and words in err.value.message
    assert err.value.message.startswith("config.out: ")


def test_prefixes_end_at_folder_boundaries_and_read_only_grants_do_not_write():
    caller = Caller(
        Token(
            "tok_1",
            "t",
            (Grant(canonical_prefix("s3://bucket-a/team-a"), True), Grant(canonical_prefix("/shared/"), False)),
            now(),
        )
    )
    assert caller.can("s3://bucket-a/team-a") and caller.can("s3://bucket-a/team-a/x/y", write=True)
    assert not caller.can("s3://bucket-a/team-ab/x")  # a name that merely starts the same
    assert not caller.can("s3://bucket-b/team-a/x")
    assert caller.can("/shared/scenes/s0") and not caller.can("/shared/scenes/s0", write=True)
    with pytest.raises(ApiError) as err:
        caller.require("/shared/out", "config.out", write=True)
    assert err.value.status == 403 and "may not write /shared/out" in err.value.message and "(read-only)" in err.value.message


def test_symlinks_are_resolved_before_the_prefix_check(tmp_path):
    (tmp_path / "team-a").mkdir()
    (tmp_path / "team-b").mkdir()
    (tmp_path / "team-a" / "link").symlink_to(tmp_path / "team-b")
    caller = Caller(Token("tok_1", "t", (Grant(canonical_prefix(str(tmp_path / "team-a")), True),), now()))
    assert caller.can(str(tmp_path / "team-a" / "x"))
    assert not caller.can(str(tmp_path / "team-a" / "link" / "x"))


def _label_job(**config) -> JobRecord:
    base = {
        "out": "/d/out",
        "dataset": "default",
        "detector": "simulated",
        "segmenter": None,
        "captioner": None,
        "tracker": "gaussian",
        "text_encoder": "minilm",
        "batch_size": 4,
        "workers": 1,
        "pipeline_depth": 1,
        "cpus_per_worker": 1.0,
        "gpus_per_worker": 0.0,
        "max_failed_views": "10%",
        "retries": 2,
        "overwrite": False,
        "cache": True,
        "device": None,
    }
    return JobRecord(
        id="job-1",
        token_id="tok_1",
        kind="label",
        state="queued",
        inputs=["/d/scenes/a b", "/d/s;x"],
        config=base | config,
        outputs={"summary_uri": "/d/out/default/_jobs/job-1.json"},
        created_at=now(),
        updated_at=now(),
    )


def test_the_ray_command_quotes_every_argument():
    job = _label_job(detector="florence2:/models/F2$(rm -rf ~)?max_new_tokens=64", overwrite=True, cache=False)
    cmd = entrypoint(job, "/venv/bin/python")
    args = shlex.split(cmd)
    assert args[:4] == ["/venv/bin/python", "-m", "trackref3d.cli", "label-bulk"]
    assert args[args.index("--detector") + 1] == "florence2:/models/F2$(rm -rf ~)?max_new_tokens=64"
    assert [args[i + 1] for i, a in enumerate(args) if a == "--scenes"] == ["/d/scenes/a b", "/d/s;x"]
    assert "--overwrite" in args and "--no-cache" in args
    assert "--segmenter" not in args  # an option that is not set is left to the command's default (none)
    # and it parses as label-bulk's own options
    from typer.main import get_command

    from trackref3d.cli import app

    ctx = get_command(app).commands["label-bulk"].make_context("label-bulk", args[4:], resilient_parsing=True)
    assert ctx.params["scenes"] == ["/d/scenes/a b", "/d/s;x"] and ctx.params["summary_uri"] == job.outputs["summary_uri"]
    assert ctx.params["overwrite"] is True and ctx.params["cache"] is False and ctx.params["segmenter"] is None


def test_the_export_command_quotes_every_argument_and_parses_as_dataset_export():
    from typing import get_args

    from typer.main import get_command

    from services.models import ExportRequest
    from trackref3d.cli import app
    from trackref3d.dataset.export import FORMATS

    assert get_args(ExportRequest.model_fields["format"].annotation) == FORMATS
    job = JobRecord(
        id="job-2",
        token_id="t",
        kind="export",
        state="queued",
        inputs=["/d/ds/scene $(x)"],
        config={"format": "ref-lerf", "out": "/d/out/ref;rm", "overwrite": True},
        outputs={"summary_uri": "/d/out/_jobs/job-2.json", "export_uri": "/d/out/ref;rm"},
        created_at=now(),
        updated_at=now(),
    )
    args = shlex.split(entrypoint(job, "/venv/bin/python"))
    assert args[:5] == ["/venv/bin/python", "-m", "trackref3d.cli", "dataset", "export"]
    group = get_command(app).commands["dataset"]
    ctx = group.commands["export"].make_context("export", args[5:], resilient_parsing=True)
    assert ctx.params == {
        "uri": "/d/ds/scene $(x)",
        "fmt": "ref-lerf",
        "destination": "/d/out/ref;rm",
        "overwrite": True,
        "summary": "/d/out/_jobs/job-2.json",
    }
    summary = {
        "kind": "export",
        "format": "coco",
        "uri": "/d/out/c.json",
        "dataset_uri": "/d/ds/scene",
        "scene_id": "scene",
        "counts": {"images": 12, "annotations": 40, "categories": 4},
    }
    p = progress_of(summary)
    assert (p["views_done"], p["views_total"], p["scenes_done"], p["scenes_total"]) == (12, 12, 1, 1)
    assert p["scenes"][0]["uri"] == "/d/ds/scene" and failure_of(summary) is None


def test_progress_from_running_and_final_summaries():
    running = {
        "state": "running",
        "scenes": [
            {"uri": "/s/a", "scene_id": "a", "status": "published", "views": 10, "computed": 6, "cached": 4, "quarantined": {}},
            {
                "uri": "/s/b",
                "scene_id": "b",
                "status": "pending",
                "views": 8,
                "computed": 3,
                "cached": 0,
                "quarantined": {"0001": "x"},
            },
            {"uri": "/s/c", "scene_id": None, "status": "pending", "views": 0, "computed": 0, "cached": 0, "quarantined": {}},
        ],
    }
    p = progress_of(running)
    assert (p["views_done"], p["views_total"], p["scenes_done"], p["scenes_total"]) == (14, 18, 1, 3)
    assert [s["status"] for s in p["scenes"]] == ["published", "running", "pending"]
    train = {
        "fields": [
            {"dataset_uri": "/d/a", "scene_id": "a", "status": "published", "error": None},
            {"dataset_uri": "/d/b", "scene_id": "b", "status": "failed", "error": "bad"},
        ]
    }
    assert [s["status"] for s in progress_of(train)["scenes"]] == ["trained", "failed"]
    assert failure_of(train) == "1 of 2 scenes failed: /d/b: bad"
    assert failure_of(running) is None


def test_request_hash_ignores_the_key_only():
    body = {"kind": "label", "inputs": ["/d/s"], "config": {"out": "/d/o", "detector": "simulated"}}
    a = LabelJobRequest(**body, idempotency_key="k1")
    assert request_hash(a) == request_hash(LabelJobRequest(**body, idempotency_key="k2"))
    assert request_hash(a) != request_hash(LabelJobRequest(**{**body, "inputs": ["/d/t"]}))


def test_racing_writers_with_one_key_make_one_job(tmp_path):
    store = Store(f"sqlite:///{tmp_path}/db.sqlite")
    results, barrier = [], threading.Barrier(16)

    def submit(i: int) -> None:
        job = _label_job()
        job.id, job.idempotency_key, job.request_sha256 = f"job-{i}", "same-key", "h"
        barrier.wait()
        results.append(store.create_job(job))

    threads = [threading.Thread(target=submit, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sum(created for _, created in results) == 1 and len({job.id for job, _ in results}) == 1
    assert len(store.list_jobs()) == 1
    other = _label_job()
    other.id, other.idempotency_key, other.request_sha256 = "job-x", "same-key", "different"
    with pytest.raises(IdempotencyConflict):
        store.create_job(other)


def test_jobs_run_with_the_configured_python(tmp_path):
    from services.runner import Runner
    from services.settings import ServiceSettings

    store = Store(f"sqlite:///{tmp_path}/db.sqlite")
    runner = Runner(store, ServiceSettings(database_url=f"sqlite:///{tmp_path}/db.sqlite", job_python="/opt/conda/bin/python"))
    assert entrypoint(_label_job(), runner.python).startswith("/opt/conda/bin/python -m trackref3d.cli label-bulk ")


def test_a_train_snapshot_whose_driver_died_shows_its_unfinished_fields_lost():
    import subprocess
    import sys

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    snapshot = {
        "state": "running",
        "driver": {"host": __import__("socket").gethostname(), "pid": int(gone.stdout), "heartbeat_at": 0.0},
        "fields": [
            {"dataset_uri": "/d/a", "scene_id": "a", "status": "published", "error": None},
            {"dataset_uri": "/d/b", "scene_id": "b", "status": "running", "error": None},
        ],
    }
    p = progress_of(snapshot)
    assert p["state"] == "lost" and [s["status"] for s in p["scenes"]] == ["trained", "lost"] and p["scenes_done"] == 2
    alive = progress_of({**snapshot, "driver": {**snapshot["driver"], "pid": __import__("os").getpid()}})
    assert alive["state"] == "running" and [s["status"] for s in alive["scenes"]] == ["trained", "running"]


def test_fields_are_listed_only_once_published_and_a_run_in_training_shows_its_step(tmp_path):
    from services.routes.datasets import dataset_info
    from services.routes.fields import list_fields
    from trackref3d import storage
    from trackref3d.field.publish import FieldPaths, write_progress

    ds = tmp_path / "ds"
    for sid in ("a", "b", "c"):
        storage.write_json(str(ds / sid / "manifest.json"), {})  # published scenes (all that listing reads of them)
        storage.write_json(str(ds / sid / "_SUCCESS"), {})
    store = Store(f"sqlite:///{tmp_path / 'state.db'}")
    store.register_dataset("ds", str(ds), "tok_1")
    who = Caller(Token("tok_1", "t", (Grant(str(tmp_path), False),), now()))
    a, b = FieldPaths.of(str(ds / "_fields" / "a" / "field.pt")), FieldPaths.of(str(ds / "_fields" / "b" / "field.pt"))
    storage.write_bytes(a.field, b"checkpoint")
    storage.write_json(a.manifest, {"steps": 84})  # a checkpoint and its manifest, no marker yet
    write_progress(b.field, "train", 28, 84, 2.0, 0.5)  # a live run (this process) training b
    storage.write_bytes(b.staged, b"staged")
    assert [(f["scene_id"], f["status"]) for f in list_fields(who, store)["fields"]] == [("b", "training")]
    info = dataset_info("ds", str(ds))
    assert info["fields"] == [] and info["training"] == [
        {"scene_id": "b", "phase": "train", "step": 28, "total_steps": 84, "epoch": 2.0}
    ]
    storage.write_json(a.marker, {"sha256": "x", "steps": 84})  # a published
    fields = {f["scene_id"]: f for f in list_fields(who, store)["fields"]}
    assert fields["a"]["status"] == "published" and fields["a"]["steps"] == 84 and fields["a"]["training"] is None
    assert fields["b"]["training"]["step"] == 28 and [f["scene_id"] for f in dataset_info("ds", str(ds))["fields"]] == ["a"]


def test_a_train_request_takes_every_training_setting_and_is_checked_against_the_record(tmp_path):
    from typer.main import get_command

    from services.jobs import plan_job
    from services.models import TrainJobRequest
    from trackref3d.cli import app
    from trackref3d.cli._options import option_values
    from trackref3d.options import from_dict, option_fields
    from trackref3d.pipeline.options import TrainJobConfig

    dataset = tmp_path / "datasets" / "ds"
    dataset.mkdir(parents=True)
    caller = Caller(Token("tok_1", "t", (Grant(canonical_prefix(str(tmp_path)), True),), now()))

    def plan(**config):
        request = TrainJobRequest(kind="train", inputs=[str(dataset)], config=config)
        return plan_job(request, caller, {}, None).job

    job = plan(max_views=0, epochs=3, pixels_per_step=500, aliases=False)
    assert job.config["max_views"] is None and job.config["epochs"] == 3  # 0 lifted the bound: stored as null
    args = shlex.split(entrypoint(job, "python"))
    assert args[args.index("--max-views") + 1] == "0" and args[args.index("--pixels") + 1] == "500" and "--no-aliases" in args
    ctx = get_command(app).commands["train-bulk"].make_context("train-bulk", args[4:])
    fields = option_fields(TrainJobConfig)
    parsed = from_dict(TrainJobConfig, option_values(fields, {f.name: ctx.params[f.name] for f in fields}))
    assert parsed == from_dict(TrainJobConfig, job.config)
    assert parsed.training.max_views is None and parsed.training.pixels_per_step == 500 and not parsed.training.aliases
    # what the schema cannot say (one setting against another) is the record's 400
    with pytest.raises(ApiError) as err:
        plan(ratio_start=0.01, ratio_floor=0.02)
    assert err.value.status == 400 and "--ratio-floor" in err.value.message
    # the text encoder is a backend spec, checked like a label job's
    with pytest.raises(ApiError) as err:
        plan(text_encoder="nope")
    assert err.value.status == 400 and err.value.code == "bad_spec" and "config.text_encoder" in err.value.message


def test_scene_detail_ranks_few_view_tracks_least_certain(tmp_path):
    import numpy as np

    from services.models import SceneDetail
    from services.scenes import scene_detail
    from trackref3d.dataset import ConsensusDataset, MaskRecord, TrackRecord, ViewRecord, write_dataset
    from trackref3d.rle import encode

    views = tuple(ViewRecord(f"{i:04d}", None, 4, 2, ((1, 0, 0), (0, 1, 0), (0, 0, 1)), np.eye(4)) for i in range(4))
    seen = {1: 4, 2: 1, 3: 2}  # track id -> views it has a mask in
    masks = tuple(
        MaskRecord(f"{i:04d}", k, tid, "x", "x", "x", 0.9, (0.0, 0.0, 1.0, 1.0), None, encode(np.ones((2, 4), bool)))
        for i in range(4)
        for k, tid in enumerate(t for t, n in seen.items() if i < n)
    )
    agreement = {1: 0.5, 2: 1.0, 3: 1.0}
    tracks = tuple(TrackRecord(t, "x", agreement[t], {"x": n}, "0000", (), (), n) for t, n in seen.items())
    write_dataset(ConsensusDataset("d", "s", "h", views, masks, tracks), str(tmp_path))
    detail = scene_detail("d", str(tmp_path / "d"), "s")
    SceneDetail.model_validate(detail)
    rows = {t["track_id"]: t for t in detail["tracks"]}
    assert [t["track_id"] for t in detail["tracks"]] == [1, 2, 3]  # by id; the rank says the order
    assert {tid: (r["n_views"], r["few_views"], r["certainty_rank"]) for tid, r in rows.items()} == {
        1: (4, False, 2),
        2: (1, True, 0),
        3: (2, True, 1),
    }
