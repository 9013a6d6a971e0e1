"""The master side of the search over ROS topics, as a transport of the round engine.

The master (inside whichever process localizes) knows the workers from their heartbeats on
``<namespace>/workers``. Per round it publishes the query features once on
``<namespace>/features`` and the assignment of parts to workers on ``<namespace>/assignments``;
each worker answers every part it was given on ``<namespace>/results``. The round engine
(``search.rounds``) decides the assignment and re-sends the parts of a worker that is no longer
live; this class only moves bytes and says which workers are live. Answers carry the engine's
round key (session and round on the wire), so late answers of earlier rounds are discarded.
The task settings and the database fingerprint go out latched on ``<namespace>/settings``; a
worker counts as live only once it holds the same database and settings and the links both
ways are up. ROS 1 (``cloudvslam.ros.backend``) and ROS 2 (``cloudvslam.ros2.backend``) give
it their links.
"""

from __future__ import annotations

import hashlib
import json
import logging
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Protocol

from cloudvslam.errors import BackendError
from cloudvslam.ros.common.worker import settings_to_json
from cloudvslam.ros.wire import (
    Assignment,
    Heartbeat,
    RoundId,
    WireError,
    decode_result,
    encode_assignment,
    encode_features,
)
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT_S = 0.5
STARTUP_TIMEOUT_S = 60.0
_KEPT_ROUNDS = 64


class MasterLinks(Protocol):
    """What the master needs from its node layer."""

    def publish_settings(self, text: str) -> None:
        """Publish latched (ROS 1) / transient-local (ROS 2), so late workers get it."""
        ...

    def publish_features(self, data: bytes) -> None: ...

    def publish_assignment(self, data: bytes) -> None: ...

    def connected_to(self, node_name: str) -> bool:
        """Whether this side's links to that worker node are up (both publishers reach it,
        the results subscription hears it)."""
        ...

    def running(self) -> bool: ...

    def close(self) -> None: ...


@dataclass
class _WorkerState:
    heartbeat: Heartbeat
    last_seen: float
    mismatch_logged: bool = False


