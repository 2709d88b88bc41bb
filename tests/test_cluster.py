"""The pipeline on a multi-node Ray cluster (:class:`cluster_fixtures.LocalCluster`: a head and two
worker nodes on 127.0.0.1, every scene, cache entry, dataset and field on the moto S3 server).

One cluster serves the module; the tests run in order and leave it with two worker nodes (a test
that kills a node adds one back; the head-restart test restarts it all). Every label job labels
the same two small scenes with simulated perception slowed by ``latency=`` so that faults land
mid-job, and its datasets are compared file by file with what the in-process labeller makes of the
same scenes (the ``reference`` fixture). The first job (``late_node_lost``) is both the scale-up case
and the node-loss case: its actors wait for a node that has their resource, a node with it joins and
takes them, and that node is then killed mid-job.
"""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
import time
import uuid
from typing import IO

import pytest
from cluster_fixtures import LocalCluster

from trackref3d import storage
from trackref3d.pipeline.cache import cache_root, count_entries
from trackref3d.pipeline.options import PERCEPTION_RESOURCE
from trackref3d.synth.generate import SceneParams, make_scene

pytestmark = pytest.mark.s3

CLI = [sys.executable, "-m", "trackref3d.cli"]
N_SCENES, N_VIEWS = 2, 16
SLOW = "latency=0.05"
BATCH = 4
#: The label job's options in every test (``--perception-resource``: actors only on the worker nodes;
#: one actor per pool and two scenes at a time: few Ray worker processes on the tests' two cores).
JOB = [
    "--detector",
    f"simulated?{SLOW}",
    "--segmenter",
    f"simulated?{SLOW}",
    "--workers",
    "1",
    "--cpus-per-worker",
    "0.5",
    "--batch-size",
    str(BATCH),
    "--max-active-scenes",
    "2",
    "--perception-resource",
    PERCEPTION_RESOURCE,
]
JOB_TIMEOUT_S = 300
#: The resource of the first job's actors, which no node has until one joins mid-job, and that
#: node's capacity of it: every actor of a job.
LATE_RESOURCE, NODE_LATE = "late_nodes", 4


def driver_env(tmp_path) -> dict:
    """The driver's environment: its own working directory and HOME, nothing of Ray's address."""
    env = {
        **os.environ,
        "OMP_NUM_THREADS": "1",
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
        "HOME": str(tmp_path),
    }
    env.pop("RAY_ADDRESS", None)
    return env


class CliProcess(subprocess.Popen[bytes]):
    """A CLI process and the file its stdout and stderr go to (read back by :func:`finish`)."""

    log: IO[str]


def start_cli(cluster: LocalCluster, tmp_path, command: str, *args: str) -> CliProcess:
    (tmp_path / "driver").mkdir(exist_ok=True)
    log = open(tmp_path / f"{command}-{uuid.uuid4().hex[:6]}.log", "w+")
    proc = CliProcess(
        [*CLI, command, *args, "--ray-address", cluster.address],
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        cwd=tmp_path / "driver",
        env=driver_env(tmp_path),
    )
    proc.log = log
    return proc


def finish(proc: CliProcess, timeout: float = JOB_TIMEOUT_S) -> tuple[int, str]:
    try:
        rc = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)
        rc = None
    proc.log.seek(0)
    text = proc.log.read()
    proc.log.close()
    assert rc is not None, f"the job did not end within {timeout:.0f} s:\n{text[-4000:]}"
    return rc, text


def label(cluster, tmp_path, scenes: str, out: str, *extra: str) -> CliProcess:
    return start_cli(cluster, tmp_path, "label-bulk", "--scenes", scenes, "--out", out, *JOB, *extra)


def job_summary(out: str, dataset: str = "default") -> dict:
    jobs = storage.join(out, dataset, "_jobs")
    return storage.read_json(storage.join(jobs, sorted(storage.list_dir(jobs))[-1]))


