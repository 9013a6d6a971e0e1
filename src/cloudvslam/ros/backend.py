"""``--backend ros``: the paper's MPI-like master/worker search over ROS topics.

The master (this backend, inside whichever process localizes) knows the workers from their
heartbeats on ``<namespace>/workers``. Per round it publishes the query features once on
``<namespace>/features`` and the assignment of the parts to the live workers on
``<namespace>/assignments``; each worker answers every part it was given on
``<namespace>/results``. A part whose worker is no longer live is given to another live
worker (a retry): a worker that died is noticed at once (its connections close), one that
hangs when its heartbeats stop. Parts without an answer at the deadline make the round
partial.
Answers carry the master's session and round ids, so late answers of earlier rounds are
discarded. The task settings and the database fingerprint go out latched on
``<namespace>/settings``; a worker counts as live only once it holds the same database and
settings and its subscriptions are connected.
"""

from __future__ import annotations

import hashlib
import json
import logging
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import rospy
from std_msgs.msg import String, UInt8MultiArray

from cloudvslam.backends.base import SearchRound
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.ros import SEARCH_NAMESPACE
from cloudvslam.ros.node import init_node
from cloudvslam.ros.wire import (
    Assignment,
    Heartbeat,
    RoundId,
    WireError,
    decode_result,
    encode_assignment,
    encode_features,
    map_fingerprint,
)
from cloudvslam.ros.worker import BUFFER_BYTES, settings_to_json, topic_names
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT_S = 0.5
STARTUP_TIMEOUT_S = 60.0
_POLL_S = 0.02


@dataclass
class _WorkerState:
    heartbeat: Heartbeat
    last_seen: float
    mismatch_logged: bool = False


@dataclass
class _Round:
    round_id: RoundId
    pending: dict[int, SearchTask]
    owner: dict[int, int] = field(default_factory=dict)
    attempts: dict[int, int] = field(default_factory=dict)
    results: dict[int, TaskResult] = field(default_factory=dict)


