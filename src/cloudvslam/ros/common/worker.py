"""The search worker of ``--backend ros`` and ``--backend ros2``: the paper's cloud node.

It holds the landmark map loaded from its own database path, announces itself a few times a
second on the workers topic, takes the task settings the master publishes (latched), and for
every assignment entry with its id runs the task with ``TaskRunner`` (the code every backend
runs) and publishes one result per task. The node layer's callbacks only queue work here
(``on_settings``, ``on_features``, ``on_assignment``); the tasks run in ``run``. Tasks of a
round older than the newest one seen from the same master are skipped, since the master has
stopped waiting for them.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Protocol

from cloudvslam.config import MatchSettings, VerifySettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.ros.wire import (
    Assignment,
    Heartbeat,
    RoundId,
    WireError,
    decode_assignment,
    decode_features,
    encode_result,
    map_fingerprint,
)
from cloudvslam.search.task import TaskRunner, TaskSettings
from cloudvslam.types import QueryFeatures

logger = logging.getLogger(__name__)

BUFFER_BYTES = 1 << 24
_KEPT_ROUNDS = 16
TOPICS = ("features", "assignments", "results", "workers", "settings")


def topic_names(namespace: str) -> dict[str, str]:
    """The topics of the search under ``namespace``."""
    namespace = namespace.rstrip("/")
    return {name: f"{namespace}/{name}" for name in TOPICS}


def settings_to_json(settings: TaskSettings) -> dict:
    return {
        "match": settings.match.model_dump(),
        "verify": settings.verify.model_dump(),
        "candidates": settings.candidates,
    }


def settings_from_json(fields: dict) -> TaskSettings:
    return TaskSettings(
        match=MatchSettings.model_validate(fields["match"]),
        verify=VerifySettings.model_validate(fields["verify"]),
        candidates=int(fields["candidates"]),
    )


class WorkerLinks(Protocol):
    """What a worker needs from its node layer."""

    name: str  # the node's name, so that the master can check its own links to it

    def publish_result(self, data: bytes) -> None: ...

    def publish_heartbeat(self, text: str) -> None: ...

    def connected(self) -> bool:
        """The features and assignment subscriptions have a publisher, and the results
        publisher a subscriber."""
        ...

    def running(self) -> bool:
        """False once the node is shutting down."""
        ...


@dataclass
class _Pending:
    round_id: RoundId
    assignment: Assignment


class SearchWorker:
    """One worker, whichever ROS carries its messages.

    Args:
        worker_id: This worker's id (unique among the workers of one master).
        landmark_map: The map it searches (loaded from its own ``--db``).
        links: Publishing and connection state, from the node layer.
        heartbeat_period_s: Time between heartbeats.
        label: Prefix of the worker's label in results (``ros`` gives ``ros-3``).
    """

    def __init__(
        self,
        worker_id: int,
        landmark_map: LandmarkMap,
        links: WorkerLinks,
        heartbeat_period_s: float = 0.1,
        label: str = "ros",
    ) -> None:
        self.worker_id = worker_id
        self.map = landmark_map
        self.links = links
        self.label = f"{label}-{worker_id}"
        self.fingerprint = map_fingerprint(
            landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
        )
        self.heartbeat_period_s = heartbeat_period_s
        self.node = socket.gethostname()
        self.tasks_done = 0
        self._runner: TaskRunner | None = None
        self._settings_text = ""
        self._condition = threading.Condition()
        self._features: OrderedDict[RoundId, QueryFeatures] = OrderedDict()
        self._newest_round: dict[int, int] = {}
        self._pending: deque[_Pending] = deque()

    # Callbacks of the node layer: decode and queue, nothing slow.

    def on_settings(self, text: str) -> None:
        try:
            fields = json.loads(text)
            settings = settings_from_json(fields["task_settings"])
        except (ValueError, KeyError, TypeError) as error:
            logger.error("ignoring malformed task settings: %s", error)
            return
        if fields.get("fingerprint") and fields["fingerprint"] != self.fingerprint:
            logger.error(
                "the master's database (%s) differs from this worker's (%s): check --db",
                fields["fingerprint"],
                self.fingerprint,
            )
        with self._condition:
            self._runner = TaskRunner(self.map, settings, worker=self.label, node=self.node)
            self._settings_text = fields.get("hash", "")
        logger.info("task settings %s received", self._settings_text)

    def on_features(self, data: bytes) -> None:
        try:
            round_id, query = decode_features(data)
        except WireError as error:
            logger.warning("ignoring a features message: %s", error)
            return
        with self._condition:
            self._features[round_id] = query
            while len(self._features) > _KEPT_ROUNDS:
                self._features.popitem(last=False)
            self._see(round_id)
            self._condition.notify_all()

    def on_assignment(self, data: bytes) -> None:
        try:
            round_id, assignments = decode_assignment(data)
        except WireError as error:
            logger.warning("ignoring an assignment message: %s", error)
            return
        mine = [entry for entry in assignments if entry.worker == self.worker_id]
        with self._condition:
            self._see(round_id)
            self._pending.extend(_Pending(round_id, entry) for entry in mine)
            self._condition.notify_all()

    def _see(self, round_id: RoundId) -> None:
        newest = self._newest_round.get(round_id.session, -1)
        self._newest_round[round_id.session] = max(newest, round_id.round)

    # The work loop.

    def run(self) -> None:
        """Answer tasks until the node shuts down."""
        beat = threading.Thread(target=self._beat, name="cloudvslam-heartbeat", daemon=True)
        beat.start()
        while self.links.running():
            job = self._next_job(timeout_s=0.1)
            if job is None:
                continue
            pending, query, runner = job
            result = runner.run(query, pending.assignment.task)
            self.links.publish_result(
                encode_result(pending.round_id, self.worker_id, pending.assignment.attempt, result)
            )
            self.tasks_done += 1

    def _next_job(self, timeout_s: float) -> tuple[_Pending, QueryFeatures, TaskRunner] | None:
        with self._condition:
            give_up = time.monotonic() + timeout_s
            while True:
                self._drop_stale()
                for pending in list(self._pending):
                    query = self._features.get(pending.round_id)
                    if query is not None and self._runner is not None:
                        self._pending.remove(pending)
                        return pending, query, self._runner
                remaining = give_up - time.monotonic()
                if remaining <= 0:
                    return None
                self._condition.wait(remaining)

    def _drop_stale(self) -> None:
        kept = deque(
            pending
            for pending in self._pending
            if pending.round_id.round >= self._newest_round.get(pending.round_id.session, -1)
        )
        if len(kept) != len(self._pending):
            logger.info("skipping %d tasks of earlier rounds", len(self._pending) - len(kept))
        self._pending = kept

    def _beat(self) -> None:
        while self.links.running():
            try:
                self.links.publish_heartbeat(self.heartbeat().to_json())
            except Exception as error:  # a node shutting down under the thread
                if self.links.running():
                    logger.warning("heartbeat not sent: %s", error)
            time.sleep(self.heartbeat_period_s)

    def heartbeat(self) -> Heartbeat:
        return Heartbeat(
            worker=self.worker_id,
            node=self.node,
            pid=os.getpid(),
            landmarks=len(self.map),
            fingerprint=self.fingerprint,
            connected=self._runner is not None and self.links.connected(),
            kernel=self._runner.kernel.name if self._runner else "",
            tasks_done=self.tasks_done,
            ros_name=self.links.name,
            extra={"settings": self._settings_text},
        )