def files(uri: str) -> dict[str, bytes]:
    """Every file under ``uri`` by relative path; ``manifest.json`` without its timings (``timings``,
    and the tracker's ``seconds`` / ``*_s``: the only part of a dataset that differs between two runs)."""
    out: dict[str, bytes] = {}

    def walk(base: str, rel: str) -> None:
        for name in storage.list_dir(base):
            path, key = storage.join(base, name), f"{rel}{name}"
            if storage.is_dir(path):
                walk(path, key + "/")
            elif name == "manifest.json":
                out[key] = json.dumps(_without_seconds(json.loads(storage.read_bytes(path))), sort_keys=True).encode()
            else:
                out[key] = storage.read_bytes(path)

    walk(uri, "")
    return out


def _without_seconds(obj):
    """``obj`` without the entries that time something (``timings``, ``seconds``, ``*_s``), at any depth."""
    if isinstance(obj, dict):
        return {k: _without_seconds(v) for k, v in obj.items() if not (k in ("timings", "seconds") or str(k).endswith("_s"))}
    return obj


def differences(got: dict[str, dict[str, bytes]], want: dict[str, dict[str, bytes]]) -> list[str]:
    """What differs between two :func:`datasets` results: scenes, files, and for a Parquet file its columns."""
    import io

    import pyarrow.parquet as pq

    out = [f"scenes {sorted(got)} != {sorted(want)}"] if sorted(got) != sorted(want) else []
    for sid in sorted(set(got) & set(want)):
        a, b = got[sid], want[sid]
        if sorted(a) != sorted(b):
            out.append(f"{sid}: files {sorted(a)} != {sorted(b)}")
        for name in sorted(set(a) & set(b)):
            if a[name] == b[name]:
                continue
            if name.endswith(".parquet"):
                ta, tb = pq.read_table(io.BytesIO(a[name])), pq.read_table(io.BytesIO(b[name]))
                cols = [c for c in ta.column_names if c not in tb.column_names or ta[c] != tb[c]]
                out.append(f"{sid}/{name}: columns {cols} differ" if cols else f"{sid}/{name}: same values, other bytes")
            else:
                out.append(f"{sid}/{name}: {a[name][:300]!r} != {b[name][:300]!r}")
    return out


def datasets(out: str) -> dict[str, dict[str, bytes]]:
    root = storage.join(out, "default")
    return {sid: files(storage.join(root, sid)) for sid in storage.list_dir(root) if not sid.startswith(("_", "."))}


def wait_for(predicate, timeout: float, what: str, proc: CliProcess | None = None) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            _, text = finish(proc)
            pytest.fail(f"the job ended before {what}:\n{text[-4000:]}")
        if time.monotonic() > deadline:
            pytest.fail(f"no {what} within {timeout:.0f} s")
        time.sleep(0.1)


def perception_nodes(cluster: LocalCluster) -> set[str]:
    """Nodes of the perception actors alive now."""
    return {a.node_id for cls in ("DetectStage", "SegmentStage") for a in cluster.actors(cls)}


def node_with_actors(cluster: LocalCluster):
    """The worker node holding the most perception actors now."""
    held = [a.node_id for cls in ("DetectStage", "SegmentStage") for a in cluster.actors(cls)]  # with repeats
    return max(cluster.workers, key=lambda n: held.count(n.node_id))


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def bucket(s3_server) -> str:
    import boto3

    name = f"trackref3d-cluster-{uuid.uuid4().hex[:8]}"
    boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1").create_bucket(Bucket=name)
    return f"s3://{name}"


@pytest.fixture(scope="module")
def cluster(s3_server):
    """The module's cluster; after the module, no raylet or GCS of it is left."""
    c = LocalCluster(workers=2).start()
    try:
        yield c
    finally:
        c.stop()
        left = c.leftovers()
        c.close()
        assert not left, f"processes of the cluster still running: {left}"


