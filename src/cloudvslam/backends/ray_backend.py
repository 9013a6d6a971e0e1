"""The cluster backend: the search tasks run on Ray actors spread over the nodes of a cluster.

Each worker is an actor holding the whole landmark map (``ray_worker.SearchWorker``). Per frame
the master puts the query features into the object store once; per round it sends every busy
worker one call with its tasks and gathers the answers until the deadline:

- a worker that dies has its parts re-sent to a live worker (counted as retries) and is
  replaced by a new actor, which loads the map again;
- halfway to the deadline, parts still missing are also sent to workers that have finished
  (hedging), and the first answer wins;
- a worker whose call outlived its round gets no new work until that call has ended and the
  worker has answered a health check (which it does even while busy); silent for
  ``unresponsive_s``, it is replaced (Ray itself takes 10 to 30 s to declare a node dead);
- past the deadline the round is answered from the parts that came back and flagged partial.

Workers ask for no CPU (``num_cpus=0``): they are long-lived and mostly wait, and a request of
one CPU each would leave 7 of 9 workers unscheduled forever on a 2-CPU cluster. Instead the
backend places them itself, round-robin over the nodes (optionally only those offering a
custom resource), so that the 9 parts of a round run on as many machines as there are.
"""

from __future__ import annotations

import collections
import contextlib
import itertools
import logging
import pickle
import time
import uuid
import weakref
from collections.abc import Sequence
from dataclasses import astuple, dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from cloudvslam.backends.base import SearchRound
from cloudvslam.backends.ray_runtime import (
    ACTOR_PREFIX,
    NAMESPACE,
    NodeInfo,
    RayConnection,
    connect,
    eligible_nodes,
    list_nodes,
)
from cloudvslam.backends.ray_worker import (
    WORKER_ENV,
    SearchWorker,
    load_map_on_node,
    percentiles,
)
from cloudvslam.config import BackendSettings, FeatureSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError, ConfigError
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

MAP_MODES = ("object_store", "path")
DEFAULT_MAP_MODE = "object_store"
START_TIMEOUT_S = 120.0
HEDGE_AFTER = 0.5  # share of the deadline after which missing parts also go to idle workers
UNRESPONSIVE_S = 5.0  # a worker that leaves a health check unanswered this long is replaced
STUCK_CALL_S = 120.0  # a worker whose late call runs this long is replaced
RETRY_START_S = 2.0  # wait before starting a worker again after a failed start
SUSPECT_NODE_S = 60.0  # a node that lost a worker gets no replacement for this long
POLL_S = 0.02  # while a round waits, failed calls are noticed this often


def wire_bytes(value: object) -> int:
    """Bytes of ``value`` as Ray ships it: pickle protocol 5 with numpy buffers out of band."""
    buffers: list[pickle.PickleBuffer] = []
    inband = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    return len(inband) + sum(buffer.raw().nbytes for buffer in buffers)


@dataclass
class _Slot:
    """One of the ``workers`` places; the actor in it is replaced when it fails."""

    index: int
    generation: int = 0
    name: str = ""
    handle: Any = None
    node: NodeInfo | None = None
    state: str = "starting"  # starting | live | failed
    ready_ref: Any = None
    started_at: float = 0.0
    retry_at: float = 0.0
    info: dict = field(default_factory=dict)
    outstanding: dict = field(default_factory=dict)  # ObjectRef -> _Call of an earlier round
    probe_ref: Any = None  # health check sent after a late call
    probe_sent: float = 0.0
    restarts: int = 0
    late_calls: int = 0
    calls: int = 0
    last_round_trip_ms: float | None = None
    round_trips: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))
    last_error: str = ""

    @property
    def label(self) -> str:
        return f"ray-{self.index}"

    @property
    def available(self) -> bool:
        return self.state == "live" and not self.outstanding and self.probe_ref is None


@dataclass
class _Call:
    slot: _Slot
    generation: int  # of the slot's actor when sent: answers of a replaced actor are ignored
    parts: list[int]
    round_id: int
    sent: float


