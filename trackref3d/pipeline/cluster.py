"""Connecting to Ray: a cluster's address, the job's own cluster, or a local one on 127.0.0.1.

:func:`connect` is the only place the pipeline calls ``ray.init``. Without an address (and outside
a Ray job) it starts a local Ray restricted to the loopback interface: ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``
makes every Ray listener (GCS, raylets, object manager) bind 127.0.0.1 and the dashboard is told
``127.0.0.1`` too; by default Ray would advertise the machine's external address. A local Ray
keeps its workers' output in its session logs (``/tmp/ray/session_latest/logs``) rather than
printing it beside the command's own lines; on a cluster it goes to the job's log as usual.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator, Mapping, Sequence

from trackref3d import storage
from trackref3d.errors import ConfigError

LOOPBACK = "127.0.0.1"
#: What keeps a local Ray on the loopback interface (see ../shared/docs/ENV-NOTES.md, "Ray on one machine").
LOOPBACK_ENV = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
#: Environment every worker process gets: offline model loading, no progress bars in logs.
WORKER_ENV = {
    "HF_HUB_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "HF_HUB_DISABLE_PROGRESS_BARS": "1",
    "TOKENIZERS_PARALLELISM": "false",
}


def _worker_env() -> dict[str, str]:
    env = dict(WORKER_ENV)
    # The S3 endpoint travels with the job so that actors on other nodes reach the same storage.
    # Credentials do not: runtime_env variables show in the dashboard and the job's info. A local
    # Ray's workers inherit this process's environment; a cluster's nodes get their own (a secret).
    for name in ("TRACKREF3D_S3_ENDPOINT_URL", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3", "AWS_DEFAULT_REGION", "AWS_REGION"):
        if os.environ.get(name):
            env[name] = os.environ[name]
    return env


@contextlib.contextmanager
def connect(address: str | None = None, *, num_cpus: int | None = None, object_store_memory: int | None = None) -> Iterator[dict]:
    """Ray, connected for the duration of the block; yields ``{"address", "started", "resources"}``.

    Args:
        address: a cluster (``"auto"``, ``"127.0.0.1:6379"``, ``"ray://head:10001"``). None: the cluster
            of the Ray job this runs in (``RAY_ADDRESS``), else a new local Ray on 127.0.0.1 that is shut
            down on exit.
        num_cpus: CPUs of a local Ray (default: the machine's).
        object_store_memory: bytes of a local Ray's object store (default: Ray's, which reserves
            about 30% of memory in /dev/shm).

    Already connected (``ray.is_initialized()``): the block uses that connection and leaves it open.
    """
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address is None:
        # Before Ray is imported: it reads the variable at import time.
        for key, value in LOOPBACK_ENV.items():
            os.environ.setdefault(key, value)
    import ray

    if ray.is_initialized():  # a caller (a test, a service) owns the connection
        yield {"address": ray.get_runtime_context().gcs_address, "started": False, "resources": ray.cluster_resources()}
        return
    runtime_env = {"env_vars": _worker_env()}
    if address is None:
        # Ray may have been imported before this call (by the caller): its constant, read when Ray
        # picks the node address, must say the same as the variable its child processes inherit.
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0"
        if os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER") != "0":
            raise ConfigError(
                "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER",
                "is set to something other than 0, which would make a local Ray listen on the machine's external address",
            )
        # "local": a Ray of this process's own, even where `ray start` left a cluster whose address
        # Ray would otherwise pick up (and then refuse num_cpus for).
        ray.init(
            address="local",
            num_cpus=num_cpus,
            object_store_memory=object_store_memory,
            include_dashboard=False,
            dashboard_host=LOOPBACK,
            runtime_env=runtime_env,
            logging_level=logging.WARNING,
            log_to_driver=False,
        )
        started = True
    else:  # an existing cluster: this process only connects (and disconnects at the end)
        try:
            ray.init(address=address, runtime_env=runtime_env, logging_level=logging.WARNING)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise ConfigError("--ray-address", f"cannot connect to Ray at {address!r}: {exc}") from exc
        started = False
    try:
        yield {"address": ray.get_runtime_context().gcs_address, "started": started, "resources": ray.cluster_resources()}
    finally:
        ray.shutdown()  # stops a local Ray started here; only disconnects from a cluster


class UnreachablePathError(ConfigError):
    """A path only this machine can read, given to a job whose tasks run on other machines."""


def spans_nodes() -> bool:
    """True when the connected cluster may run a job's tasks on another machine than this process's:
    it has more than one alive node, or its only node offers no CPU (a head that leaves the work to
    nodes an autoscaler adds, as ``deploy/`` configures it)."""
    import ray

    nodes = [n for n in ray.nodes() if n.get("Alive")]
    return len(nodes) > 1 or (len(nodes) == 1 and not nodes[0].get("Resources", {}).get("CPU"))


def check_reachable(uris: Mapping[str, Sequence[str]], *, shared_filesystem: bool) -> None:
    """UnreachablePathError for the first local (or in-memory) URI of ``uris`` (by the flag that gave
    it) when the connected cluster spans nodes (:func:`spans_nodes`) and ``shared_filesystem`` is not
    set: a worker on another node would not find it, or would write where nobody reads."""
    if shared_filesystem or not spans_nodes():
        return
    for flag, values in uris.items():
        for uri in values:
            if storage.scheme(uri) in ("file", "memory"):
                raise UnreachablePathError(
                    flag,
                    f"{uri} is not reachable from the cluster's workers: use s3:// or a shared filesystem "
                    "(--shared-filesystem when every node mounts it at the same path)",
                )