@pytest.fixture(scope="module")
def scenes(bucket) -> str:
    """Two small SynthRef scenes on S3 (``<bucket>/scenes/sN``)."""
    prefix = f"{bucket}/scenes"
    for i in range(N_SCENES):
        make_scene(f"{prefix}/s{i}", SceneParams.profile("tiny", seed=20 + i, objects=3, views=N_VIEWS, width=64, height=48))
    return prefix


@pytest.fixture(scope="module")
def reference(scenes, bucket) -> dict[str, dict[str, bytes]]:
    """The scenes labelled by the in-process labeller (no Ray) with the jobs' perception and
    batch size: what every cluster job's datasets must equal, byte for byte but for timings."""
    from cli_runner import run_in_process

    out = f"{bucket}/reference"
    perception = ["--detector", f"simulated?{SLOW}", "--segmenter", f"simulated?{SLOW}", "--batch-size", str(BATCH)]
    for i in range(N_SCENES):
        r = run_in_process("label", "--scene", f"{scenes}/s{i}", "--out", out, "--in-process", *perception)
        assert r.returncode == 0, r.stderr
    return datasets(out)


@pytest.fixture(scope="module")
def late_node_lost(cluster, scenes, bucket, tmp_path_factory) -> dict:
    """A label job submitted through ``trackref3d serve --ray-address`` (the head's Jobs API) whose
    actors need a resource no node has (as on an autoscaling cluster): they wait while the job runs,
    until a node that has it joins and takes them. Once 8 views are in the cache that node is killed
    (a lost machine, every actor of the job on it) and another such node joins; the job goes on there."""
    from service_fixtures import Service

    out = f"{bucket}/late-node-lost"
    service = Service(tmp_path_factory.mktemp("service") / "state", cluster.dashboard).start()
    joined = replacement = None
    try:
        token = service.token(bucket, name="cluster")
        config = {
            "out": out,
            "detector": f"simulated?{SLOW}",
            "segmenter": f"simulated?{SLOW}",
            "workers": 1,
            "cpus_per_worker": 0.5,
            "batch_size": BATCH,
            "max_active_scenes": 2,
            "perception_resource": LATE_RESOURCE,
        }
        r = service.api("/v1/jobs", "POST", token=token, body={"kind": "label", "inputs": [scenes], "config": config})
        assert r.status == 201, r.body
        job_id = r.json()["id"]
        cache = cache_root(out, "default")

        def running() -> bool:
            job = service.api(f"/v1/jobs/{job_id}", token=token).json()
            if job["state"] in ("succeeded", "failed", "cancelled"):
                logs = service.api(f"/v1/jobs/{job_id}/logs?tail=40", token=token).body.decode()
                pytest.fail(f"the job ended ({job['state']}: {job['error']}) before its node was killed:\n{logs}")
            return job["state"] == "running"

        wait_for(lambda: cluster.actors("DetectStage", "PENDING_CREATION"), JOB_TIMEOUT_S, "pending perception actor")
        waiting = {"running": running(), "placed": perception_nodes(cluster)}
        joined = cluster.add_worker(resources={LATE_RESOURCE: NODE_LATE})
        placed: set[str] = set()

        def perceiving() -> bool:
            placed.update(perception_nodes(cluster))
            return running() and count_entries(cache, "segment") >= 8

        wait_for(perceiving, JOB_TIMEOUT_S, "8 views in the cache")
        cluster.kill(joined)
        replacement = cluster.add_worker(resources={LATE_RESOURCE: NODE_LATE})
        job = service.wait(token, job_id, timeout=JOB_TIMEOUT_S)
        logs = service.api(f"/v1/jobs/{job_id}/logs?tail=60", token=token).body.decode()
    finally:
        service.stop()
        if replacement is not None:
            cluster.kill(replacement)  # the module's other tests run on the two perception nodes
        elif joined is not None and joined in cluster.workers:
            cluster.kill(joined)
    return {
        "out": out,
        "job": job,
        "logs": logs,
        "waiting": waiting,
        "placed": placed,
        "victim": joined.node_id,
        "replacement": replacement.node_id,
        "summary": job_summary(out),
    }