@dataclass
class WireStats:
    """What crossed the wire from the robot side per frame (see ``ray_features``).

    Attributes:
        extract_on: ``robot`` (features are sent) or ``cloud`` (images are sent).
        frames: Frames whose query went to the cluster.
        query_bytes: Serialized query features put into the object store, summed.
        image_bytes: Encoded images sent for cloud extraction, summed.
        features_back_bytes: Features returned to the master by cloud extraction, summed.
    """

    extract_on: str = "robot"
    frames: int = 0
    query_bytes: int = 0
    image_bytes: int = 0
    features_back_bytes: int = 0

    def to_dict(self) -> dict:
        per_frame = max(1, self.frames)
        # The master runs in the robot-side process, so with cloud extraction the features it
        # gets back are shipped to the workers again; a master in the cloud would send only
        # the image over the robot's link.
        up = self.query_bytes + (self.image_bytes if self.extract_on == "cloud" else 0)
        return {
            "extract_on": self.extract_on,
            "frames": self.frames,
            "robot_to_cloud_bytes_per_frame": up / per_frame,
            "cloud_to_robot_bytes_per_frame": self.features_back_bytes / per_frame,
            "query_features_bytes_per_frame": self.query_bytes / per_frame,
            "image_bytes_per_frame": self.image_bytes / per_frame,
            "features_back_bytes_per_frame": self.features_back_bytes / per_frame,
        }


