"""A local Ray head for ``trackref3d serve`` when no cluster is given: ``ray start --head --block``
on 127.0.0.1 with the dashboard (Ray's Jobs API), stopped by its PID when the service stops."""

from __future__ import annotations

import contextlib
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

from trackref3d.errors import ConfigError

HOST = "127.0.0.1"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _tail(path: Path, limit: int = 4000) -> str:
    text = path.read_text(errors="replace") if path.exists() else ""
    return text[-limit:]


@contextlib.contextmanager
def local_ray(
    num_cpus: int | None = None, *, object_store_memory: int | None = None, env: dict | None = None, timeout: float = 120.0
) -> Iterator[dict]:
    """Start a Ray head on loopback; yields ``{"address": GCS, "dashboard": Jobs API URL, "temp_dir",
    "log": path}``. ``env`` is added to its environment (its workers inherit it)."""
    exe = Path(sys.executable).parent / "ray"
    if not exe.exists():
        exe = Path(shutil.which("ray") or "ray")
    port, dash, client_port, agent_port = free_port(), free_port(), free_port(), free_port()
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # short: Ray's unix sockets live there
    env = {**os.environ, **(env or {}), "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0", "RAY_USAGE_STATS_ENABLED": "0"}
    env.pop("RAY_ADDRESS", None)
    log_path = Path(temp_dir) / "head.log"
    cmd = [
        str(exe),
        "start",
        "--head",
        "--block",
        f"--port={port}",
        f"--dashboard-port={dash}",
        f"--dashboard-host={HOST}",
        "--include-dashboard=true",
        f"--ray-client-server-port={client_port}",
        f"--dashboard-agent-listen-port={agent_port}",
        f"--temp-dir={temp_dir}",
        "--disable-usage-stats",
    ]
    if num_cpus:
        cmd.append(f"--num-cpus={num_cpus}")
    if object_store_memory:
        cmd.append(f"--object-store-memory={object_store_memory}")
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env)
    try:
        url = f"http://{HOST}:{dash}"
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise ConfigError("ray start", f"exited with code {proc.returncode}:\n{_tail(log_path)}")
            try:
                urllib.request.urlopen(f"{url}/api/version", timeout=1)
                break
            except Exception as exc:  # noqa: BLE001 - 401 (token auth) also means it answers
                if getattr(exc, "code", None) in (401, 403):
                    break
            if time.monotonic() > deadline:
                raise ConfigError("ray start", f"the Ray dashboard did not answer within {timeout:.0f} s:\n{_tail(log_path)}")
            time.sleep(0.5)
        yield {"address": f"{HOST}:{port}", "dashboard": url, "temp_dir": temp_dir, "log": str(log_path)}
    finally:
        if proc.poll() is None:
            proc.terminate()  # `ray start --block` stops every process it started
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