# --------------------------------------------------------------------------- the cluster itself


def test_the_cluster_is_three_nodes_on_loopback_whose_workers_have_their_own_home_and_cwd(cluster):
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    assert len(cluster.alive_nodes()) == 3
    listening = cluster.listening()
    assert listening, "found no listening socket of the cluster's processes"
    assert all(addr.startswith(("127.0.0.1:", "[::ffff:127.0.0.1]:")) for addr, _ in listening), listening
    ray.init(address=cluster.address, logging_level="WARNING")
    try:

        @ray.remote(num_cpus=0.1, resources={PERCEPTION_RESOURCE: 1})
        def where() -> tuple[str, str, str]:
            return ray.get_runtime_context().get_node_id(), os.getcwd(), os.environ["HOME"]

        pinned = [
            where.options(scheduling_strategy=NodeAffinitySchedulingStrategy(n.node_id, soft=False)) for n in cluster.workers
        ]
        got = ray.get([task.remote() for task in pinned])
        head = ray.get_runtime_context().get_node_id()
    finally:
        ray.shutdown()
    for node, (node_id, cwd, home) in zip(cluster.workers, got):
        assert node_id == node.node_id and cwd == home == str(node.home)
    assert head == cluster.cluster.head_node.node_id
    assert os.getcwd() not in {cwd for _, cwd, _ in got}


def test_a_node_that_joins_mid_job_takes_its_work(late_node_lost):
    assert late_node_lost["waiting"] == {"running": True, "placed": set()}  # the job ran, its actors had nowhere to go
    assert late_node_lost["placed"] == {late_node_lost["victim"]}  # then every one of them went to the node that joined
    summary = late_node_lost["summary"]
    assert summary["options"]["perception_resource"] == LATE_RESOURCE
    assert summary["totals"]["published"] == N_SCENES and summary["totals"]["quarantined"] == 0
    assert all(s["computed"] + s["cached"] == N_VIEWS for s in summary["scenes"])


def test_local_paths_are_refused_up_front_on_a_multi_node_cluster(cluster, scenes, bucket, late_node_lost, tmp_path):
    local_out = str(tmp_path / "out")
    rc, text = finish(label(cluster, tmp_path, scenes, local_out))
    assert rc != 0 and "--out" in text and "not reachable from the cluster's workers: use s3:// or a shared filesystem" in text
    assert "Traceback" not in text and not os.path.exists(local_out)
    local_scene = tmp_path / "scenes" / "local"
    make_scene(str(local_scene), SceneParams.profile("tiny", seed=1, objects=2, views=4, width=48, height=36))
    rc, text = finish(
        start_cli(
            cluster, tmp_path, "label-bulk", "--scenes", str(local_scene), "--out", f"{bucket}/refused", "--detector", "simulated"
        )
    )
    assert rc != 0 and "--scenes" in text and "not reachable from the cluster's workers" in text
    assert not storage.exists(f"{bucket}/refused")
    rc, text = finish(
        start_cli(
            cluster,
            tmp_path,
            "train-bulk",
            "--datasets",
            f"{late_node_lost['out']}/default",
            "--out",
            str(tmp_path / "fields"),
            "--epochs",
            "1",
        )
    )
    assert rc != 0 and "--out" in text and "not reachable from the cluster's workers" in text
    assert not (tmp_path / "fields").exists()


def test_a_shared_filesystem_is_accepted_when_the_user_says_so(cluster):
    import ray

    from trackref3d.pipeline.cluster import UnreachablePathError, check_reachable, spans_nodes

    ray.init(address=cluster.address, logging_level="WARNING")
    try:
        assert spans_nodes()
        with pytest.raises(UnreachablePathError, match="not reachable from the cluster's workers"):
            check_reachable({"--out": ["/data/out"]}, shared_filesystem=False)
        check_reachable({"--out": ["/data/out"]}, shared_filesystem=True)
        check_reachable({"--out": ["s3://bucket/out"], "--scenes": ["s3://bucket/scenes/a"]}, shared_filesystem=False)
    finally:
        ray.shutdown()


