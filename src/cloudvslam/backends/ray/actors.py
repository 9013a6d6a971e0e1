"""The search actors of a Ray transport: one ``NodeWorker`` per node, kept alive.

An ``ActorPool`` places the transport's worker slots round-robin over the eligible nodes,
starts one actor per node and watches them:

- an actor that dies (a killed process, a lost node) makes its slots lost; a replacement starts
  on the least loaded node that did not just lose one, or the slots join the actor already
  running there;
- after a round was abandoned while an actor still ran parts of it, the actor gets no new work
  until that call has ended and it has answered a health check (which it does even while
  busy); silent for ``unresponsive_s``, it is replaced (Ray itself takes 10 to 30 s to
  declare a node dead).

Every replacement bumps the actor's generation: a call sent to an earlier generation is void
(its slots were reported lost when the actor was replaced).

Actors ask for no CPU (``num_cpus=0``): they are long-lived and mostly wait, and a request of
one CPU each would leave actors unscheduled on a small cluster; the pool places them itself
with node affinity (optionally only on nodes offering a custom resource).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import time
from dataclasses import dataclass, field
from typing import Any

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from cloudvslam.backends.ray.deploy import runtime_env
from cloudvslam.backends.ray.runtime import ACTOR_PREFIX, NAMESPACE, NodeInfo, eligible_nodes
from cloudvslam.backends.ray.worker import NodeWorker, load_map_on_node
from cloudvslam.errors import BackendError
from cloudvslam.evaluation import percentile_summary
from cloudvslam.search.rounds import RoundKey, WorkerLost
from cloudvslam.search.task import TaskSettings

logger = logging.getLogger(__name__)

UNRESPONSIVE_S = 5.0  # an actor that leaves a health check unanswered this long is replaced
STUCK_CALL_S = 120.0  # an actor whose late call runs this long is replaced
RETRY_START_S = 2.0  # wait before starting an actor again after a failed start
SUSPECT_NODE_S = 60.0  # a node that lost an actor gets no replacement for this long
NODE_ID_CHARS = 16  # of a node's hex id in its actor's name


@dataclass
class NodeActor:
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
    late: dict = field(default_factory=dict)  # ObjectRef -> Call of an abandoned round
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

    @property
    def threads(self) -> int:
        """Parts the actor runs at once: one per worker slot placed here, but no more than the
        node's CPUs (more threads than cores only add hand-offs, never speed)."""
        cpus = int(self.node.resources.get("CPU", 1)) or 1
        return max(1, min(len(self.slots), cpus))

    def describe(self) -> dict:
        return {
            "name": self.name,
            "node": self.node.ip,
            "state": self.state,
            "slots": list(self.slots),
            "generation": self.generation,
            "restarts": self.restarts,
            "pid": self.info.get("pid"),
            "shared_map": self.info.get("shared_map"),
            "map_source": self.info.get("map_source"),
            "code": self.info.get("code"),
            "calls": self.calls,
            "late_calls": self.late_calls,
            "round_trip_ms": percentile_summary(self.round_trips),
            "last_error": self.last_error,
        }

    def describe_slot(self, slot: int) -> dict:
        return {
            "worker": f"ray-{slot}",
            "node": self.node.ip,
            "node_id": self.node.node_id,
            "actor": self.name,
            "state": self.state,
            "alive": self.state == "live",
            "ready": self.usable,
            "landmarks": self.info.get("landmarks"),
            "bytes": self.info.get("bytes"),
            "kernel": self.info.get("kernel"),
        }


@dataclass
class Call:
    """One actor call: the parts of one round sent to the slots of one actor."""

    actor: NodeActor
    generation: int  # of the actor when sent: a call of a replaced actor is void
    round_key: RoundKey
    parts: dict[int, list[int]]  # slot -> parts sent to it
    sent: float

    @property
    def slots(self) -> list[int]:
        return sorted(self.parts)

    @property
    def void(self) -> bool:
        return self.generation != self.actor.generation


@dataclass(frozen=True)
class MapSource:
    """Where the actors get the map: a reference in the object store, or a path each node
    reads itself (``map_ref`` None)."""

    database_path: str
    map_ref: Any = None