class RayBackend:
    """Search workers as Ray actors, on a local Ray or an existing cluster.

    Args:
        database_path: The database (``map_mode="path"``: a path or ``file://`` URI that every
            node can read, e.g. on a shared filesystem or copied to the same place).
        task_settings: Matching and verification settings.
        workers: Number of worker actors.
        address: None starts a local Ray (stopped on ``close``); ``auto``, ``HOST:PORT`` or
            ``ray://HOST:10001`` connects to a running cluster (left running on ``close``).
        map_mode: ``object_store``: the master ships its map through Ray's object store once
            (one copy per node, shared by the node's workers); ``path``: each node reads the
            database itself, once, and its workers share that copy.
        landmark_map: The map already loaded by the caller (object-store mode ships it).
        node_resource: Place workers only on nodes that offer this custom resource (e.g.
            ``ray start --resources='{"cloudvslam": 1}'`` on the worker VMs, not the head).
        hedge_after: Share of the deadline after which missing parts are also sent to idle
            workers; 0 disables hedging.
        unresponsive_s: A worker that leaves a health check unanswered this long (sent when
            one of its calls outlived its round) is replaced.
        start_timeout_s: How long to wait for the workers at start.

    Raises:
        ConfigError: For an unknown map mode or an unreadable URI scheme.
        BackendError: If the cluster cannot be reached or the workers cannot start.
    """

    name = "ray"

    def __init__(
        self,
        database_path: Path | str,
        task_settings: TaskSettings,
        workers: int = 9,
        address: str | None = None,
        map_mode: str = DEFAULT_MAP_MODE,
        landmark_map: LandmarkMap | None = None,
        node_resource: str | None = None,
        hedge_after: float = HEDGE_AFTER,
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
        self._hedge_after = hedge_after
        self._unresponsive_s = unresponsive_s
        self._run_id = uuid.uuid4().hex[:8]
        self._round = 0
        self._slots: list[_Slot] = []
        self._map_ref: Any = None
        self._map_bytes = 0
        self._node_maps: dict[str, Any] = {}
        self._suspect_nodes: dict[str, float] = {}
        self._features: tuple[weakref.ref, Any] | None = None
        self._feature_service: Any = None
        self.wire = WireStats()
        self._counts: collections.Counter = collections.Counter()
        self._connection: RayConnection | None = None
        self._connection = connect(address)
        try:
            if map_mode == "object_store":
                landmark_map = landmark_map or LandmarkMap.load(Path(self._database_path))
                self._map_ref = ray.put(landmark_map)
                self._map_bytes = landmark_map.nbytes()
            nodes = self._eligible_nodes()
            self._slots = [_Slot(index) for index in range(workers)]
            for slot, node in zip(self._slots, itertools.cycle(nodes), strict=False):
                self._start(slot, node)
            self._await_start(start_timeout_s)
        except BaseException:
            self.close()
            raise
        logger.info(
            "ray backend %s: %d workers on %s",
            self._run_id,
            workers,
            ", ".join(sorted({slot.info.get("node_ip", "?") for slot in self._slots})),
        )

    @classmethod
    def from_settings(
        cls,
        settings: BackendSettings,
        database_path: Path,
        task_settings: TaskSettings,
        landmark_map: LandmarkMap | None = None,
    ) -> RayBackend:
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
    def parallelism(self) -> int:
        return len(self._slots)

    @property
    def run_id(self) -> str:
        """Tag of this backend's actors on the cluster (``cloudvslam-<run_id>-worker-...``)."""
        return self._run_id

    # ---- one round ---------------------------------------------------------------------

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        started = time.perf_counter()
        deadline = None if deadline_s is None else started + deadline_s
        self._round += 1
        self._counts["rounds"] += 1
        if not tasks:
            return SearchRound([], elapsed_ms=0.0)
        self._housekeeping()
        features_ref = self._features_ref(query)
        # Plain tuples travel through Ray's msgpack path; dataclasses would be pickled per call.
        header = (query.frame_index, query.timestamp_ns, astuple(query.camera))
        pending = {task.part: task for task in tasks}
        retries: collections.Counter = collections.Counter()
        calls: dict[Any, _Call] = {}
        results: dict[int, TaskResult] = {}

        def send(parts: list[SearchTask], targets: list[_Slot]) -> None:
            # Rotate the first target each round so that small rounds do not always land on
            # the same workers; consecutive slots sit on different nodes (round-robin start).
            by_slot: dict[int, list[SearchTask]] = collections.defaultdict(list)
            for position, task in enumerate(parts):
                by_slot[(position + self._round) % len(targets)].append(task)
            for position, slot_tasks in by_slot.items():
                slot = targets[position]
                ref = slot.handle.search.remote(
                    self._round,
                    header,
                    features_ref,
                    [(task.part, task.landmark_ids) for task in slot_tasks],
                    slot.last_round_trip_ms,
                )
                calls[ref] = _Call(
                    slot,
                    slot.generation,
                    [task.part for task in slot_tasks],
                    self._round,
                    time.perf_counter(),
                )
                slot.calls += 1

        def idle() -> list[_Slot]:
            busy = {id(call.slot) for call in calls.values()}
            return [slot for slot in self._slots if slot.available and id(slot) not in busy]

        available = [slot for slot in self._slots if slot.available]
        if not available:
            available = self._wait_for_workers(deadline)
        if not available:
            self._counts["partial_rounds"] += 1
            return SearchRound(
                [],
                partial=True,
                missing_parts=sorted(pending),
                elapsed_ms=(time.perf_counter() - started) * 1e3,
            )
        send(list(tasks), available)

        hedge_at = None
        if deadline_s is not None and self._hedge_after > 0:
            hedge_at = started + self._hedge_after * deadline_s
        while pending:
            now = time.perf_counter()
            if deadline is not None and now >= deadline:
                break
            if hedge_at is not None and now >= hedge_at:
                hedge_at = None
                targets = idle()
                late = sorted(pending) if targets else []
                if late:
                    for part in late:
                        retries[part] += 1
                    self._counts["hedged_parts"] += len(late)
                    send([pending[part] for part in late], targets)
                continue
            in_flight = [ref for ref, call in calls.items() if set(call.parts) & pending.keys()]
            if not in_flight:
                # Every worker that held a missing part failed; wait for a replacement.
                targets = self._wait_for_workers(deadline)
                if not targets:
                    break
                for part in pending:
                    retries[part] += 1
                send(list(pending.values()), targets)
                continue
            # Wait for all answers at once (one call, not one per answer), but look every
            # POLL_S at what has come so that a dead worker's parts move on quickly.
            limits = [limit - now for limit in (deadline, hedge_at) if limit is not None]
            timeout = max(0.0, min([*limits, POLL_S]))
            done, _ = ray.wait(in_flight, num_returns=len(in_flight), timeout=timeout)
            for ref in done:
                call = calls.pop(ref)
                answered = self._collect(ref, call, pending, results, retries)
                if answered is None:  # the worker failed: its missing parts go elsewhere
                    orphans = [pending[part] for part in call.parts if part in pending]
                    targets = idle() or [slot for slot in self._slots if slot.state == "live"]
                    if orphans and targets:
                        for task in orphans:
                            retries[task.part] += 1
                        send(orphans, targets)

        for ref, call in calls.items():  # still running: the answer comes too late for this round
            if call.generation != call.slot.generation:
                continue  # sent to an actor that has been replaced since
            slot = call.slot
            slot.late_calls += 1
            slot.outstanding[ref] = call
            with contextlib.suppress(Exception):
                ray.cancel(ref)
            if slot.probe_ref is None:
                slot.probe_ref, slot.probe_sent = slot.handle.stats.remote(), time.perf_counter()
        partial = bool(pending)
        self._counts["retries"] += sum(retries.values())
        self._counts["partial_rounds"] += partial
        return SearchRound(
            results=list(results.values()),
            partial=partial,
            missing_parts=sorted(pending),
            retries=sum(retries.values()),
            elapsed_ms=(time.perf_counter() - started) * 1e3,
        )

    def _collect(
        self,
        ref: Any,
        call: _Call,
        pending: dict[int, SearchTask],
        results: dict[int, TaskResult],
        retries: collections.Counter,
    ) -> bool | None:
        """Take a finished call's answers; None when the worker failed (it is replaced)."""
        slot = call.slot
        current = call.generation == slot.generation  # else sent to an actor replaced since
        try:
            round_id, answers = ray.get(ref)
        except ray.exceptions.RayTaskError as error:  # our code raised on the worker: a bug
            logger.error("%s failed on parts %s: %s", slot.label, call.parts, error)
            for part in call.parts:
                if part in pending:
                    results[part] = TaskResult(
                        part, [], slot.label, slot.node.label if slot.node else "", error=str(error)
                    )
                    del pending[part]
            return False
        except ray.exceptions.RayError as error:
            if current:
                self._replace(slot, f"{type(error).__name__}: {error}")
            return None
        if current:
            self._record_round_trip(slot, call)
        if round_id != call.round_id:  # cannot happen with per-round calls; never mix rounds
            logger.error("%s answered round %d in round %d", slot.label, round_id, call.round_id)
            return False
        for answer in answers:
            if answer.part in pending:
                answer.retries = retries.get(answer.part, 0)
                results[answer.part] = answer
                del pending[answer.part]
        return True

    def _record_round_trip(self, slot: _Slot, call: _Call) -> None:
        milliseconds = (time.perf_counter() - call.sent) * 1e3
        slot.last_round_trip_ms = milliseconds
        slot.round_trips.append(milliseconds)

    def _features_ref(self, query: QueryFeatures) -> Any:
        """The object-store reference of this frame's features: put once per frame (the
        localizer's later rounds of the same frame pass the same features object), so that each
        node fetches them once however many of its workers search."""
        features = query.features
        if self._features is not None and self._features[0]() is features:
            return self._features[1]
        try:
            ref = ray.put(features)
        except ray.exceptions.RayError as error:
            raise BackendError(f"cannot put frame {query.frame_index} into Ray: {error}") from None
        self._features = (weakref.ref(features), ref)
        self.wire.frames += 1
        self.wire.query_bytes += wire_bytes(query)
        return ref

    # ---- workers -----------------------------------------------------------------------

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
                scheduling_strategy=NodeAffinitySchedulingStrategy(node.node_id, soft=True)
            ).remote(self._database_path)
        return self._node_maps[node.node_id], f"path {self._database_path} (read on {node.ip})"

    def _start(self, slot: _Slot, node: NodeInfo) -> None:
        slot.name = f"{ACTOR_PREFIX}-{self._run_id}-worker-{slot.index}-g{slot.generation}"
        landmark_map, source = self._map_for(node)
        options: dict[str, Any] = {
            "name": slot.name,
            "namespace": NAMESPACE,
            # Hard affinity: the backend picks the node; a dead node fails the start, and the
            # slot is started again elsewhere.
            "scheduling_strategy": NodeAffinitySchedulingStrategy(node.node_id, soft=False),
            "runtime_env": {"env_vars": WORKER_ENV},
        }
        if self._node_resource:
            options["resources"] = {self._node_resource: 0.001}
        slot.handle = SearchWorker.options(**options).remote(
            slot.label, slot.generation, landmark_map, self._task_settings, source
        )
        slot.ready_ref = slot.handle.ready.remote()
        slot.node, slot.state, slot.started_at = node, "starting", time.perf_counter()
        slot.info = {}

    def _await_start(self, timeout_s: float) -> None:
        refs = {slot.ready_ref: slot for slot in self._slots}
        done, waiting = ray.wait(list(refs), num_returns=len(refs), timeout=timeout_s)
        for ref in done:
            slot = refs[ref]
            try:
                self._ready(slot, ray.get(ref))
            except ray.exceptions.RayError as error:
                raise BackendError(
                    f"{slot.label} failed to start on {slot.node.ip if slot.node else '?'}: "
                    f"{_gist(error)}"
                ) from None
        if waiting:
            labels = ", ".join(refs[ref].label for ref in waiting)
            raise BackendError(
                f"Ray workers {labels} did not start within {timeout_s:.0f} s; does every node "
                "have cloudvslam installed in the same Python environment, and "
                + (
                    f"the resource {self._node_resource!r}?"
                    if self._node_resource
                    else "enough memory?"
                )
            )

    def _ready(self, slot: _Slot, info: dict) -> None:
        slot.info, slot.state, slot.ready_ref = info, "live", None

    def _housekeeping(self) -> None:
        """Non-blocking: take started workers, drop late answers, replace silent workers."""
        now = time.perf_counter()
        for slot in self._slots:
            if slot.state == "starting":
                done, _ = ray.wait([slot.ready_ref], timeout=0)
                if done:
                    self._finish_start(slot)
            elif slot.state == "failed" and now >= slot.retry_at:
                self._restart(slot)
            if slot.state == "live":
                self._check_late(slot, now)

    def _check_late(self, slot: _Slot, now: float) -> None:
        """Drop the late calls that ended; judge the worker by its health check."""
        if slot.outstanding:
            done, _ = ray.wait(list(slot.outstanding), num_returns=len(slot.outstanding), timeout=0)
            for ref in done:
                call = slot.outstanding.pop(ref)
                try:
                    ray.get(ref)
                    self._record_round_trip(slot, call)
                except (ray.exceptions.TaskCancelledError, ray.exceptions.RayTaskError):
                    pass  # cancelled as too late; or a bug, logged in its own round
                except ray.exceptions.RayError as error:
                    self._replace(slot, f"{type(error).__name__}: {error}")
                    return
        if slot.probe_ref is not None:
            done, _ = ray.wait([slot.probe_ref], timeout=0)
            if done:
                try:
                    ray.get(slot.probe_ref)
                    slot.probe_ref = None
                except ray.exceptions.RayError as error:
                    self._replace(slot, f"{type(error).__name__}: {error}")
                    return
            elif now - slot.probe_sent > self._unresponsive_s:
                self._replace(
                    slot, f"no answer to a health check for {now - slot.probe_sent:.0f} s"
                )
                return
        oldest = min((call.sent for call in slot.outstanding.values()), default=now)
        if now - oldest > STUCK_CALL_S:
            self._replace(slot, f"a call has been running for {now - oldest:.0f} s")

    def _finish_start(self, slot: _Slot) -> None:
        try:
            self._ready(slot, ray.get(slot.ready_ref))
            logger.info("%s (generation %d) is up on %s", slot.label, slot.generation, slot.node)
        except ray.exceptions.RayError as error:
            slot.state, slot.retry_at = "failed", time.perf_counter() + RETRY_START_S
            slot.last_error = _gist(error)
            logger.warning("%s failed to start: %s", slot.label, slot.last_error)
            if slot.node is not None:
                self._suspect_nodes[slot.node.node_id] = time.perf_counter()

    def _replace(self, slot: _Slot, reason: str) -> None:
        """Kill the slot's actor (if it still runs at all) and start a new one elsewhere."""
        logger.warning(
            "%s on %s failed (%s); starting a replacement",
            slot.label,
            slot.node.ip if slot.node else "?",
            _gist(reason),
        )
        slot.last_error = _gist(reason)
        if slot.node is not None:
            self._suspect_nodes[slot.node.node_id] = time.perf_counter()
        with contextlib.suppress(Exception):
            ray.kill(slot.handle, no_restart=True)
        self._counts["replacements"] += 1
        slot.restarts += 1
        slot.outstanding.clear()
        slot.probe_ref = None
        self._restart(slot)

    def _restart(self, slot: _Slot) -> None:
        slot.generation += 1
        try:
            node = self._placement_for_replacement()
        except BackendError as error:
            slot.state, slot.retry_at = "failed", time.perf_counter() + RETRY_START_S
            slot.last_error = str(error)
            return
        self._start(slot, node)

    def _placement_for_replacement(self) -> NodeInfo:
        """The alive node with the fewest workers, avoiding nodes that just lost one."""
        now = time.perf_counter()
        nodes = self._eligible_nodes()
        trusted = [
            node
            for node in nodes
            if now - self._suspect_nodes.get(node.node_id, -SUSPECT_NODE_S) >= SUSPECT_NODE_S
        ]
        load = collections.Counter(
            slot.node.node_id for slot in self._slots if slot.node and slot.state != "failed"
        )
        return min(trusted or nodes, key=lambda node: (load[node.node_id], node.ip))

    def _wait_for_workers(self, deadline: float | None) -> list[_Slot]:
        """Wait (until ``deadline``, or the start timeout) for any worker to become available."""
        limit = time.perf_counter() + START_TIMEOUT_S if deadline is None else deadline
        while True:
            self._housekeeping()
            available = [slot for slot in self._slots if slot.available]
            if available:
                return available
            watched = [slot.ready_ref for slot in self._slots if slot.state == "starting"]
            watched += [ref for slot in self._slots for ref in slot.outstanding]
            watched += [slot.probe_ref for slot in self._slots if slot.probe_ref is not None]
            remaining = limit - time.perf_counter()
            if remaining <= 0:
                if deadline is None:
                    raise BackendError("no Ray worker answered or started within the timeout")
                return []
            if watched:
                ray.wait(watched, num_returns=1, timeout=min(remaining, RETRY_START_S))
            else:
                time.sleep(min(remaining, 0.05))

    # ---- the rest of the interface -----------------------------------------------------

    def cloud_extractor(self, feature_settings: FeatureSettings, codec: str = "jpeg"):
        """A feature extractor that ships images to a cloud actor running ORB (the paper's
        split), for ``Localizer(extractor=...)``; see ``ray_features``."""
        from cloudvslam.backends.ray_features import CloudFeatureExtractor, start_feature_service

        if self._feature_service is None:
            self._feature_service = start_feature_service(feature_settings, self._run_id)
        self.wire.extract_on = "cloud"
        return CloudFeatureExtractor(self._feature_service, codec, self, feature_settings)

    def describe(self) -> dict:
        nodes = list_nodes() if ray.is_initialized() else []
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
            "workers": [self._describe_slot(slot) for slot in self._slots],
            "rounds": self._counts["rounds"],
            "partial_rounds": self._counts["partial_rounds"],
            "retries": self._counts["retries"],
            "hedged_parts": self._counts["hedged_parts"],
            "replacements": self._counts["replacements"],
            "wire": self.wire.to_dict(),
        }

    def _describe_slot(self, slot: _Slot) -> dict:
        return {
            "worker": slot.label,
            "name": slot.name,
            "node": slot.info.get("node_ip") or (slot.node.ip if slot.node else None),
            "node_id": slot.info.get("node_id") or (slot.node.node_id if slot.node else None),
            "state": slot.state,
            "alive": slot.state == "live",
            "ready": slot.state == "live",
            "generation": slot.generation,
            "restarts": slot.restarts,
            "pid": slot.info.get("pid"),
            "landmarks": slot.info.get("landmarks"),
            "bytes": slot.info.get("bytes"),
            "shared_map": slot.info.get("shared_map"),
            "kernel": slot.info.get("kernel"),
            "map_source": slot.info.get("map_source"),
            "calls": slot.calls,
            "late_calls": slot.late_calls,
            "round_trip_ms": percentiles(slot.round_trips),
            "last_error": slot.last_error,
        }

    def worker_names(self) -> list[str]:
        """Names of the current worker actors (``ray.get_actor(name, namespace=NAMESPACE)``)."""
        return [slot.name for slot in self._slots]

    def close(self) -> None:
        if self._connection is None:
            return
        if ray.is_initialized():
            for slot in self._slots:
                if slot.handle is not None:
                    with contextlib.suppress(Exception):
                        ray.kill(slot.handle, no_restart=True)
            if self._feature_service is not None:
                with contextlib.suppress(Exception):
                    ray.kill(self._feature_service, no_restart=True)
        self._slots, self._feature_service, self._features = [], None, None
        self._map_ref, self._node_maps = None, {}
        self._connection.disconnect()
        self._connection = None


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
