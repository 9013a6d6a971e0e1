"""``--backend ros``: the paper's MPI-like master/worker search over ROS topics, as a transport.

The master (this transport, inside whichever process localizes) knows the workers from their
heartbeats on ``<namespace>/workers``. Per round it publishes the query features once on
``<namespace>/features`` and the assignment of parts to workers on ``<namespace>/assignments``;
each worker answers every part it was given on ``<namespace>/results``. The round engine
(``search.rounds``) decides the assignment and re-sends the parts of a worker that is no longer
live: a worker that died is noticed at once (its connections close), one that hangs when its
heartbeats stop. Answers carry the engine's round key (session and round on the wire), so late
answers of earlier rounds are discarded. The task settings and the database fingerprint go out
latched on ``<namespace>/settings``; a worker counts as live only once it holds the same
database and settings and its subscriptions are connected.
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

import rospy
from std_msgs.msg import String, UInt8MultiArray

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
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask

logger = logging.getLogger(__name__)

HEARTBEAT_TIMEOUT_S = 0.5
STARTUP_TIMEOUT_S = 60.0
_KEPT_ROUNDS = 64


@dataclass
class _WorkerState:
    heartbeat: Heartbeat
    last_seen: float
    mismatch_logged: bool = False


class RosTransport:
    """The master side of the ROS search.

    Args:
        task_settings: Matching and verification settings, sent to the workers.
        fingerprint: ``map_fingerprint`` of the database; workers holding another are ignored.
        expected_workers: How many workers to wait for at start.
        namespace: Where the search topics are.
        heartbeat_timeout_s: A worker silent this long is no longer live.
        startup_timeout_s: How long to wait for ``expected_workers`` at start (then go on
            with those that came; raise if none did).

    Raises:
        BackendError: If no worker shows up within ``startup_timeout_s``.
    """

    name = "ros"

    def __init__(
        self,
        task_settings: TaskSettings,
        fingerprint: str,
        expected_workers: int = 9,
        namespace: str = SEARCH_NAMESPACE,
        heartbeat_timeout_s: float = HEARTBEAT_TIMEOUT_S,
        startup_timeout_s: float = STARTUP_TIMEOUT_S,
    ) -> None:
        if expected_workers < 1:
            raise BackendError(f"the ros backend needs at least 1 worker, got {expected_workers}")
        init_node("cloudvslam_master", anonymous=True)
        self._fingerprint = fingerprint
        self._heartbeat_timeout_s = heartbeat_timeout_s
        self._workers: dict[int, _WorkerState] = {}
        self._answers: list[TransportEvent] = []
        self._published: OrderedDict[RoundKey, None] = OrderedDict()
        self._attempts: Counter = Counter()
        self._condition = threading.Condition()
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
        live = self.wait_for_count(expected_workers, startup_timeout_s)
        if not live:
            self.close()
            raise BackendError(
                f"no search worker on {namespace} within {startup_timeout_s:.0f} s; start "
                "`cloudvslam ros worker --id K --db MAP` nodes with the same database"
            )
        if len(live) < expected_workers:
            logger.warning(
                "%d of %d search workers after %.0f s; going on with them",
                len(live),
                expected_workers,
                startup_timeout_s,
            )

    @classmethod
    def from_settings(
        cls, settings: BackendSettings, task_settings: TaskSettings, landmark_map: LandmarkMap
    ) -> RosTransport:
        """``settings.workers`` workers are waited for; ``settings.address`` a ROS master URI."""
        import os

        if settings.address:
            os.environ["ROS_MASTER_URI"] = settings.address
        fingerprint = map_fingerprint(
            landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
        )
        return cls(task_settings, fingerprint, expected_workers=settings.workers)

    def workers(self) -> list[WorkerKey]:
        """Ids of the workers that are up, connected and hold our database and settings."""
        now = time.monotonic()
        with self._condition:
            return sorted(
                worker
                for worker, state in self._workers.items()
                if now - state.last_seen <= self._heartbeat_timeout_s and self._usable(state)
            )

    def wait_for_count(self, count: int, timeout_s: float) -> list[WorkerKey]:
        """Wait until ``count`` workers are live, at most ``timeout_s``; return the live ones."""
        give_up = time.monotonic() + timeout_s
        while len(live := self.workers()) < count and time.monotonic() < give_up:
            if rospy.is_shutdown():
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
            self._features.publish(UInt8MultiArray(data=encode_features(round_id, query)))
        entries = []
        for worker, tasks in work.items():
            for task in tasks:
                attempt = self._attempts[(round_key, task.part)]
                self._attempts[(round_key, task.part)] += 1
                entries.append(Assignment(int(worker), task, attempt))
        self._assignments.publish(UInt8MultiArray(data=encode_assignment(round_id, entries)))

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

    def _on_result(self, message: UInt8MultiArray) -> None:
        try:
            answer = decode_result(message.data)
        except WireError as error:
            logger.warning("ignoring a results message: %s", error)
            return
        key = RoundKey(answer.round_id.session, answer.round_id.round)
        with self._condition:
            self._answers.append(Answer(key, answer.worker, [answer.result]))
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
            "workers": workers,
        }

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.unregister()
        self._subscribers = []
        for publisher in (self._features, self._assignments, self._settings_publisher):
            publisher.unregister()