class ActorPool:
    """The node actors holding a transport's worker slots.

    Slot losses are queued as ``WorkerLost`` events, taken with ``take_events``.
    """

    def __init__(
        self,
        run_id: str,
        task_settings: TaskSettings,
        source: MapSource,
        node_resource: str | None,
        unresponsive_s: float = UNRESPONSIVE_S,
    ) -> None:
        self._run_id = run_id
        self._task_settings = task_settings
        self._source = source
        self._node_resource = node_resource
        self._unresponsive_s = unresponsive_s
        self._actors: dict[str, NodeActor] = {}  # node id -> actor
        self._actor_of: dict[int, NodeActor] = {}  # slot -> actor
        self._node_maps: dict[str, Any] = {}
        self._suspect_nodes: dict[str, float] = {}
        self._events: list[WorkerLost] = []
        self.replacements = 0

    # ---- placement and start ------------------------------------------------------------

    def start(self, workers: int, timeout_s: float) -> None:
        """Place ``workers`` slots round-robin over the eligible nodes, start one actor per
        node and wait for all of them.

        Raises:
            BackendError: If there is no eligible node or an actor fails or times out.
        """
        nodes = self._eligible_nodes()
        for slot in range(workers):
            node = nodes[slot % len(nodes)]
            if node.node_id not in self._actors:
                self._actors[node.node_id] = NodeActor(node, [])
            self._actors[node.node_id].slots.append(slot)
            self._actor_of[slot] = self._actors[node.node_id]
        for actor in self._actors.values():
            self._start(actor)
        self._await_start(timeout_s)

    def _eligible_nodes(self) -> list[NodeInfo]:
        nodes = eligible_nodes(self._node_resource)
        if not nodes:
            wanted = f" offering resource {self._node_resource!r}" if self._node_resource else ""
            raise BackendError(f"the Ray cluster has no alive node{wanted} to place workers on")
        return nodes

    def _map_for(self, node: NodeInfo) -> tuple[Any, str]:
        if self._source.map_ref is not None:
            return self._source.map_ref, "object store (shipped by the master)"
        path = self._source.database_path
        if node.node_id not in self._node_maps:
            # Soft affinity: if the node cannot run it, another node loads and ships the map.
            self._node_maps[node.node_id] = load_map_on_node.options(
                scheduling_strategy=NodeAffinitySchedulingStrategy(node.node_id, soft=True),
                runtime_env=runtime_env(),
            ).remote(path)
        return self._node_maps[node.node_id], f"path {path} (read on {node.ip})"

    def _start(self, actor: NodeActor) -> None:
        node = actor.node
        # Named by node id, not address: several nodes may share one (two `ray start` on one
        # machine, a NAT), and names must be unique.
        actor.name = (
            f"{ACTOR_PREFIX}-{self._run_id}-node-{node.node_id[:NODE_ID_CHARS]}-g{actor.generation}"
        )
        landmark_map, source = self._map_for(node)
        options: dict[str, Any] = {
            "name": actor.name,
            "namespace": NAMESPACE,
            # Hard affinity: the pool picks the node; a dead node fails the start.
            "scheduling_strategy": NodeAffinitySchedulingStrategy(node.node_id, soft=False),
            "runtime_env": runtime_env(),
        }
        if self._node_resource:
            options["resources"] = {self._node_resource: 0.001}
        actor.handle = NodeWorker.options(**options).remote(  # type: ignore[attr-defined]
            node.ip, actor.generation, actor.threads, landmark_map, self._task_settings, source
        )
        actor.ready_ref = actor.handle.ready.remote()
        actor.state, actor.info = "starting", {}

    def _await_start(self, timeout_s: float) -> None:
        refs = {actor.ready_ref: actor for actor in self._actors.values()}
        done, waiting = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
        for ref in done:
            actor = refs[ref]
            try:
                actor.info, actor.state, actor.ready_ref = ray.get(ref), "live", None
            except ray.exceptions.RayError as error:
                raise BackendError(
                    f"the search actor on {actor.node.ip} failed to start: {gist(error)}"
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

    # ---- what the transport asks --------------------------------------------------------

    def actor_of(self, slot: int) -> NodeActor:
        return self._actor_of[slot]

    def actors(self) -> list[NodeActor]:
        return list(self._actors.values())

    def usable_slots(self) -> list[int]:
        return sorted(slot for slot, actor in self._actor_of.items() if actor.usable)

    def slot_actors(self) -> list[tuple[int, NodeActor]]:
        return sorted(self._actor_of.items())

    def take_events(self) -> list[WorkerLost]:
        events, self._events = self._events, []
        return events

    def mark_late(self, actor: NodeActor, late: dict[Any, Call]) -> None:
        """Calls of an abandoned round still running on ``actor``: it gets no new work until
        they ended and it answered a health check."""
        if actor.state != "live":
            return
        actor.late.update(late)
        actor.late_calls += len(late)
        if actor.late and actor.probe_ref is None:
            actor.probe_ref, actor.probe_sent = actor.handle.stats.remote(), time.perf_counter()

    def waiting_refs(self) -> list[Any]:
        """What may make a slot usable: starting actors, late calls, health checks."""
        actors = self.actors()
        refs = [actor.ready_ref for actor in actors if actor.state == "starting"]
        refs += [ref for actor in actors for ref in list(actor.late)]
        refs += [actor.probe_ref for actor in actors if actor.probe_ref is not None]
        return refs

    def housekeeping(self) -> None:
        """Non-blocking: take started actors, drop finished late calls, replace silent ones."""
        now = time.perf_counter()
        for actor in self.actors():
            if actor.state == "starting":
                done, _ = ray.wait([actor.ready_ref], timeout=0)
                if done:
                    self._finish_start(actor)
            elif actor.state == "failed" and now >= actor.retry_at:
                self._restart(actor)
            if actor.state == "live":
                self._check_late(actor, now)

    def _check_late(self, actor: NodeActor, now: float) -> None:
        if actor.late:
            done, _ = ray.wait(list(actor.late), num_returns=len(actor.late), timeout=0)
            for ref in done:
                actor.late.pop(ref)
                try:
                    ray.get(ref)
                except ray.exceptions.RayTaskError:
                    pass  # logged in its own round
                except ray.exceptions.RayError as error:
                    self.replace(actor, f"{type(error).__name__}: {error}")
                    return
        if actor.probe_ref is not None:
            done, _ = ray.wait([actor.probe_ref], timeout=0)
            if done:
                try:
                    ray.get(actor.probe_ref)
                    actor.probe_ref = None
                except ray.exceptions.RayError as error:
                    self.replace(actor, f"{type(error).__name__}: {error}")
                    return
            elif now - actor.probe_sent > self._unresponsive_s:
                self.replace(
                    actor, f"no answer to a health check for {now - actor.probe_sent:.0f} s"
                )
                return
        oldest = min((call.sent for call in actor.late.values()), default=now)
        if now - oldest > STUCK_CALL_S:
            self.replace(actor, f"a call has been running for {now - oldest:.0f} s")

    def _finish_start(self, actor: NodeActor) -> None:
        try:
            actor.info, actor.state, actor.ready_ref = ray.get(actor.ready_ref), "live", None
            logger.info("search actor on %s (generation %d) is up", actor.node.ip, actor.generation)
        except ray.exceptions.RayError as error:
            actor.state, actor.retry_at = "failed", time.perf_counter() + RETRY_START_S
            actor.last_error = gist(error)
            logger.warning(
                "search actor on %s failed to start: %s", actor.node.ip, actor.last_error
            )
            self._suspect_nodes[actor.node.node_id] = time.perf_counter()
            self._events.extend(WorkerLost(slot, actor.last_error) for slot in actor.slots)

    # ---- replacement --------------------------------------------------------------------

    def replace(self, actor: NodeActor, reason: str) -> None:
        """Kill the actor (if it still runs), report its slots lost and start them again;
        its calls in flight become void."""
        logger.warning("search actor on %s failed (%s); replacing it", actor.node.ip, gist(reason))
        actor.last_error = gist(reason)
        self._suspect_nodes[actor.node.node_id] = time.perf_counter()
        with contextlib.suppress(Exception):
            ray.kill(actor.handle, no_restart=True)
        self.replacements += 1
        actor.restarts += 1
        actor.late.clear()
        actor.probe_ref = None
        self._events.extend(WorkerLost(slot, actor.last_error) for slot in actor.slots)
        self._restart(actor)

    def _restart(self, actor: NodeActor) -> None:
        """Start the actor's slots again: on the least loaded trusted node, joining the actor
        already there if there is one."""
        actor.generation += 1
        try:
            node = self._placement_for_replacement(actor)
        except BackendError as error:
            actor.state, actor.retry_at = "failed", time.perf_counter() + RETRY_START_S
            actor.last_error = str(error)
            return
        target = self._actors.get(node.node_id)
        if target is not None and target is not actor and target.state == "live":
            target.slots.extend(actor.slots)
            for slot in actor.slots:
                self._actor_of[slot] = target
            target.ready_ref = target.handle.ready.remote(target.threads)
            target.state = "starting"
            del self._actors[actor.node.node_id]
            return
        if node.node_id != actor.node.node_id:
            del self._actors[actor.node.node_id]
            actor.node = node
            self._actors[node.node_id] = actor
        self._start(actor)

    def _placement_for_replacement(self, failed: NodeActor) -> NodeInfo:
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
                node_id: len(actor.slots)
                for node_id, actor in self._actors.items()
                if actor is not failed and actor.state != "failed"
            }
        )
        return min(trusted or nodes, key=lambda node: (load[node.node_id], node.ip))

    def close(self) -> None:
        """Kill every actor (when Ray is still connected)."""
        if ray.is_initialized():
            for actor in self._actors.values():
                if actor.handle is not None:
                    with contextlib.suppress(Exception):
                        ray.kill(actor.handle, no_restart=True)
        self._actors, self._actor_of, self._node_maps = {}, {}, {}


def gist(error: object) -> str:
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
