"""A multi-node Ray cluster on one machine for the tests: :class:`LocalCluster`.

``ray start --address`` refuses a second node while ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` (the
variable that keeps Ray on 127.0.0.1), so the nodes are started with Ray's own test utility,
:class:`ray.cluster_utils.Cluster`: a head with the dashboard (the Jobs API) and no ``perception``
resource, then worker nodes with ``perception`` capacity, all with ``node_ip_address=127.0.0.1``.

Each worker node's processes (its raylet and every Ray worker it forks) get a folder of their own
as working directory and ``HOME``: ``HOME`` through ``add_node(env_vars=...)`` (Ray's
``RayParams.env_vars``, the raylet's environment, which its workers inherit), the working directory
by starting the node from that folder (a raylet inherits the starting process's working directory
and its workers inherit the raylet's; ``add_node`` has no option for it). A path relative to the
driver's working directory, or under its ``HOME``, is then not what a worker reads.

Every process of every node is stopped at the end; :meth:`LocalCluster.leftovers` says which of
them, if any, still run.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

from trackref3d.pipeline.options import PERCEPTION_RESOURCE

from conftest import HOST, free_port

if TYPE_CHECKING:
    from ray.cluster_utils import Cluster

#: CPUs of each worker node (logical: the tests' perception is mostly sleeping) and its ``perception``
#: capacity: one node alone holds every actor of a job of 2 workers x 2 pools.
NODE_CPUS = 4
NODE_PERCEPTION = 4
NODE_OBJECT_STORE = 150 * 1024 * 1024
#: Seconds a raylet or driver keeps trying to reach a GCS that is gone before it exits.
GCS_RECONNECT_TIMEOUT_S = 5
#: No idle workers started ahead of tasks (each costs an interpreter start on the tests' two cores).
#: The GCS checks each raylet every second (Ray's default is every 3 s): a killed node is declared dead
#: after five failed checks, about 5 s instead of 15 s, so the tests that kill a node wait less. A
#: check fails on an error or after Ray's 10 s timeout, so a slow but live raylet is not declared dead.
SYSTEM_CONFIG = {
    "gcs_rpc_server_reconnect_timeout_s": GCS_RECONNECT_TIMEOUT_S,
    "enable_worker_prestart": False,
    "prestart_worker_first_driver": False,
    "health_check_period_ms": 1000,
}


@contextlib.contextmanager
def _working_directory(path: Path):
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


class LocalCluster:
    """A head and ``workers`` worker nodes on 127.0.0.1 (see the module docstring).

    Attributes:
        base: a short folder under /tmp holding Ray's temp dir and every worker node's own folder.
        address: the GCS address (``127.0.0.1:PORT``) to pass as ``--ray-address``.
        dashboard: the Jobs API and state API URL (``http://127.0.0.1:PORT``).
        workers: the worker nodes now alive (``ray._private.node.Node``), in the order added.
    """

    def __init__(self, workers: int = 2, *, head_cpus: int = 1):
        self.base = Path(tempfile.mkdtemp(prefix="rc-", dir="/tmp"))  # short: Ray's unix sockets live there
        self.n_workers, self.head_cpus = workers, head_cpus
        self.cluster: Cluster | None = None
        self.workers: list = []
        self._nodes_started = 0
        self._pids: set[int] = set()
        self.address = self.dashboard = ""
        self._address_file: Path | None = None

    # -- starting and stopping

    def start(self) -> LocalCluster:
        from ray._private import ray_constants
        from ray._private.utils import get_ray_address_file
        from ray.cluster_utils import Cluster

        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # read by every node's processes at start
        if os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] != "0":
            raise RuntimeError("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER must be 0: it keeps every Ray listener on 127.0.0.1")
        ray_constants.ENABLE_RAY_CLUSTER = False  # as trackref3d.pipeline.cluster.connect: the constant Ray read at import
        os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
        # Fresh ports each start: a restarted head must not wait for ports its killed processes held
        # (with Ray's default agent port the new head's Jobs API answers "No available agent").
        dash = free_port()
        head = {
            "num_cpus": self.head_cpus,
            "node_ip_address": HOST,
            "include_dashboard": True,
            "dashboard_host": HOST,
            "dashboard_port": dash,
            "dashboard_agent_listen_port": free_port(),
            "object_store_memory": 300 * 1024 * 1024,
            "temp_dir": str(self.base / "ray"),
            "_system_config": SYSTEM_CONFIG,
        }
        # Ray's Cluster records the head's address in the default temp dir (/tmp/ray/ray_current_cluster)
        # whatever ``temp_dir`` says, and fails where that folder does not exist (a machine that has not
        # run Ray yet).
        self._address_file = Path(get_ray_address_file(None))
        self._address_file.parent.mkdir(parents=True, exist_ok=True)
        self.cluster = Cluster(initialize_head=True, head_node_args=head, enable_token_auth=False)
        self._remember(self.cluster.head_node)
        self.address, self.dashboard = self.cluster.address, f"http://{HOST}:{dash}"
        self._wait_dashboard()
        for _ in range(self.n_workers):
            self.add_worker()
        return self

    def add_worker(self, resources: dict | None = None, cpus: int = NODE_CPUS):
        """Start a worker node (``perception`` capacity by default) from a folder of its own; returns it."""
        self._nodes_started += 1
        home = self.base / f"node{self._nodes_started}"
        home.mkdir()
        env = {"HOME": str(home), "OMP_NUM_THREADS": "1"}
        assert self.cluster is not None, "start() first"
        with _working_directory(home):
            node = self.cluster.add_node(
                num_cpus=cpus,
                resources=resources or {PERCEPTION_RESOURCE: NODE_PERCEPTION},
                node_ip_address=HOST,
                object_store_memory=NODE_OBJECT_STORE,
                env_vars=env,
            )
        node.home = home
        self._remember(node)
        self.workers.append(node)
        return node

    def kill(self, node) -> None:
        """Kill every process of a worker node at once (SIGKILL: a lost machine, not a drained one)."""
        assert self.cluster is not None, "start() first"
        self.cluster.remove_node(node, allow_graceful=False)
        self.workers.remove(node)

    def kill_head(self) -> None:
        """Kill the head's processes (GCS, its raylet, the dashboard) at once."""
        assert self.cluster is not None, "start() first"
        self.cluster.remove_node(self.cluster.head_node, allow_graceful=False)

    def restart(self) -> LocalCluster:
        """Everything gone (what is left of the old nodes killed), then a new head and worker nodes."""
        self.stop()
        self.workers = []
        return self.start()

    def stop(self) -> None:
        if self.cluster is None:
            return
        for node in list(self.workers):
            with contextlib.suppress(Exception):
                self.cluster.remove_node(node, allow_graceful=False)
        self.workers = []
        if self.cluster.head_node is not None:
            with contextlib.suppress(Exception):
                self.cluster.remove_node(self.cluster.head_node, allow_graceful=False)
        with contextlib.suppress(Exception):
            self.cluster.shutdown()
        self.cluster = None
        # A stopped cluster's address left there would be what a later ``ray.init()`` connects to.
        with contextlib.suppress(OSError):
            if self._address_file is not None and self._address_file.read_text() == self.address:
                self._address_file.unlink()

    def close(self) -> None:
        """Stop every node and remove the folders (call :meth:`leftovers` before, to check)."""
        self.stop()
        shutil.rmtree(self.base, ignore_errors=True)

    # -- looking at it

    def _remember(self, node) -> None:
        for infos in node.all_processes.values():
            for info in infos:
                self._pids.add(info.process.pid)

    def leftovers(self, timeout: float = 20.0) -> list[str]:
        """Processes of this cluster still running: every Ray process it started (by PID), and any
        process whose command line names its folder (raylets, the GCS, agents, workers a raylet forked)."""
        deadline = time.monotonic() + timeout
        while True:
            alive = [pid for pid in self._pids if _running(pid)]
            ps = subprocess.run(["ps", "-eo", "pid=,args="], capture_output=True, text=True).stdout.splitlines()
            mine = [line.strip() for line in ps if str(self.base) in line]
            if (not alive and not mine) or time.monotonic() > deadline:
                return [f"pid {p}" for p in alive] + mine
            time.sleep(0.5)

    def _wait_dashboard(self, timeout: float = 60.0) -> None:
        import urllib.request

        deadline = time.monotonic() + timeout
        while True:
            try:
                urllib.request.urlopen(f"{self.dashboard}/api/version", timeout=1)
                return
            except Exception as exc:  # noqa: BLE001 - not up yet
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the head's dashboard did not answer on {self.dashboard} within {timeout:.0f} s") from exc
                time.sleep(0.3)

    def actors(self, class_name: str, state: str = "ALIVE") -> list:
        from ray.util.state import list_actors

        return list_actors(address=self.dashboard, filters=[("class_name", "=", class_name), ("state", "=", state)])

    def alive_nodes(self) -> list[str]:
        from ray.util.state import list_nodes

        return [n.node_id for n in list_nodes(address=self.dashboard, filters=[("state", "=", "ALIVE")])]

    def listening(self) -> list[tuple[str, str]]:
        """(local address, process) of every TCP socket this cluster's processes listen on."""
        out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True).stdout.splitlines()
        pids = self._pids | _children(self._pids)
        found = []
        for line in out:
            cols = line.split()
            users = cols[-1] if cols and cols[-1].startswith("users:") else ""
            if any(f"pid={pid}," in users for pid in pids):
                found.append((cols[3], users))
        return found


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ", 1)[1][0] != "Z"  # a zombie has exited
    except (OSError, IndexError):
        return False


def _children(pids: set[int]) -> set[int]:
    """Every descendant of ``pids`` (Ray workers are the raylets' children)."""
    ps = subprocess.run(["ps", "-eo", "pid=,ppid="], capture_output=True, text=True).stdout.split()
    parent = {int(ps[i]): int(ps[i + 1]) for i in range(0, len(ps) - 1, 2)}
    found, frontier = set(), set(pids)
    while frontier:
        frontier = {p for p, pp in parent.items() if pp in frontier and p not in found}
        found |= frontier
    return found
