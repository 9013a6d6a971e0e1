"""A multi-node Ray cluster on this machine, for tests, benchmarks and trying the cluster backend.

Each node is a real ``ray start --block`` process on its own loopback address (127.0.0.2 for
the head, 127.0.0.3, ... for the others), with its own resources and temp folder, exactly as
``ray start`` runs on separate VMs, so that placement over nodes and the loss of a node can be
exercised without VMs. (Ray replaces 127.0.0.1 by the machine's outward address; other loopback
addresses it takes as given, which keeps all traffic on the loopback interface.)

Every node runs in a session of its own: stopping or killing a node ends exactly the processes
that node started, never another Ray on the same machine (unlike ``ray stop``).

Ray's servers (GCS, raylet, workers) listen on every interface whatever ``--node-ip-address``
says; Ray 2.61 has no option to bind them to one address. Where this process may make network
namespaces (root), the clusters therefore run in one namespace of their own, holding only a
loopback interface and shared by every cluster of this process: nothing of them is reachable
from outside or listed by the machine's ``ss -ltnp``. The thread that starts a cluster joins
that namespace until the cluster stops, so that its Ray clients (``ray.init``, whose client
threads stay in the namespace they started in) and the commands it starts reach the nodes.
Elsewhere the nodes run in the machine's namespace, listening on every interface.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from cloudvslam.backends.ray import private_network
from cloudvslam.errors import BackendError
from testing.processes import free_port

START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 20.0

_network_lock = threading.Lock()
_network: list[int | None] = []  # the clusters' namespace (a descriptor), once made


def cluster_network() -> int | None:
    """The namespace every loopback cluster of this process runs in (made on first use), or
    None where none can be made (not root) or entered (no ``nsenter``, from util-linux)."""
    with _network_lock:
        if not _network:
            _network.append(private_network.create() if shutil.which("nsenter") else None)
        return _network[0]


def processes_in_group(group: int) -> list[tuple[int, str]]:
    """(pid, command name) of the live processes of a process group, from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            if int(fields[2]) == group and fields[0] != "Z":
                found.append((int(entry.name), (entry / "comm").read_text().strip()))
        except (OSError, IndexError, ValueError):
            continue
    return found


@dataclass
class LoopbackNode:
    """One ``ray start --block`` process and what it was started with."""

    ip: str
    process: subprocess.Popen
    log: Path
    temp_dir: Path
    num_cpus: int
    resources: dict = field(default_factory=dict)
    head: bool = False

    @property
    def group(self) -> int:
        """The node's process group (its ``ray start`` runs in a new session)."""
        return self.process.pid

    def raylet_pid(self) -> int | None:
        return next((pid for pid, name in processes_in_group(self.group) if name == "raylet"), None)

    def alive(self) -> bool:
        return self.process.poll() is None


