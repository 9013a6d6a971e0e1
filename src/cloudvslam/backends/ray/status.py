"""What ``cloudvslam cluster status`` shows: the nodes, the workers, what each holds, latency.

It runs in a process of its own: it connects to the cluster, finds the workers of every running
localization by their names in the ``cloudvslam`` namespace, and asks each for its statistics.
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field

from rich.console import Console
from rich.measure import Measurement
from rich.table import Table

from cloudvslam.backends.ray.runtime import ACTOR_PREFIX, NAMESPACE, connect, list_nodes

logger = logging.getLogger(__name__)

STATS_TIMEOUT_S = 5.0


@dataclass
class NodeStatus:
    node_id: str
    ip: str
    alive: bool
    head: bool
    cpus: float
    memory_bytes: float
    object_store_bytes: float
    custom_resources: dict
    workers: int = 0


@dataclass
class WorkerStatus:
    """One node's search actor, as it describes itself (``answered`` False: it did not, in time)."""

    name: str
    run: str
    answered: bool
    label: str = ""
    node_ip: str = ""
    node_id: str = ""
    generation: int = 0
    pid: int | None = None
    landmarks: int | None = None
    bytes: int | None = None
    shared_map: bool | None = None
    kernel: str = ""
    map_source: str = ""
    tasks_served: int = 0
    calls_served: int = 0
    task_ms: dict = field(default_factory=dict)
    call_ms: dict = field(default_factory=dict)
    threads: int = 0
    memory: dict = field(default_factory=dict)
    error: str = ""


@dataclass
class ClusterStatus:
    address: str
    nodes: list[NodeStatus]
    workers: list[WorkerStatus]
    feature_services: list[str]

    def to_dict(self) -> dict:
        return asdict(self)


def print_whole_table(console: Console, table: Table) -> None:
    """``table`` with every value whole ("127.0.0.1", never rich's "127.0.0…"): at its natural
    width where the terminal is narrower (the terminal then wraps the lines)."""
    natural = Measurement.get(console, console.options.update_width(10**6), table).maximum
    if natural > console.width:
        table.width = natural  # a table's own width overrides the console's
    console.print(table, crop=False)


def collect_status(
    address: str | None = "auto", timeout_s: float = STATS_TIMEOUT_S
) -> ClusterStatus:
    """Connect to a cluster and gather the state of its nodes and cloudvslam workers.

    Args:
        address: As for the ray backend; ``auto`` (or None) finds a cluster running on this
            machine.
        timeout_s: How long to wait for the workers' answers (a busy worker answers between
            two searches at the latest; its statistics run on a thread of their own).

    Raises:
        BackendError: If no cluster can be reached.
    """
    import ray

    connection = connect(address or "auto")
    try:
        nodes = [
            NodeStatus(
                node_id=node.node_id,
                ip=node.ip,
                alive=node.alive,
                head=node.is_head,
                cpus=node.resources.get("CPU", 0.0),
                memory_bytes=node.resources.get("memory", 0.0),
                object_store_bytes=node.resources.get("object_store_memory", 0.0),
                custom_resources={
                    key: value
                    for key, value in node.resources.items()
                    if key not in ("CPU", "GPU", "memory", "object_store_memory")
                    and not key.startswith("node:")
                },
            )
            for node in list_nodes()
        ]
        names = sorted(
            name
            for name in ray.util.list_named_actors(all_namespaces=False)
            if name.startswith(f"{ACTOR_PREFIX}-")
        )
        worker_names = [name for name in names if "-node-" in name]
        services = [name for name in names if name.endswith("-features")]
        workers = _ask_workers(worker_names, timeout_s)
        by_node = {node.node_id: node for node in nodes}
        for worker in workers:
            if worker.node_id in by_node:
                by_node[worker.node_id].workers += 1
        return ClusterStatus(address or "auto", nodes, workers, services)
    finally:
        connection.disconnect()


def _ask_workers(names: list[str], timeout_s: float) -> list[WorkerStatus]:
    import ray

    statuses: dict[str, WorkerStatus] = {}
    refs: dict = {}
    for name in names:
        run = name[len(ACTOR_PREFIX) + 1 :].split("-node-")[0]
        statuses[name] = WorkerStatus(name=name, run=run, answered=False)
        try:
            refs[ray.get_actor(name, namespace=NAMESPACE).stats.remote()] = name
        except ValueError as error:  # gone between listing and lookup
            statuses[name].error = str(error)
    done, waiting = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
    for ref in done:
        status = statuses[refs[ref]]
        try:
            stats = ray.get(ref)
        except ray.exceptions.RayError as error:
            status.error = str(error).splitlines()[0]
            continue
        status.answered = True
        status.label = stats["label"]
        status.node_ip, status.node_id = stats["node_ip"], stats["node_id"]
        status.generation, status.pid = stats["generation"], stats["pid"]
        status.landmarks, status.bytes = stats["landmarks"], stats["bytes"]
        status.shared_map, status.kernel = stats["shared_map"], stats["kernel"]
        status.map_source = stats["map_source"]
        status.tasks_served, status.calls_served = stats["tasks_served"], stats["calls_served"]
        status.task_ms, status.call_ms = stats["task_ms"], stats["call_ms"]
        status.threads, status.memory = stats["threads"], stats["memory"]
    for ref in waiting:
        statuses[refs[ref]].error = f"no answer within {timeout_s:.0f} s"
    return list(statuses.values())
