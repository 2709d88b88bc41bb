"""Shared fixtures: a real S3 HTTP endpoint (moto_server on 127.0.0.1) for the ``s3`` tests."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from services.local_ray import HOST, free_port, local_ray  # HOST: only ever loopback

MOTO_START_TIMEOUT_S = 30.0


def _port_answers(port: int) -> bool:
    try:
        with socket.create_connection((HOST, port), timeout=0.5):
            return True
    except OSError:
        return False


def _log_tail(path: Path, limit: int = 4000) -> str:
    try:
        return path.read_text(errors="replace")[-limit:]
    except OSError as exc:
        return f"(cannot read {path}: {exc})"


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@pytest.fixture(scope="session")
def s3_server() -> Iterator[str]:
    """Start ``moto_server`` on a free 127.0.0.1 port; yield its endpoint URL.

    For the whole session the AWS test credentials and ``TRACKREF3D_S3_ENDPOINT_URL``
    point at it; they are restored, and the server stopped by its PID, on teardown.
    """
    exe = Path(sys.executable).parent / "moto_server"
    if not exe.is_file():
        pytest.fail(f"moto_server not found next to {sys.executable} (install moto[server])")
    port = free_port()
    endpoint = f"http://{HOST}:{port}"
    log_fd, log_name = tempfile.mkstemp(prefix="moto-server-", suffix=".log")
    log_path = Path(log_name)
    with os.fdopen(log_fd, "wb") as log:
        proc = subprocess.Popen(
            [str(exe), "-H", HOST, "-p", str(port)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
    try:
        deadline = time.monotonic() + MOTO_START_TIMEOUT_S
        while not _port_answers(port):
            if proc.poll() is not None:
                pytest.fail(
                    f"moto_server exited with code {proc.returncode} before answering on "
                    f"{endpoint}; log {log_path}:\n{_log_tail(log_path)}"
                )
            if time.monotonic() > deadline:
                pytest.fail(
                    f"moto_server did not answer on {endpoint} within {MOTO_START_TIMEOUT_S:.0f} s; "
                    f"log {log_path}:\n{_log_tail(log_path)}"
                )
            time.sleep(0.1)
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("AWS_ACCESS_KEY_ID", "testing")
            mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
            mp.setenv("AWS_DEFAULT_REGION", "us-east-1")
            mp.delenv("AWS_SESSION_TOKEN", raising=False)
            mp.delenv("AWS_PROFILE", raising=False)
            mp.setenv("TRACKREF3D_S3_ENDPOINT_URL", endpoint)
            yield endpoint
    finally:
        _stop(proc)
        log_path.unlink(missing_ok=True)


@pytest.fixture
def s3_bucket(s3_server: str) -> Iterator[str]:
    """A fresh, uniquely named bucket on the moto server; yields ``s3://<bucket>``.

    The name contains "bucket" on purpose: errors for a missing *key* must not be
    reported as a missing bucket just because the path says "bucket".
    """
    import boto3

    name = f"trackref3d-bucket-{uuid.uuid4().hex[:12]}"
    client = boto3.client("s3", endpoint_url=s3_server, region_name="us-east-1")
    client.create_bucket(Bucket=name)
    yield f"s3://{name}"


@pytest.fixture(scope="session")
def synthref_scene(tmp_path_factory) -> str:
    """One SynthRef scene at the benchmark size (seed 0, 6 objects, 48 views, 160x120),
    generated once per test session (~30 s on 2 cores) and shared, read-only, by the tests."""
    from trackref3d.synth.generate import SceneParams, make_scene

    out = str(tmp_path_factory.mktemp("synthref") / "seed0")
    make_scene(out, SceneParams(seed=0, objects=6, views=48, width=160, height=120))
    return out


RAY_START_TIMEOUT_S = 90.0


class RayHead:
    """A running ``ray start --head`` on 127.0.0.1: its GCS ``address``, ``dashboard`` URL and a
    ``JobSubmissionClient`` (``client``)."""

    def __init__(self, address: str, dashboard: str, temp_dir: str):
        from ray.job_submission import JobSubmissionClient

        self.address, self.dashboard, self.temp_dir = address, dashboard, temp_dir
        self.client = JobSubmissionClient(dashboard)

    def wait(self, job_id: str, timeout: float = 300.0, until=("SUCCEEDED", "FAILED", "STOPPED")) -> str:
        deadline = time.monotonic() + timeout
        while True:
            status = str(self.client.get_job_status(job_id).value)
            if status in until:
                return status
            if time.monotonic() > deadline:
                self.client.stop_job(job_id)
                pytest.fail(
                    f"job {job_id} still {status} after {timeout:.0f} s; logs:\n{self.client.get_job_logs(job_id)[-4000:]}"
                )
            time.sleep(0.25)

    def actors(self, class_name: str, state: str = "ALIVE") -> list:
        from ray.util.state import list_actors

        return list_actors(address=self.dashboard, filters=[("class_name", "=", class_name), ("state", "=", state)])


@pytest.fixture(scope="session")
def ray_head(s3_server: str, tmp_path_factory) -> Iterator[RayHead]:
    """A real Ray head (``ray start --head --block``) on 127.0.0.1 with the dashboard (the Jobs API),
    6 logical CPUs (2 workers x 2 pools + scene tasks) and a 1 GB object store; its processes inherit the S3 settings of ``s3_server``.
    Stopped by its PID (SIGTERM to ``ray start --block`` stops every process it started)."""
    env = {"OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    with local_ray(6, object_store_memory=1_000_000_000, env=env, timeout=RAY_START_TIMEOUT_S) as ray:
        yield RayHead(ray["address"], ray["dashboard"], ray["temp_dir"])


# The job service's fixtures (``labelled_service``) serve several test modules.
from service_fixtures import labelled_service  # noqa: E402, F401