# --------------------------------------------------------------------------- faults


def test_a_worker_node_killed_mid_job_changes_no_byte(late_node_lost, reference):
    assert late_node_lost["job"]["state"] == "succeeded", (late_node_lost["job"], late_node_lost["logs"])
    summary = late_node_lost["summary"]
    victim, replacement = late_node_lost["victim"], late_node_lost["replacement"]
    restarted = [r for r in summary["retries"] if r["kind"] == "actor restarted"]
    assert restarted and all(r["from"][0] == victim and r["to"][0] == replacement for r in restarted), summary["retries"]
    assert not differences(datasets(late_node_lost["out"]), reference)


def test_a_label_job_submitted_through_the_service_survives_a_worker_node_loss(late_node_lost):
    job = late_node_lost["job"]
    assert job["state"] == "succeeded" and job["error"] is None, (job, late_node_lost["logs"])
    assert job["progress"]["scenes_done"] == N_SCENES and job["progress"]["views_done"] == N_SCENES * N_VIEWS
    assert "restarted" in late_node_lost["logs"]  # the driver's log says which actor came back where


def test_train_bulk_with_a_node_killed_trains_every_field_once(cluster, late_node_lost, reference, bucket, tmp_path):
    from ray.util.state import list_tasks

    from trackref3d.field.checkpoint import load_checkpoint

    out = f"{bucket}/fields"
    proc = start_cli(
        cluster,
        tmp_path,
        "train-bulk",
        "--datasets",
        f"{late_node_lost['out']}/default",
        "--out",
        out,
        "--epochs",
        "2",
        "--retries",
        "2",
    )
    workers = {n.node_id: n for n in cluster.workers}

    def running_on_a_worker():
        tasks = list_tasks(address=cluster.dashboard, filters=[("name", "=", "train_one"), ("state", "=", "RUNNING")])
        return [t.node_id for t in tasks if t.node_id in workers]

    wait_for(running_on_a_worker, 120, "training task on a worker node", proc)
    victim = workers[running_on_a_worker()[0]]
    cluster.kill(victim)
    rc, text = finish(proc)
    assert rc == 0, text[-4000:]
    summary = storage.read_json(storage.join(out, "_jobs", storage.list_dir(storage.join(out, "_jobs"))[-1]))
    ids = [f["scene_id"] for f in summary["fields"]]
    assert sorted(ids) == sorted(reference) and len(set(ids)) == len(ids)
    assert all(f["status"] == "published" for f in summary["fields"]), summary["fields"]
    for sid in ids:  # each a complete checkpoint, and nothing else beside it (no staging, no partial file)
        assert storage.list_dir(storage.join(out, sid)) == ["field.pt", "field.pt._SUCCESS", "field.pt.manifest.json"]
        assert float(load_checkpoint(storage.join(out, sid, "field.pt"))["epoch"]) == 2.0
    cluster.add_worker()