class SearchMaster:
    """The transport: heartbeats in, features and assignments out, results in.

    Args:
        links: Publishing and connection checks, from the node layer. The node layer hands
            the results and heartbeat messages to ``on_result`` and ``on_heartbeat``.
        task_settings: Matching and verification settings, sent to the workers.
        fingerprint: ``map_fingerprint`` of the database; workers holding another are ignored.
        name: The backend's name (``ros``, ``ros2``).
        namespace: Where the search topics are (reported by ``describe``).
        heartbeat_timeout_s: A worker silent this long is no longer live.
    """

    def __init__(
        self,
        links: MasterLinks,
        task_settings: TaskSettings,
        fingerprint: str,
        name: str,
        namespace: str,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
    ) -> None:
        self.links = links
        self.name = name
        self.namespace = namespace
        self._fingerprint = fingerprint
        self._heartbeat_timeout_s = heartbeat_timeout_s
        self._workers: dict[int, _WorkerState] = {}
        self._answers: list[TransportEvent] = []
        self._published: OrderedDict[RoundKey, None] = OrderedDict()
        self._attempts: Counter = Counter()
        self._condition = threading.Condition()
        settings_json = settings_to_json(task_settings)
        self._settings_hash = hashlib.blake2b(
            json.dumps(settings_json, sort_keys=True).encode(), digest_size=6
        ).hexdigest()
        self._settings_text = json.dumps(
            {
                "task_settings": settings_json,
                "fingerprint": fingerprint,
                "hash": self._settings_hash,
            }
        )

    def start(self, expected_workers: int, startup_timeout_s: float) -> None:
        """Publish the settings and wait for ``expected_workers`` (at most the timeout).

        Raises:
            BackendError: If no worker came.
        """
        if expected_workers < 1:
            raise BackendError(
                f"the {self.name} backend needs at least 1 worker, got {expected_workers}"
            )
        self.links.publish_settings(self._settings_text)
        live = self.wait_for_count(expected_workers, startup_timeout_s)
        if not live:
            self.close()
            command = "ros2" if self.name == "ros2" else "ros"
            raise BackendError(
                f"no search worker on {self.namespace} within {startup_timeout_s:.0f} s; start "
                f"`cloudvslam {command} worker --id K --db MAP` nodes with the same database"
            )
        if len(live) < expected_workers:
            logger.warning(
                "%d of %d search workers after %.0f s; going on with them",
                len(live),
                expected_workers,
                startup_timeout_s,
            )

    # The Transport protocol.

    def workers(self) -> list[WorkerKey]:
        """Ids of the workers that are up, connected and hold our database and settings."""
        now = time.monotonic()
        with self._condition:
            states = [
                (worker, state)
                for worker, state in self._workers.items()
                if now - state.last_seen <= self._heartbeat_timeout_s
            ]
        return sorted(worker for worker, state in states if self._usable(state))

    def wait_for_count(self, count: int, timeout_s: float) -> list[WorkerKey]:
        """Wait until ``count`` workers are live, at most ``timeout_s``; return the live ones."""
        give_up = time.monotonic() + timeout_s
        while len(live := self.workers()) < count and time.monotonic() < give_up:
            if not self.links.running():
                break
            time.sleep(0.02)
        return live

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        return self.wait_for_count(1, timeout_s)

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        round_id = RoundId(round_key.engine, round_key.number)
        if round_key not in self._published:
            self._published[round_key] = None
            while len(self._published) > _KEPT_ROUNDS:
                self._published.popitem(last=False)
            self.links.publish_features(encode_features(round_id, query))
        entries = []
        for worker, tasks in work.items():
            for task in tasks:
                attempt = self._attempts[(round_key, task.part)]
                self._attempts[(round_key, task.part)] += 1
                entries.append(Assignment(int(worker), task, attempt))
        self.links.publish_assignment(encode_assignment(round_id, entries))

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        with self._condition:
            if not self._answers:
                self._condition.wait(timeout_s)
            events, self._answers = self._answers, []
        return events

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        # Workers skip tasks of rounds older than the newest they saw from this master.
        for key in [key for key in self._attempts if key[0] == round_key]:
            del self._attempts[key]

    # Callbacks of the node layer.

    def on_result(self, data: bytes) -> None:
        try:
            answer = decode_result(data, worker_label="")
        except WireError as error:
            logger.warning("ignoring a results message: %s", error)
            return
        answer.result.worker = f"{self.name}-{answer.worker}"
        key = RoundKey(answer.round_id.session, answer.round_id.round)
        with self._condition:
            self._answers.append(Answer(key, answer.worker, [answer.result]))
            self._condition.notify_all()

    def on_heartbeat(self, text: str) -> None:
        try:
            heartbeat = Heartbeat.from_json(text)
        except WireError as error:
            logger.warning("ignoring a heartbeat: %s", error)
            return
        with self._condition:
            state = self._workers.get(heartbeat.worker)
            if state is None:
                state = self._workers[heartbeat.worker] = _WorkerState(heartbeat, time.monotonic())
                logger.info(
                    "search worker %d on %s (pid %d)",
                    heartbeat.worker,
                    heartbeat.node,
                    heartbeat.pid,
                )
            state.heartbeat, state.last_seen = heartbeat, time.monotonic()
            if heartbeat.fingerprint != self._fingerprint and not state.mismatch_logged:
                logger.error(
                    "worker %d on %s holds another database (%s, ours %s); ignoring it",
                    heartbeat.worker,
                    heartbeat.node,
                    heartbeat.fingerprint,
                    self._fingerprint,
                )
                state.mismatch_logged = True
            self._condition.notify_all()

    def _usable(self, state: _WorkerState) -> bool:
        heartbeat = state.heartbeat
        return (
            heartbeat.connected
            and heartbeat.fingerprint == self._fingerprint
            and heartbeat.extra.get("settings") == self._settings_hash
            and (not heartbeat.ros_name or self.links.connected_to(heartbeat.ros_name))
        )

    def describe(self) -> dict:
        now = time.monotonic()
        with self._condition:
            states = sorted(self._workers.items())
        workers = [
            {
                "worker": f"{self.name}-{worker}",
                "node": state.heartbeat.node,
                "pid": state.heartbeat.pid,
                "alive": now - state.last_seen <= self._heartbeat_timeout_s,
                "ready": self._usable(state),
                "landmarks": state.heartbeat.landmarks,
                "kernel": state.heartbeat.kernel,
                "tasks_done": state.heartbeat.tasks_done,
                "last_seen_s": round(now - state.last_seen, 3),
            }
            for worker, state in states
        ]
        return {"backend": self.name, "namespace": self.namespace, "workers": workers}

    def close(self) -> None:
        self.links.close()