class RosBackend:
    """The master side of the ROS search.

    Args:
        task_settings: Matching and verification settings, sent to the workers.
        fingerprint: ``map_fingerprint`` of the database; workers holding another are ignored.
        parallelism: Parts the full-database search is split into, and the number of workers
            to wait for at start. It does not follow the live worker count, so that results
            do not depend on which workers happen to be up.
        namespace: Where the search topics are.
        heartbeat_timeout_s: A worker silent this long is dead; its parts go to another.
        startup_timeout_s: How long to wait for ``parallelism`` workers at start (then go on
            with those that came; raise if none did).

    Raises:
        BackendError: If no worker shows up within ``startup_timeout_s``.
    """

    name = "ros"

    def __init__(
        self,
        task_settings: TaskSettings,
        fingerprint: str,
        parallelism: int = 9,
        namespace: str = SEARCH_NAMESPACE,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        startup_timeout_s: float = STARTUP_TIMEOUT_S,
    ) -> None:
        if parallelism < 1:
            raise BackendError(f"the ros backend needs at least 1 part, got {parallelism}")
        init_node("cloudvslam_master", anonymous=True)
        self._parallelism = parallelism
        self._fingerprint = fingerprint
        self._heartbeat_timeout_s = heartbeat_timeout_s
        self._session = random.getrandbits(63)
        self._round_number = 0
        self._round: _Round | None = None
        self._workers: dict[int, _WorkerState] = {}
        self._condition = threading.Condition()
        self.stale_answers = 0
        self.namespace = namespace
        settings_json = settings_to_json(task_settings)
        self._settings_hash = hashlib.blake2b(
            json.dumps(settings_json, sort_keys=True).encode(), digest_size=6
        ).hexdigest()
        topics = topic_names(namespace)
        self._settings_publisher = rospy.Publisher(
            topics["settings"], String, queue_size=1, latch=True
        )
        self._settings_publisher.publish(
            String(
                data=json.dumps(
                    {
                        "task_settings": settings_json,
                        "fingerprint": fingerprint,
                        "hash": self._settings_hash,
                    }
                )
            )
        )
        self._features = rospy.Publisher(
            topics["features"], UInt8MultiArray, queue_size=10, tcp_nodelay=True
        )
        self._assignments = rospy.Publisher(
            topics["assignments"], UInt8MultiArray, queue_size=10, tcp_nodelay=True
        )
        self._subscribers = [
            rospy.Subscriber(
                topics["results"],
                UInt8MultiArray,
                self._on_result,
                queue_size=1000,
                buff_size=BUFFER_BYTES,
                tcp_nodelay=True,
            ),
            rospy.Subscriber(topics["workers"], String, self._on_heartbeat, queue_size=100),
        ]
        live = self.wait_for_workers(parallelism, startup_timeout_s)
        if not live:
            self.close()
            raise BackendError(
                f"no search worker on {namespace} within {startup_timeout_s:.0f} s; start "
                "`cloudvslam ros worker --id K --db MAP` nodes with the same database"
            )
        if len(live) < parallelism:
            logger.warning(
                "%d of %d search workers after %.0f s; going on with them",
                len(live),
                parallelism,
                startup_timeout_s,
            )

    @classmethod
    def from_settings(
        cls,
        settings: BackendSettings,
        database_path: Path,
        task_settings: TaskSettings,
        landmark_map: LandmarkMap | None = None,
    ) -> RosBackend:
        """``settings.workers`` is the part count; ``settings.address`` a ROS master URI."""
        import os

        if settings.address:
            os.environ["ROS_MASTER_URI"] = settings.address
        landmark_map = landmark_map or LandmarkMap.load(database_path)
        fingerprint = map_fingerprint(
            landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
        )
        return cls(task_settings, fingerprint, parallelism=settings.workers)

    @property
    def parallelism(self) -> int:
        return self._parallelism

    def live_workers(self) -> list[int]:
        """Ids of the workers that are up, connected and hold our database and settings."""
        now = time.monotonic()
        with self._condition:
            return sorted(
                worker
                for worker, state in self._workers.items()
                if now - state.last_seen <= self._heartbeat_timeout_s and self._usable(state)
            )

    def wait_for_workers(self, count: int, timeout_s: float) -> list[int]:
        """Wait until ``count`` workers are live, at most ``timeout_s``; return the live ones."""
        give_up = time.monotonic() + timeout_s
        while len(live := self.live_workers()) < count and time.monotonic() < give_up:
            if rospy.is_shutdown():
                break
            time.sleep(_POLL_S)
        return live

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        started = time.perf_counter()
        deadline = None if deadline_s is None else started + deadline_s
        with self._condition:
            self._round_number += 1
            current = _Round(
                RoundId(self._session, self._round_number), {task.part: task for task in tasks}
            )
            self._round = current
        if not tasks:
            return SearchRound([], elapsed_ms=(time.perf_counter() - started) * 1e3)
        live = self.live_workers()
        if not live:
            wait = STARTUP_TIMEOUT_S if deadline is None else deadline - time.perf_counter()
            live = self.wait_for_workers(1, max(0.0, wait))
        self._features.publish(UInt8MultiArray(data=encode_features(current.round_id, query)))
        retries = 0
        if live:
            self._assign(current, list(tasks), live, retry=False)
        while True:
            with self._condition:
                if not current.pending:
                    break
                remaining = None if deadline is None else deadline - time.perf_counter()
                if remaining is not None and remaining <= 0:
                    break
                self._condition.wait(_POLL_S if remaining is None else min(_POLL_S, remaining))
                if not current.pending:
                    break
            live = self.live_workers()
            orphans = [
                task
                for part, task in current.pending.items()
                if current.owner.get(part) not in live
            ]
            if orphans and live:
                lost = sorted({current.owner.get(task.part) for task in orphans} - {None})
                if lost:
                    logger.warning(
                        "worker(s) %s stopped answering; parts %s go to %s",
                        lost,
                        [task.part for task in orphans],
                        live,
                    )
                retries += sum(task.part in current.owner for task in orphans)
                self._assign(current, orphans, live, retry=True)
            elif (
                not live and deadline is None and time.perf_counter() - started > STARTUP_TIMEOUT_S
            ):
                logger.error("no live search worker for %.0f s", STARTUP_TIMEOUT_S)
                break
        with self._condition:
            self._round = None
            missing = sorted(current.pending)
            results = list(current.results.values())
        return SearchRound(
            results=results,
            partial=bool(missing),
            missing_parts=missing,
            retries=retries,
            elapsed_ms=(time.perf_counter() - started) * 1e3,
        )

    def _assign(
        self, current: _Round, tasks: list[SearchTask], live: list[int], retry: bool
    ) -> None:
        entries = []
        with self._condition:
            for position, task in enumerate(tasks):
                if task.part not in current.pending:
                    continue
                worker = live[position % len(live)]
                if retry and len(live) > 1 and worker == current.owner.get(task.part):
                    worker = live[(position + 1) % len(live)]
                attempt = current.attempts.get(task.part, -1) + 1
                current.owner[task.part] = worker
                current.attempts[task.part] = attempt
                entries.append(Assignment(worker, task, attempt))
        if entries:
            self._assignments.publish(
                UInt8MultiArray(data=encode_assignment(current.round_id, entries))
            )

    def _on_result(self, message: UInt8MultiArray) -> None:
        try:
            answer = decode_result(message.data)
        except WireError as error:
            logger.warning("ignoring a results message: %s", error)
            return
        with self._condition:
            current = self._round
            if current is None or answer.round_id != current.round_id:
                self.stale_answers += 1
                return
            part = answer.result.part
            if part in current.pending:
                answer.result.retries = current.attempts.get(part, 0)
                current.results[part] = answer.result
                del current.pending[part]
                self._condition.notify_all()

    def _on_heartbeat(self, message: String) -> None:
        try:
            heartbeat = Heartbeat.from_json(message.data)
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
            and self._connected_to(heartbeat.ros_name)
        )

    def _connected_to(self, ros_name: str) -> bool:
        """Whether this side's links to the worker's node are up too: both publishers have
        it as a subscriber and the results subscriber has it as a publisher. (rospy's
        topic internals; when they are not there, the worker's word is taken.)"""
        if not ros_name:
            return True
        try:
            publishers_ok = all(
                publisher.impl.has_connection(ros_name)
                for publisher in (self._features, self._assignments)
            )
            results = self._subscribers[0].impl.connections
            return publishers_ok and any(c.callerid_pub == ros_name for c in results)
        except AttributeError:
            return True

    def describe(self) -> dict:
        now = time.monotonic()
        with self._condition:
            workers = [
                {
                    "worker": f"ros-{worker}",
                    "node": state.heartbeat.node,
                    "pid": state.heartbeat.pid,
                    "alive": now - state.last_seen <= self._heartbeat_timeout_s,
                    "ready": self._usable(state),
                    "landmarks": state.heartbeat.landmarks,
                    "kernel": state.heartbeat.kernel,
                    "tasks_done": state.heartbeat.tasks_done,
                    "last_seen_s": round(now - state.last_seen, 3),
                }
                for worker, state in sorted(self._workers.items())
            ]
        return {
            "backend": self.name,
            "namespace": self.namespace,
            "parallelism": self._parallelism,
            "stale_answers": self.stale_answers,
            "workers": workers,
        }

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.unregister()
        self._subscribers = []
        for publisher in (self._features, self._assignments, self._settings_publisher):
            publisher.unregister()