def test_a_head_restart_mid_job_loses_the_job_and_resubmitting_recomputes_only_missing_views(
    cluster, scenes, bucket, reference, tmp_path
):
    out = f"{bucket}/head-restart"
    cache = cache_root(out, "default")
    proc = label(cluster, tmp_path, scenes, out)
    wait_for(lambda: count_entries(cache, "segment") >= 12, 120, "12 views in the cache", proc)
    cluster.kill_head()
    rc, text = finish(proc, timeout=120)
    assert rc != 0, text[-4000:]  # the driver loses its cluster: the job is reported failed
    cluster.restart()  # kills what is left of the old nodes: nothing writes to the cache any more
    kept = count_entries(cache, "segment")
    assert 12 <= kept < N_SCENES * N_VIEWS
    left = job_summary(out)
    assert left["state"] == "running"  # the last snapshot: the job never finished
    published = sum(1 for _ in datasets(out))
    rc, text = finish(label(cluster, tmp_path, scenes, out))
    assert rc == 0, text[-4000:]
    assert job_summary(out)["retries"] == []  # an uninterrupted job: nothing failed, nothing was tried again
    t = job_summary(out)["totals"]
    done_before = sum(s["views"] for s in job_summary(out)["scenes"] if s["status"] == "skipped")
    assert t["published"] + t["skipped"] == N_SCENES and t["skipped"] == published
    assert t["cached"] + done_before == kept and t["computed"] == N_SCENES * N_VIEWS - kept
    assert count_entries(cache, "segment") == N_SCENES * N_VIEWS
    assert not differences(datasets(out), reference)


# --------------------------------------------------------------------------- soak


#: The soak's perception: 0.5 s a view, so that its scenes' 32 views keep the actors busy for about 15 s
#: after their first answer, room for four kills 1.5-3 s apart while they work.
SOAK_SLOW, SOAK_KILLS = "latency=0.5", 4


@pytest.mark.timeout(1200)
@pytest.mark.skipif(
    os.environ.get("CI") != "true" and os.environ.get("TRACKREF3D_SOAK") != "1",
    reason="the soak takes minutes on two cores: it runs in CI (CI=true) or with TRACKREF3D_SOAK=1",
)
def test_soak_random_actor_kills_lose_and_duplicate_nothing(cluster, scenes, bucket, tmp_path):
    import signal

    out = f"{bucket}/soak"
    slow = ["--detector", f"simulated?{SOAK_SLOW}", "--segmenter", f"simulated?{SOAK_SLOW}"]  # the last value counts
    proc = label(cluster, tmp_path, scenes, out, *slow, "--actor-restarts", str(SOAK_KILLS + 2))
    # The kills start once the actors answer (a kill before an actor's first answer shows no restart).
    wait_for(lambda: count_entries(cache_root(out, "default"), "segment") >= 1, JOB_TIMEOUT_S, "a view in the cache", proc)
    rng = random.Random(0)
    kills = 0
    while proc.poll() is None and kills < SOAK_KILLS:
        time.sleep(rng.uniform(1.5, 3.0))
        alive = [a for cls in ("DetectStage", "SegmentStage") for a in cluster.actors(cls)]
        if alive and proc.poll() is None:
            victim = rng.choice(alive)
            try:
                os.kill(int(victim.pid), signal.SIGKILL)
                kills += 1
            except ProcessLookupError:
                pass
    rc, text = finish(proc, timeout=600)
    assert rc == 0, text[-4000:]
    assert kills >= 3, f"only {kills} actors were killed before the job ended"
    summary = job_summary(out)
    assert summary["totals"]["published"] == N_SCENES and summary["totals"]["quarantined"] == 0
    assert [s["status"] for s in summary["scenes"]] == ["published"] * N_SCENES
    assert all(s["computed"] + s["cached"] == N_VIEWS for s in summary["scenes"])
    from trackref3d.dataset import read_dataset

    for s in summary["scenes"]:  # every view once in every dataset
        ds = read_dataset(s["dataset_uri"])
        ids = [v.view_id for v in ds.views]
        assert len(ids) == len(set(ids)) == N_VIEWS and not ds.quarantined
        assert {m.view_id for m in ds.masks} <= set(ids)
    # Each dataset published once: one folder per scene, no staging prefix left by a second writer.
    assert sorted(n for n in storage.list_dir(f"{out}/default") if not n.startswith("_")) == sorted(
        s["scene_id"] for s in summary["scenes"]
    )
    assert any(r["kind"] == "actor restarted" for r in summary["retries"])
    assert count_entries(cache_root(out, "default"), "segment") == N_SCENES * N_VIEWS
