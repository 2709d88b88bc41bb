"""The job service as tests meet it: ``trackref3d serve`` in a subprocess on 127.0.0.1 (stopped by
its PID), tokens made with ``trackref3d token create``, and a small JSON client on urllib.

``labelled_service`` (session) runs the whole flow once through the API on the ``ray_head``
cluster (a label job on a SynthRef scene, then a train job on its dataset) and is shared by the
API tests and the dashboard test.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from conftest import HOST, free_port

CLI = [sys.executable, "-m", "trackref3d.cli"]
START_TIMEOUT_S = 60.0


def service_env(home: Path) -> dict:
    env = {
        **os.environ,
        "TRACKREF3D_HOME": str(home),
        "OMP_NUM_THREADS": "1",
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
        "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0",
    }
    env.pop("RAY_ADDRESS", None)
    return env


@dataclass
class Reply:
    status: int
    headers: dict
    body: bytes

    def json(self):
        return json.loads(self.body)

    @property
    def error(self) -> dict:
        return self.json()["error"]


def call(
    url: str,
    method: str = "GET",
    *,
    token: str | None = None,
    body=None,
    data: bytes | None = None,
    headers: dict | None = None,
    timeout: float = 60.0,
) -> Reply:
    """One HTTP request; any status comes back as a Reply (no exception for 4xx/5xx)."""
    hdrs = dict(headers or {})
    if token is not None:
        hdrs["Authorization"] = f"Bearer {token}"
    if body is not None:
        data = json.dumps(body).encode()
        hdrs.setdefault("Content-Type", "application/json")
    req = urllib.request.Request(url, data=data, method=method, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return Reply(r.status, dict(r.headers), r.read())
    except urllib.error.HTTPError as e:
        return Reply(e.code, dict(e.headers), e.read())


class Service:
    """``trackref3d serve`` on a free loopback port with its records in ``home/service.db``."""

    def __init__(self, home: Path, ray_dashboard: str, *, max_running_jobs: int = 2, max_body_bytes: int | None = None):
        self.home, self.ray_dashboard = Path(home), ray_dashboard
        self.home.mkdir(parents=True, exist_ok=True)
        self.database = f"sqlite:///{self.home / 'service.db'}"
        self.max_running_jobs, self.max_body_bytes = max_running_jobs, max_body_bytes
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self.starts = 0

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}"

    def start(self) -> Service:
        self.port = free_port()
        args = [
            *CLI,
            "serve",
            "--port",
            str(self.port),
            "--database",
            self.database,
            "--ray-address",
            self.ray_dashboard,
            "--max-running-jobs",
            str(self.max_running_jobs),
            "--job-python",
            sys.executable,
            "--log-level",
            "warning",
        ]
        if self.max_body_bytes:
            args += ["--max-body-bytes", str(self.max_body_bytes)]
        self.starts += 1
        self.log = self.home / f"serve-{self.starts}.log"
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(
                args, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=service_env(self.home)
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"trackref3d serve exited with {self.proc.returncode}:\n{self.log.read_text()[-4000:]}")
            try:
                if call(f"{self.url}/v1/health", timeout=2).status == 200:
                    return self
            except OSError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                pytest.fail(f"the service did not answer within {START_TIMEOUT_S:.0f} s:\n{self.log.read_text()[-4000:]}")
            time.sleep(0.25)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.proc = None

    def token(self, *prefixes: str, read_only: tuple[str, ...] = (), name: str | None = None) -> str:
        """A new token from ``trackref3d token create`` (its stdout is the secret, and only that)."""
        args = [*CLI, "token", "create", "--database", self.database]
        for p in prefixes:
            args += ["--prefix", p]
        for p in read_only:
            args += ["--read-prefix", p]
        if name:
            args += ["--name", name]
        r = subprocess.run(args, capture_output=True, text=True, timeout=120, env=service_env(self.home))
        assert r.returncode == 0, r.stderr
        secret = r.stdout.strip()
        assert secret.startswith("tr3d_") and "\n" not in secret, r.stdout
        return secret

    def api(self, path: str, method: str = "GET", **kw) -> Reply:
        return call(f"{self.url}{path}", method, **kw)

    def wait(self, token: str, job_id: str, timeout: float = 300.0, seen: list | None = None) -> dict:
        """Poll ``GET /v1/jobs/{id}`` until the job is final; ``seen`` collects every reply."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.api(f"/v1/jobs/{job_id}", token=token).json()
            if seen is not None:
                seen.append(job)
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if time.monotonic() > deadline:
                logs = self.api(f"/v1/jobs/{job_id}/logs?tail=60", token=token).body.decode()
                pytest.fail(f"job {job_id} still {job['state']} after {timeout:.0f} s:\n{logs}")
            time.sleep(0.5)


@dataclass
class LabelledService:
    """A service whose dataset ``dataset`` holds the labelled scene ``scene`` and its trained field."""

    service: Service
    token: str
    root: Path
    scene_dir: Path
    dataset: str
    scene: str
    field_id: str
    view: str
    label_job: dict
    train_job: dict
    label_polls: list = field(default_factory=list)

    @property
    def url(self) -> str:
        return self.service.url


@pytest.fixture(scope="session")
def labelled_service(ray_head, tmp_path_factory):
    """Label a 12-view SynthRef scene and train its field, both submitted through the API."""
    from trackref3d.synth.generate import SceneParams, make_scene

    root = tmp_path_factory.mktemp("service-data")
    scene_dir = root / "scenes" / "kitchen"
    make_scene(str(scene_dir), SceneParams.profile("tiny", seed=0, objects=4, views=12, width=96, height=72))
    service = Service(root / "state", ray_head.dashboard).start()
    try:
        token = service.token(str(root), name="tests")
        polls: list = []
        r = service.api(
            "/v1/jobs",
            "POST",
            token=token,
            body={
                "kind": "label",
                "inputs": [str(scene_dir)],
                "idempotency_key": "label-kitchen",
                "config": {
                    "out": str(root / "datasets"),
                    "dataset": "kitchen-ds",
                    "detector": "simulated",
                    "segmenter": "simulated?latency=0.25",
                },
            },
        )
        assert r.status == 201, r.body
        label_job = service.wait(token, r.json()["id"], seen=polls)
        assert label_job["state"] == "succeeded", label_job
        r = service.api(
            "/v1/jobs",
            "POST",
            token=token,
            body={
                "kind": "train",
                "inputs": [str(root / "datasets" / "kitchen-ds")],
                "config": {"epochs": 6},
            },
        )
        assert r.status == 201, r.body
        train_job = service.wait(token, r.json()["id"])
        assert train_job["state"] == "succeeded", train_job
        yield LabelledService(
            service, token, root, scene_dir, "kitchen-ds", "kitchen", "kitchen-ds:kitchen", "0003", label_job, train_job, polls
        )
    finally:
        service.stop()
