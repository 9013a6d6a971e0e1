"""The cluster transport: search tasks run on one Ray actor per node of a cluster.

The ``workers`` of the paper are slots spread round-robin over the eligible nodes; each node
runs one ``NodeWorker`` actor holding the map once, with a thread per slot placed there. A
round is one actor call per busy node carrying the parts of all its slots, so its fan-out costs
about one actor round trip however many workers there are. The round engine
(``search.rounds``) decides which slot gets which part, re-sends parts of lost slots and stops
at the deadline; this module only moves calls and keeps the actors alive:

- an actor that dies (a killed process, a lost node) makes its slots lost; a replacement starts
  on the least loaded node that did not just lose one, or the slots join the actor already
  running there;
- after a round was abandoned while an actor still ran parts of it, the actor gets no new work
  until that call has ended and it has answered a health check (which it does even while
  busy); silent for ``unresponsive_s``, it is replaced (Ray itself takes 10 to 30 s to
  declare a node dead).

Actors ask for no CPU (``num_cpus=0``): they are long-lived and mostly wait, and a request of
one CPU each would leave actors unscheduled on a small cluster; the transport places them
itself with node affinity (optionally only on nodes offering a custom resource).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Collection, Mapping
from dataclasses import astuple, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from cloudvslam.backends.ray.deploy import job_runtime_env, runtime_env
from cloudvslam.backends.ray.runtime import (
    ACTOR_PREFIX,
    NAMESPACE,
    NodeInfo,
    RayConnection,
    connect,
    eligible_nodes,
    list_nodes,
)
from cloudvslam.backends.ray.wire_stats import WireStats
from cloudvslam.backends.ray.worker import NodeWorker, load_map_on_node, percentiles
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError, ConfigError
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey, WorkerLost
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

MAP_MODES = ("object_store", "path")
START_TIMEOUT_S = 120.0
UNRESPONSIVE_S = 5.0  # an actor that leaves a health check unanswered this long is replaced
STUCK_CALL_S = 120.0  # an actor whose late call runs this long is replaced
RETRY_START_S = 2.0  # wait before starting an actor again after a failed start
SUSPECT_NODE_S = 60.0  # a node that lost an actor gets no replacement for this long


@dataclass
class _Host:
    """The actor of one node and the worker slots it holds."""

    node: NodeInfo
    slots: list[int]
    generation: int = 0
    name: str = ""
    handle: Any = None
    state: str = "starting"  # starting | live | failed
    ready_ref: Any = None
    retry_at: float = 0.0
    info: dict = field(default_factory=dict)
    late: dict = field(default_factory=dict)  # ObjectRef -> _Call of an abandoned round
    probe_ref: Any = None  # health check sent after a late call
    probe_sent: float = 0.0
    restarts: int = 0
    late_calls: int = 0
    calls: int = 0
    round_trips: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    last_error: str = ""

    @property
    def usable(self) -> bool:
        return self.state == "live" and not self.late and self.probe_ref is None


@dataclass
class _Call:
    host: _Host
    generation: int  # of the host's actor when sent: errors of a replaced actor are ignored
    round_key: RoundKey
    parts: dict[int, list[int]]  # slot -> parts sent to it
    sent: float

    @property
    def slots(self) -> list[int]:
        return sorted(self.parts)


class RayTransport:
    """Search workers on a local Ray or an existing cluster.

    Args:
        database_path: The database (``map_mode="path"``: a path or ``file://`` URI that every
            node can read, e.g. on a shared filesystem or copied to the same place).
        task_settings: Matching and verification settings.
        workers: Number of worker slots (threads over the nodes' actors).
        address: None starts a local Ray on loopback (stopped on ``close``); ``auto``,
            ``HOST:PORT`` or ``ray://HOST:10001`` connects to a running cluster.
        map_mode: ``object_store``: the master ships its map through Ray's object store once
            (one copy per node); ``path``: each node reads the database itself, once.
        landmark_map: The map already loaded by the caller (object-store mode ships it).
        node_resource: Place workers only on nodes that offer this custom resource.
        unresponsive_s: An actor that leaves a health check unanswered this long is replaced.
        start_timeout_s: How long to wait for the actors at start.

    Raises:
        ConfigError: For an unknown map mode or an unreadable URI scheme.
        BackendError: If the cluster cannot be reached or the actors cannot start.
    """

    name = "ray"

    def __init__(
        self,
        database_path: Path | str,
        task_settings: TaskSettings,
        workers: int,
        address: str | None = None,
        map_mode: str = "object_store",
        landmark_map: LandmarkMap | None = None,
        node_resource: str | None = None,
        unresponsive_s: float = UNRESPONSIVE_S,
        start_timeout_s: float = START_TIMEOUT_S,
    ) -> None:
        if map_mode not in MAP_MODES:
            raise ConfigError(f"unknown map mode {map_mode!r}; known: {', '.join(MAP_MODES)}")
        if workers < 1:
            raise ConfigError(f"the ray backend needs at least one worker, got {workers}")
        self._database_path = database_path_of(database_path)
        self._task_settings = task_settings
        self._address = address
        self._map_mode = map_mode
        self._node_resource = node_resource
        self._unresponsive_s = unresponsive_s
        self._run_id = uuid.uuid4().hex[:8]
        self._hosts: dict[str, _Host] = {}  # node id -> host
        self._host_of: dict[int, _Host] = {}  # slot -> host
        self._calls: dict[Any, _Call] = {}
        self._events: list[TransportEvent] = []
        self._map_ref: Any = None
        self._map_bytes = 0
        self._node_maps: dict[str, Any] = {}
        self._suspect_nodes: dict[str, float] = {}
        self.wire = WireStats()
        self._counts: collections.Counter = collections.Counter()
        # Several robots' rounds may use one transport from their threads; Ray calls are
        # made and collected under this lock, waited for without it.
        self._lock = threading.RLock()
        self._connection: RayConnection | None = connect(address, runtime_env=job_runtime_env())
        try:
            if map_mode == "object_store":
                landmark_map = landmark_map or LandmarkMap.load(Path(self._database_path))
                self._map_ref = ray.put(landmark_map)
                self._map_bytes = landmark_map.nbytes()
            nodes = self._eligible_nodes()
            for slot in range(workers):
                node = nodes[slot % len(nodes)]
                if node.node_id not in self._hosts:
                    self._hosts[node.node_id] = _Host(node, [])
                self._hosts[node.node_id].slots.append(slot)
                self._host_of[slot] = self._hosts[node.node_id]
            for host in self._hosts.values():
                self._start(host)
            self._await_start(start_timeout_s)
        except BaseException:
            self.close()
            raise
        logger.info(
            "ray backend %s: %d workers on %s",
            self._run_id,
            workers,
            ", ".join(sorted(host.node.ip for host in self._hosts.values())),
        )

    @classmethod
    def from_settings(
        cls,
        settings: BackendSettings,
        database_path: Path,
        task_settings: TaskSettings,
        landmark_map: LandmarkMap | None = None,
    ) -> RayTransport:
        return cls(
            database_path,
            task_settings,
            workers=settings.workers,
            address=settings.address,
            map_mode=settings.map_mode,
            landmark_map=landmark_map,
            node_resource=settings.node_resource,
        )

    @property
    def run_id(self) -> str:
        """Tag of this transport's actors on the cluster (``cloudvslam-<run_id>-node-...``)."""
        return self._run_id

    # ---- the transport ------------------------------------------------------------------

    def workers(self) -> list[WorkerKey]:
        with self._lock:
            return sorted(slot for slot, host in self._host_of.items() if host.usable)

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        with self._lock:
            self._send(round_key, query, work)

    def _send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        by_host: dict[int, tuple[_Host, list]] = {}
        for slot, tasks in work.items():
            host = self._host_of[int(slot)]
            entries = by_host.setdefault(id(host), (host, []))[1]
            entries.extend((int(slot), task.part, task.landmark_ids) for task in tasks)
        header = (query.frame_index, query.timestamp_ns, astuple(query.camera))
        keypoints = np.ascontiguousarray(query.features.keypoints_uv, dtype=np.float32)
        descriptors = np.ascontiguousarray(query.features.descriptors, dtype=np.uint8)
        key = (round_key.engine, round_key.number)
        self._count_query(query)
        for host, entries in by_host.values():
            try:
                ref = host.handle.search.remote(key, header, keypoints, descriptors, entries)
            except ray.exceptions.RayError as error:
                self._events.extend(
                    WorkerLost(slot, f"cannot send ({error})") for slot, _, _ in entries
                )
                continue
            parts: dict[int, list[int]] = collections.defaultdict(list)
            for slot, part, _ in entries:
                parts[slot].append(part)
            self._calls[ref] = _Call(host, host.generation, round_key, parts, time.perf_counter())
            host.calls += 1

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        with self._lock:
            self._housekeeping()
            refs = list(self._calls) if not self._events else []
        if refs:  # waited for without the lock: other robots' rounds may send meanwhile
            done, _ = ray.wait(refs, num_returns=len(refs), timeout=timeout_s)
        else:
            done = []
            with self._lock:
                idle = not self._events
            if idle:
                time.sleep(min(timeout_s, 0.01))
        with self._lock:
            for ref in done:
                call = self._calls.pop(ref, None)
                if call is not None:  # else dropped with an actor replaced meanwhile
                    self._collect(ref, call)
            events, self._events = self._events, []
        return events

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        give_up = time.perf_counter() + timeout_s
        while True:
            with self._lock:
                self._housekeeping()
                hosts = list(self._hosts.values())
            usable = self.workers()
            remaining = give_up - time.perf_counter()
            if usable or remaining <= 0:
                return usable
            watched = [host.ready_ref for host in hosts if host.state == "starting"]
            watched += [ref for host in hosts for ref in list(host.late)]
            watched += [host.probe_ref for host in hosts if host.probe_ref is not None]
            if watched:
                ray.wait(watched, num_returns=1, timeout=min(remaining, RETRY_START_S))
            else:
                time.sleep(min(remaining, 0.05))

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        with self._lock:
            self._abandon(round_key, workers)

    def _abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        hosts = {id(self._host_of[int(slot)]): self._host_of[int(slot)] for slot in workers}
        key = (round_key.engine, round_key.number)
        for host in hosts.values():
            if host.state != "live":
                continue
            with contextlib.suppress(ray.exceptions.RayError):
                host.handle.abandon.remote(key)
            for ref, call in list(self._calls.items()):
                if call.round_key == round_key and call.host is host:
                    del self._calls[ref]
                    if call.generation == host.generation:
                        host.late[ref] = call
                        host.late_calls += 1
            if host.late and host.probe_ref is None:
                host.probe_ref, host.probe_sent = host.handle.stats.remote(), time.perf_counter()

    # ---- answers ------------------------------------------------------------------------

    def _collect(self, ref: Any, call: _Call) -> None:
        host = call.host
        current = call.generation == host.generation
        try:
            key, answers = ray.get(ref)
        except ray.exceptions.RayTaskError as error:  # our code raised on the worker: a bug
            logger.error("%s failed on slots %s: %s", host.node.ip, call.slots, error)
            self._events.extend(
                Answer(
                    call.round_key,
                    slot,
                    [
                        TaskResult(part, [], f"ray-{slot}", host.node.ip, error=_gist(error))
                        for part in parts
                    ],
                )
                for slot, parts in call.parts.items()
            )
            return
        except ray.exceptions.RayError as error:
            if current:
                self._replace(host, f"{type(error).__name__}: {error}")
            else:
                self._events.extend(
                    WorkerLost(slot, "its actor was replaced") for slot in call.slots
                )
            return
        if current:
            host.round_trips.append((time.perf_counter() - call.sent) * 1e3)
        by_slot: dict[int, list[TaskResult]] = collections.defaultdict(list)
        for slot, result in answers:
            by_slot[slot].append(result)
        round_key = RoundKey(*key)
        self._events.extend(Answer(round_key, slot, results) for slot, results in by_slot.items())

    def _count_query(self, query: QueryFeatures) -> None:
        if self.wire.last_frame != (query.frame_index, query.timestamp_ns):
            self.wire.last_frame = (query.frame_index, query.timestamp_ns)
            self.wire.frames += 1
            # The arrays, as sent to each busy node (the header is a few bytes more).
            features = query.features
            self.wire.query_bytes += features.keypoints_uv.nbytes + features.descriptors.nbytes

    # ---- actors -------------------------------------------------------------------------

    def _eligible_nodes(self) -> list[NodeInfo]:
        nodes = eligible_nodes(self._node_resource)
        if not nodes:
            wanted = f" offering resource {self._node_resource!r}" if self._node_resource else ""
            raise BackendError(f"the Ray cluster has no alive node{wanted} to place workers on")
        return nodes

    def _map_for(self, node: NodeInfo) -> tuple[Any, str]:
        if self._map_mode == "object_store":
            return self._map_ref, "object store (shipped by the master)"
        if node.node_id not in self._node_maps:
            # Soft affinity: if the node cannot run it, another node loads and ships the map.
            self._node_maps[node.node_id] = load_map_on_node.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(node.node_id, soft=True),
                runtime_env=runtime_env(),
            ).remote(self._database_path)
        return self._node_maps[node.node_id], f"path {self._database_path} (read on {node.ip})"

    def _start(self, host: _Host) -> None:
        node = host.node
        host.name = f"{ACTOR_PREFIX}-{self._run_id}-node-{node.ip}-g{host.generation}"
        landmark_map, source = self._map_for(node)
        options: dict[str, Any] = {
            "name": host.name,
            "namespace": NAMESPACE,
            # Hard affinity: the transport picks the node; a dead node fails the start.
            "scheduling_strategy": NodeAffinitySchedulingStrategy(node.node_id, soft=False),
            "runtime_env": runtime_env(),
        }
        if self._node_resource:
            options["resources"] = {self._node_resource: 0.001}
        host.handle = NodeWorker.options(**options).remote(  # type: ignore[attr-defined]
            node.ip, host.generation, _threads(host), landmark_map, self._task_settings, source
        )
        host.ready_ref = host.handle.ready.remote()
        host.state, host.info = "starting", {}

    def _await_start(self, timeout_s: float) -> None:
        refs = {host.ready_ref: host for host in self._hosts.values()}
        done, waiting = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
        for ref in done:
            host = refs[ref]
            try:
                host.info, host.state, host.ready_ref = ray.get(ref), "live", None
            except ray.exceptions.RayError as error:
                raise BackendError(
                    f"the search actor on {host.node.ip} failed to start: {_gist(error)}"
                ) from None
        if waiting:
            nodes = ", ".join(refs[ref].node.ip for ref in waiting)
            raise BackendError(
                f"Ray search actors on {nodes} did not start within {timeout_s:.0f} s; "
                + (
                    f"do those nodes offer the resource {self._node_resource!r}?"
                    if self._node_resource
                    else "do they have enough memory for the map?"
                )
            )

    def _housekeeping(self) -> None:
        """Non-blocking: take started actors, drop finished late calls, replace silent ones."""
        now = time.perf_counter()
        for host in list(self._hosts.values()):
            if host.state == "starting":
                done, _ = ray.wait([host.ready_ref], timeout=0)
                if done:
                    self._finish_start(host)
            elif host.state == "failed" and now >= host.retry_at:
                self._restart(host)
            if host.state == "live":
                self._check_late(host, now)

    def _check_late(self, host: _Host, now: float) -> None:
        if host.late:
            done, _ = ray.wait(list(host.late), num_returns=len(host.late), timeout=0)
            for ref in done:
                host.late.pop(ref)
                try:
                    ray.get(ref)
                except ray.exceptions.RayTaskError:
                    pass  # logged in its own round
                except ray.exceptions.RayError as error:
                    self._replace(host, f"{type(error).__name__}: {error}")
                    return
        if host.probe_ref is not None:
            done, _ = ray.wait([host.probe_ref], timeout=0)
            if done:
                try:
                    ray.get(host.probe_ref)
                    host.probe_ref = None
                except ray.exceptions.RayError as error:
                    self._replace(host, f"{type(error).__name__}: {error}")
                    return
            elif now - host.probe_sent > self._unresponsive_s:
                self._replace(
                    host, f"no answer to a health check for {now - host.probe_sent:.0f} s"
                )
                return
        oldest = min((call.sent for call in host.late.values()), default=now)
        if now - oldest > STUCK_CALL_S:
            self._replace(host, f"a call has been running for {now - oldest:.0f} s")

    def _finish_start(self, host: _Host) -> None:
        try:
            host.info, host.state, host.ready_ref = ray.get(host.ready_ref), "live", None
            logger.info("search actor on %s (generation %d) is up", host.node.ip, host.generation)
        except ray.exceptions.RayError as error:
            host.state, host.retry_at = "failed", time.perf_counter() + RETRY_START_S
            host.last_error = _gist(error)
            logger.warning("search actor on %s failed to start: %s", host.node.ip, host.last_error)
            self._suspect_nodes[host.node.node_id] = time.perf_counter()
            self._events.extend(WorkerLost(slot, host.last_error) for slot in host.slots)

    def _replace(self, host: _Host, reason: str) -> None:
        """Kill the host's actor (if it still runs) and move its slots to a replacement."""
        logger.warning("search actor on %s failed (%s); replacing it", host.node.ip, _gist(reason))
        host.last_error = _gist(reason)
        self._suspect_nodes[host.node.node_id] = time.perf_counter()
        with contextlib.suppress(Exception):
            ray.kill(host.handle, no_restart=True)
        self._counts["replacements"] += 1
        host.restarts += 1
        host.late.clear()
        host.probe_ref = None
        for ref, call in list(self._calls.items()):
            if call.host is host:
                del self._calls[ref]
        self._events.extend(WorkerLost(slot, host.last_error) for slot in host.slots)
        self._restart(host)

    def _restart(self, host: _Host) -> None:
        """Start the host's slots again: on the least loaded trusted node, joining the actor
        already there if there is one."""
        host.generation += 1
        try:
            node = self._placement_for_replacement(host)
        except BackendError as error:
            host.state, host.retry_at = "failed", time.perf_counter() + RETRY_START_S
            host.last_error = str(error)
            return
        target = self._hosts.get(node.node_id)
        if target is not None and target is not host and target.state == "live":
            target.slots.extend(host.slots)
            for slot in host.slots:
                self._host_of[slot] = target
            target.ready_ref = target.handle.ready.remote(_threads(target))
            target.state = "starting"
            del self._hosts[host.node.node_id]
            return
        if node.node_id != host.node.node_id:
            del self._hosts[host.node.node_id]
            host.node = node
            self._hosts[node.node_id] = host
        self._start(host)

    def _placement_for_replacement(self, failed: _Host) -> NodeInfo:
        """The alive node with the fewest slots, avoiding nodes that just lost an actor."""
        now = time.perf_counter()
        nodes = self._eligible_nodes()
        trusted = [
            node
            for node in nodes
            if now - self._suspect_nodes.get(node.node_id, -SUSPECT_NODE_S) >= SUSPECT_NODE_S
        ]
        load = collections.Counter(
            {
                node_id: len(host.slots)
                for node_id, host in self._hosts.items()
                if host is not failed and host.state != "failed"
            }
        )
        return min(trusted or nodes, key=lambda node: (load[node.node_id], node.ip))

    # ---- the rest -----------------------------------------------------------------------

    def describe(self) -> dict:
        nodes = list_nodes() if ray.is_initialized() else []
        with self._lock:
            return self._describe(nodes)

    def _describe(self, nodes: list[NodeInfo]) -> dict:
        return {
            "backend": self.name,
            "address": self._address,
            "namespace": NAMESPACE,
            "run": self._run_id,
            "map_mode": self._map_mode,
            "map_bytes": self._map_bytes,
            "nodes": [
                {"node_id": node.node_id, "ip": node.ip, "alive": node.alive, "head": node.is_head}
                for node in nodes
            ],
            "workers": [
                self._describe_slot(slot, host) for slot, host in sorted(self._host_of.items())
            ],
            "actors": [self._describe_host(host) for host in self._hosts.values()],
            "replacements": self._counts["replacements"],
            "wire": self.wire.to_dict(),
        }

    @staticmethod
    def _describe_slot(slot: int, host: _Host) -> dict:
        return {
            "worker": f"ray-{slot}",
            "node": host.node.ip,
            "node_id": host.node.node_id,
            "actor": host.name,
            "state": host.state,
            "alive": host.state == "live",
            "ready": host.usable,
            "landmarks": host.info.get("landmarks"),
            "bytes": host.info.get("bytes"),
            "kernel": host.info.get("kernel"),
        }

    @staticmethod
    def _describe_host(host: _Host) -> dict:
        return {
            "name": host.name,
            "node": host.node.ip,
            "state": host.state,
            "slots": list(host.slots),
            "generation": host.generation,
            "restarts": host.restarts,
            "pid": host.info.get("pid"),
            "shared_map": host.info.get("shared_map"),
            "map_source": host.info.get("map_source"),
            "code": host.info.get("code"),
            "calls": host.calls,
            "late_calls": host.late_calls,
            "round_trip_ms": percentiles(host.round_trips),
            "last_error": host.last_error,
        }

    def worker_names(self) -> list[str]:
        """Names of the current search actors (``ray.get_actor(name, namespace=NAMESPACE)``)."""
        return [host.name for host in self._hosts.values()]

    def close(self) -> None:
        if self._connection is None:
            return
        if ray.is_initialized():
            for host in self._hosts.values():
                if host.handle is not None:
                    with contextlib.suppress(Exception):
                        ray.kill(host.handle, no_restart=True)
        self._hosts, self._host_of, self._calls = {}, {}, {}
        self._map_ref, self._node_maps = None, {}
        self._connection.disconnect()
        self._connection = None