class LoopbackCluster:
    """Ray nodes on loopback addresses, started with ``ray start``.

    Args:
        root: Folder for the nodes' temp folders and logs; a new short one under /tmp by
            default (Ray's socket paths must stay under 107 characters).
        token: The cluster's authentication token (Ray >= 2.52 checks one); a random one by
            default. Clients need it in ``RAY_AUTH_TOKEN`` (see ``client_env``).
        ray_executable: The ``ray`` command; by default the one next to this Python.
        object_store_bytes: Object store size per node.
        command_prefix: Runs every node behind this (e.g. ``emulate_robot.sh run cloud --``:
            the nodes in the emulated cloud's network namespace; then the prefix decides the
            nodes' network).
        isolate_network: Run the nodes in the clusters' own network namespace where one can be
            made (see the module's docstring); False: in this machine's.

    Use as a context manager, or call ``stop`` (it is safe to call twice).
    """

    def __init__(
        self,
        root: Path | None = None,
        token: str | None = None,
        ray_executable: Path | None = None,
        object_store_bytes: int = 512 * 1024**2,
        command_prefix: list[str] | None = None,
        isolate_network: bool = True,
    ) -> None:
        self._own_root = root is None
        self.command_prefix = list(command_prefix or [])
        self.root = Path(root) if root else Path(tempfile.mkdtemp(prefix="cvr-", dir="/tmp"))
        self.token = token or secrets.token_hex(16)
        self.ray = Path(ray_executable or Path(sys.executable).parent / "ray")
        self.object_store_bytes = object_store_bytes
        self.port = 0
        self.nodes: list[LoopbackNode] = []
        self._groups: list[int] = []  # of every node ever started, for ``leftover_processes``
        self.network = cluster_network() if isolate_network and not command_prefix else None
        self._joined: private_network.PrivateNetwork | None = None

    @property
    def machine_network(self) -> int | None:
        """While the thread that started the cluster is in the cluster's namespace: a
        descriptor of the namespace it came from (the machine's); else None."""
        return self._joined.original if self._joined is not None else None

    @property
    def address(self) -> str:
        """The head's GCS address, for ``ray.init(address=...)`` or ``--address``."""
        return f"{self.nodes[0].ip}:{self.port}"

    def client_env(self) -> dict[str, str]:
        """Environment variables a client process needs to connect."""
        return {"RAY_AUTH_TOKEN": self.token}

    def start(self, num_cpus: int = 1, resources: dict | None = None) -> LoopbackNode:
        """Start the head node; the calling thread joins the cluster's network until ``stop``.

        Raises:
            BackendError: If it does not come up (its log is quoted).
        """
        if self.nodes:
            raise BackendError("this loopback cluster already has a head node")
        self.port = free_port()
        head = self._start_node(
            "127.0.0.2",
            ["--head", f"--port={self.port}", "--include-dashboard=false"],
            num_cpus,
            resources or {},
            head=True,
        )
        if self.network is not None:
            self._joined = private_network.join(self.network)
        return head

    def add_node(
        self,
        num_cpus: int = 1,
        resources: dict | None = None,
        ray_executable: Path | None = None,
        ip: str | None = None,
    ) -> LoopbackNode:
        """Start one more node joining the head.

        Args:
            ray_executable: This node's ``ray`` command (another Python environment), if not
                the cluster's.
            ip: The node's address; by default the next free one. An address already in use
                gives two nodes on one address (as two ``ray start`` on one machine do).

        Raises:
            BackendError: If it does not come up (its log is quoted).
        """
        if not self.nodes:
            raise BackendError("start the head node first")
        used = {node.ip for node in self.nodes}
        ip = ip or next(f"127.0.0.{n}" for n in range(3, 250) if f"127.0.0.{n}" not in used)
        return self._start_node(
            ip, [f"--address={self.address}"], num_cpus, resources or {}, ray=ray_executable
        )

    def _start_node(
        self,
        ip: str,
        role: list[str],
        num_cpus: int,
        resources: dict,
        head: bool = False,
        ray: Path | None = None,
    ) -> LoopbackNode:
        # Nodes sharing an address get folders and logs of their own.
        name = ip.replace(".", "_")
        if any(node.ip == ip for node in self.nodes):
            name += f"_{len(self.nodes)}"
        temp_dir = self.root / name
        temp_dir.mkdir(parents=True, exist_ok=True)
        log = self.root / f"{name}.log"
        command = [
            *self.command_prefix,
            str(ray or self.ray),
            "start",
            *role,
            "--block",
            f"--node-ip-address={ip}",
            f"--num-cpus={num_cpus}",
            f"--resources={json.dumps(resources)}",
            f"--object-store-memory={self.object_store_bytes}",
            f"--temp-dir={temp_dir}",
            f"--dashboard-agent-listen-port={free_port()}",
            "--disable-usage-stats",
        ]
        environment = {key: value for key, value in os.environ.items() if key != "RAY_ADDRESS"}
        environment.update(self.client_env(), RAY_USAGE_STATS_ENABLED="0")
        kept: tuple[int, ...] = ()
        if self.network is not None:
            command = ["nsenter", f"--net=/proc/self/fd/{self.network}", "--", *command]
            kept = (self.network,)
        with open(log, "wb") as output:
            process = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=output,
                stderr=subprocess.STDOUT,
                env=environment,
                start_new_session=True,
                pass_fds=kept,
            )
        node = LoopbackNode(ip, process, log, temp_dir, num_cpus, dict(resources), head)
        self.nodes.append(node)
        self._groups.append(node.group)
        deadline = time.monotonic() + START_TIMEOUT_S
        while b"Ray runtime started" not in log.read_bytes():
            if not node.alive() or time.monotonic() > deadline:
                tail = log.read_text(errors="replace")[-2000:]
                self.kill_node(node)
                raise BackendError(f"ray node {ip} did not start; its log ends:\n{tail}")
            time.sleep(0.2)
        return node

    def kill_node(self, node: LoopbackNode) -> None:
        """Kill every process of a node at once (SIGKILL), as when its VM is lost."""
        with contextlib.suppress(ProcessLookupError):
            os.killpg(node.group, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            node.process.wait(timeout=STOP_TIMEOUT_S)

    def stop(self) -> None:
        """Stop every node (workers first, head last) and remove the temp folders."""
        for node in reversed(self.nodes):
            if node.alive():
                with contextlib.suppress(ProcessLookupError):
                    node.process.send_signal(signal.SIGTERM)
        for node in reversed(self.nodes):
            with contextlib.suppress(subprocess.TimeoutExpired):
                node.process.wait(timeout=STOP_TIMEOUT_S)
            # Whatever survived its ``ray start`` (a worker stuck in a call) goes now.
            deadline = time.monotonic() + STOP_TIMEOUT_S
            while processes_in_group(node.group) and time.monotonic() < deadline:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(node.group, signal.SIGKILL)
                time.sleep(0.1)
        self.nodes = []
        if self._joined is not None:
            self._joined.leave()
            self._joined = None
        if self._own_root:
            shutil.rmtree(self.root, ignore_errors=True)

    def leftover_processes(self) -> list[tuple[int, str]]:
        """Processes of this cluster's nodes still alive (empty after ``stop``)."""
        return [item for group in self._groups for item in processes_in_group(group)]

    def __enter__(self) -> LoopbackCluster:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()
