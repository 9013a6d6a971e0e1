"""The inline transport: tasks run one after another in the calling thread."""

from __future__ import annotations

import socket
import threading
from collections.abc import Collection, Mapping

from cloudvslam.backends.base import SearchBackend
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.search.rounds import Answer, RoundKey, TransportEvent, WorkerKey
from cloudvslam.search.task import TaskRunner, TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask


class InlineTransport:
    """Runs every task in this process as it is sent; the reference all other backends equal.

    Args:
        landmark_map: The map the tasks search.
        task_settings: Matching and verification settings.
    """

    name = "inline"

    def __init__(self, landmark_map: LandmarkMap, task_settings: TaskSettings) -> None:
        self._runner = TaskRunner(
            landmark_map, task_settings, worker="inline", node=socket.gethostname()
        )
        self._lock = threading.Lock()
        self._answers: list[TransportEvent] = []

    def workers(self) -> list[WorkerKey]:
        return [0]

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        for worker, tasks in work.items():
            results = [self._runner.run(query, task) for task in tasks]
            with self._lock:
                self._answers.append(Answer(round_key, worker, results))

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        with self._lock:
            events, self._answers = self._answers, []
        return events

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        return [0]

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        pass  # nothing runs after send returns

    def describe(self) -> dict:
        return {
            "backend": self.name,
            "workers": [
                {
                    "worker": "inline",
                    "node": self._runner.node,
                    "landmarks": len(self._runner.map),
                    "bytes": self._runner.map.nbytes(),
                    "kernel": self._runner.kernel.name,
                }
            ],
        }

    def close(self) -> None:
        pass


def inline_backend(landmark_map: LandmarkMap, task_settings: TaskSettings) -> SearchBackend:
    """The inline backend over an already loaded map (what ``make_backend`` gives for
    ``inline``)."""
    return SearchBackend(InlineTransport(landmark_map, task_settings))