def _threads(host: _Host) -> int:
    """Parts a node's actor runs at once: one per worker placed there, but no more than the
    node's CPUs (more threads than cores only add hand-offs, never speed)."""
    cpus = int(host.node.resources.get("CPU", 1)) or 1
    return max(1, min(len(host.slots), cpus))


def database_path_of(location: Path | str) -> str:
    """A database location as a path string; ``file://`` URIs are accepted.

    Raises:
        ConfigError: For any other URI scheme (nodes read the database from a filesystem).
    """
    text = str(location)
    parsed = urlparse(text)
    if parsed.scheme == "file":
        return parsed.path
    if not parsed.scheme:
        return text
    raise ConfigError(
        f"{text}: the ray backend reads the database from a path every node can read (a shared "
        "filesystem or a copy per node) or a file:// URI; copy it there first"
    )


def _gist(error: object) -> str:
    """The line of a (remote) error that says what went wrong: the innermost exception of a
    traceback (``cloudvslam.errors.DatabaseError: map.db: no such database file``), else the
    first line."""
    lines = [line.strip() for line in str(error).strip().splitlines() if line.strip()]
    if not lines:
        return type(error).__name__
    for line in reversed(lines):
        name = line.split(":", 1)[0]
        if (
            ":" in line
            and " " not in name
            and name.rsplit(".", 1)[-1].endswith(("Error", "Exception"))
        ):
            return line
    return lines[0]
