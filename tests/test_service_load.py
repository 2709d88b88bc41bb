"""200 concurrent submissions on loopback (a bounded client loop): each makes exactly one job, retries
with the same idempotency key make none, status requests are answered meanwhile, and every record
survives a restart of the service."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

from service_fixtures import Service, call

SUBMISSIONS, RETRIES, CLIENTS = 200, 50, 16


def test_concurrent_submissions_make_one_job_each_and_survive_a_restart(ray_head, tmp_path):
    scene = tmp_path / "data" / "scenes" / "s0"
    scene.mkdir(parents=True)
    service = Service(tmp_path / "state", ray_head.dashboard, max_running_jobs=0).start()  # jobs stay queued
    try:
        token = service.token(str(tmp_path / "data"))

        def body(i: int) -> dict:
            return {
                "kind": "label",
                "inputs": [str(scene)],
                "idempotency_key": f"load-{i}",
                "config": {"out": str(tmp_path / "data" / "out"), "detector": "simulated", "batch_size": 1 + i % 7},
            }

        probe = service.api("/v1/jobs", "POST", token=token, body=body(-1)).json()["id"]
        sends = list(range(SUBMISSIONS)) + list(range(RETRIES))  # the first 50 keys are sent twice
        sends = sends[::2] + sends[1::2]  # retries interleave with first sends
        done = threading.Event()
        probes: list[tuple[int, float, float]] = []  # status, seconds, when done

        def watch() -> None:  # status requests while the submissions pour in (bounded: at most 2000)
            while not done.is_set() and len(probes) < 2000:
                t0 = time.perf_counter()
                a = call(f"{service.url}/v1/jobs/{probe}", token=token, timeout=30).status
                b = call(f"{service.url}/v1/health", timeout=30).status
                probes.append((a if a != 200 else b, time.perf_counter() - t0, time.perf_counter()))
                time.sleep(0.02)

        def submit(i: int) -> tuple[int, int, str, float]:
            t0 = time.perf_counter()
            r = call(f"{service.url}/v1/jobs", "POST", token=token, body=body(i), timeout=120)
            return i, r.status, r.json().get("id", r.body.decode()), time.perf_counter() - t0

        watcher = threading.Thread(target=watch)
        watcher.start()
        t0 = time.perf_counter()
        with ThreadPoolExecutor(CLIENTS) as pool:
            results = list(pool.map(submit, sends))
        finished = time.perf_counter()
        elapsed = finished - t0
        done.set()
        watcher.join(60)

        assert {status for _, status, _, _ in results} <= {200, 201}, [r for r in results if r[1] not in (200, 201)][:3]
        by_key: dict[int, set[str]] = {}
        created: dict[int, int] = {}
        for i, status, job_id, _ in results:
            by_key.setdefault(i, set()).add(job_id)
            created[i] = created.get(i, 0) + (status == 201)
        assert all(len(ids) == 1 for ids in by_key.values())  # a retry got its key's job
        assert set(created.values()) == {1}  # exactly one submission per key made it
        ids = {next(iter(v)) for v in by_key.values()}
        assert len(ids) == SUBMISSIONS and probe not in ids
        # The service answered status requests throughout.
        during = [p for p in probes if p[2] <= finished]
        assert len(during) >= 3 and {p[0] for p in probes} == {200}, probes[:5]
        slowest = max(p[1] for p in probes)
        print(
            f"{len(sends)} submissions from {CLIENTS} clients in {elapsed:.1f} s "
            f"({len(sends) / elapsed:.0f}/s, slowest {max(r[3] for r in results):.2f} s); "
            f"{len(during)} status probes meanwhile, slowest {slowest:.2f} s"
        )
        assert slowest < 10.0
        listed = service.api("/v1/jobs?state=queued&limit=500", token=token).json()
        assert listed["total"] == SUBMISSIONS + 1 and {j["id"] for j in listed["jobs"]} == ids | {probe}
        before = {j["id"]: (j["state"], j["config"]["batch_size"], j["idempotency_key"]) for j in listed["jobs"]}

        service.stop()
        service.start()
        listed = service.api("/v1/jobs?limit=500", token=token).json()
        assert {j["id"]: (j["state"], j["config"]["batch_size"], j["idempotency_key"]) for j in listed["jobs"]} == before
        again = service.api("/v1/jobs", "POST", token=token, body=body(7))
        assert again.status == 200 and again.json()["id"] == next(iter(by_key[7]))  # keys outlive the restart too
    finally:
        service.stop()
