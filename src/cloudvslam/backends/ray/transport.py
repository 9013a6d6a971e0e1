"""The cluster transport: search tasks run on one Ray actor per node of a cluster.

The ``workers`` of the paper are slots spread round-robin over the eligible nodes; each node
runs one ``NodeWorker`` actor holding the map once, with a thread per slot placed there (the
``ActorPool`` of ``actors.py`` starts them and keeps them alive). A round is one actor call per
busy node carrying the parts of all its slots, so its fan-out costs about one actor round trip
however many workers there are. The round engine (``search.rounds``) decides which slot gets
which part, re-sends parts of lost slots and stops at the deadline; this module only moves the
calls and their answers.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
import time
import uuid
from collections.abc import Collection, Mapping
from dataclasses import astuple
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import numpy as np
import ray

from cloudvslam.backends.ray.actors import (
    RETRY_START_S,
    UNRESPONSIVE_S,
    ActorPool,
    Call,
    MapSource,
    NodeActor,
    gist,
)
from cloudvslam.backends.ray.deploy import job_runtime_env
from cloudvslam.backends.ray.runtime import NAMESPACE, RayConnection, connect, list_nodes
from cloudvslam.backends.ray.wire_stats import WireStats
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey, WorkerLost
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

MAP_MODES = ("object_store", "path")
START_TIMEOUT_S = 120.0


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
        self._address = address
        self._map_mode = map_mode
        self._run_id = uuid.uuid4().hex[:8]
        self._calls: dict[Any, Call] = {}
        self._events: list[TransportEvent] = []
        self._map_bytes = 0
        self.wire = WireStats()
        # Several robots' rounds may use one transport from their threads; Ray calls are
        # made and collected under this lock, waited for without it.
        self._lock = threading.RLock()
        self._connection: RayConnection | None = connect(address, runtime_env=job_runtime_env())
        try:
            map_ref = None
            if map_mode == "object_store":
                landmark_map = landmark_map or LandmarkMap.load(Path(self._database_path))
                map_ref = ray.put(landmark_map)
                self._map_bytes = landmark_map.nbytes()
            self._pool = ActorPool(
                self._run_id,
                task_settings,
                MapSource(self._database_path, map_ref),
                node_resource,
                unresponsive_s,
            )
            self._pool.start(workers, start_timeout_s)
        except BaseException:
            self.close()
            raise
        logger.info(
            "ray backend %s: %d workers on %s",
            self._run_id,
            workers,
            ", ".join(sorted(actor.node.ip for actor in self._pool.actors())),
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
            return self._pool.usable_slots()

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        with self._lock:
            self._send(round_key, query, work)

    def _send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        by_actor: dict[int, tuple[NodeActor, list]] = {}
        for slot, tasks in work.items():
            actor = self._pool.actor_of(int(slot))
            entries = by_actor.setdefault(id(actor), (actor, []))[1]
            entries.extend((int(slot), task.part, task.landmark_ids) for task in tasks)
        header = (query.frame_index, query.timestamp_ns, astuple(query.camera))
        keypoints = np.ascontiguousarray(query.features.keypoints_uv, dtype=np.float32)
        descriptors = np.ascontiguousarray(query.features.descriptors, dtype=np.uint8)
        key = (round_key.engine, round_key.number)
        self._count_query(query)
        for actor, entries in by_actor.values():
            try:
                ref = actor.handle.search.remote(key, header, keypoints, descriptors, entries)
            except ray.exceptions.RayError as error:
                self._events.extend(
                    WorkerLost(slot, f"cannot send ({error})") for slot, _, _ in entries
                )
                continue
            parts: dict[int, list[int]] = collections.defaultdict(list)
            for slot, part, _ in entries:
                parts[slot].append(part)
            self._calls[ref] = Call(actor, actor.generation, round_key, parts, time.perf_counter())
            actor.calls += 1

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
                if call is not None and not call.void:
                    self._collect(ref, call)
            events, self._events = self._events, []
        return events

    def _housekeeping(self) -> None:
        """The pool's checks; calls of replaced actors are dropped (their slots were lost)."""
        self._pool.housekeeping()
        self._events.extend(self._pool.take_events())
        self._calls = {ref: call for ref, call in self._calls.items() if not call.void}

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        give_up = time.perf_counter() + timeout_s
        while True:
            with self._lock:
                self._housekeeping()
                usable = self._pool.usable_slots()
                watched = self._pool.waiting_refs()
            remaining = give_up - time.perf_counter()
            if usable or remaining <= 0:
                return usable
            if watched:
                ray.wait(watched, num_returns=1, timeout=min(remaining, RETRY_START_S))
            else:
                time.sleep(min(remaining, 0.05))

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        with self._lock:
            self._abandon(round_key, workers)

    def _abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        actors = {id(actor): actor for actor in map(self._pool.actor_of, map(int, workers))}
        key = (round_key.engine, round_key.number)
        for actor in actors.values():
            if actor.state != "live":
                continue
            with contextlib.suppress(ray.exceptions.RayError):
                actor.handle.abandon.remote(key)
            late = {
                ref: call
                for ref, call in self._calls.items()
                if call.round_key == round_key and call.actor is actor
            }
            for ref in late:
                del self._calls[ref]
            self._pool.mark_late(actor, {ref: call for ref, call in late.items() if not call.void})

    # ---- answers ------------------------------------------------------------------------

    def _collect(self, ref: Any, call: Call) -> None:
        actor = call.actor
        try:
            key, answers = ray.get(ref)
        except ray.exceptions.RayTaskError as error:  # our code raised on the worker: a bug
            logger.error("%s failed on slots %s: %s", actor.node.ip, call.slots, error)
            self._events.extend(
                Answer(
                    call.round_key,
                    slot,
                    [
                        TaskResult(part, [], f"ray-{slot}", actor.node.ip, error=gist(error))
                        for part in parts
                    ],
                )
                for slot, parts in call.parts.items()
            )
            return
        except ray.exceptions.RayError as error:
            self._pool.replace(actor, f"{type(error).__name__}: {error}")
            self._events.extend(self._pool.take_events())
            return
        actor.round_trips.append((time.perf_counter() - call.sent) * 1e3)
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

    # ---- the rest -----------------------------------------------------------------------

    def describe(self) -> dict:
        nodes = list_nodes() if ray.is_initialized() else []
        with self._lock:
            return {
                "backend": self.name,
                "address": self._address,
                "namespace": NAMESPACE,
                "run": self._run_id,
                "map_mode": self._map_mode,
                "map_bytes": self._map_bytes,
                "nodes": [
                    {
                        "node_id": node.node_id,
                        "ip": node.ip,
                        "alive": node.alive,
                        "head": node.is_head,
                    }
                    for node in nodes
                ],
                "workers": [actor.describe_slot(slot) for slot, actor in self._pool.slot_actors()],
                "actors": [actor.describe() for actor in self._pool.actors()],
                "replacements": self._pool.replacements,
                "wire": self.wire.to_dict(),
            }

    def worker_names(self) -> list[str]:
        """Names of the current search actors (``ray.get_actor(name, namespace=NAMESPACE)``)."""
        return [actor.name for actor in self._pool.actors()]

    def close(self) -> None:
        if self._connection is None:
            return
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.close()
        self._calls = {}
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
