"""The inline backend: tasks run one after another in the calling process."""

from __future__ import annotations

import socket
import time
from collections.abc import Sequence
from pathlib import Path

from cloudvslam.backends.base import SearchRound
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.search.task import TaskRunner, TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask


class InlineBackend:
    """Runs every task in this process; the reference all other backends must equal."""

    name = "inline"

    def __init__(self, landmark_map: LandmarkMap, task_settings: TaskSettings) -> None:
        self._runner = TaskRunner(
            landmark_map, task_settings, worker="inline", node=socket.gethostname()
        )

    @classmethod
    def from_settings(
        cls,
        settings: BackendSettings,
        database_path: Path,
        task_settings: TaskSettings,
        landmark_map: LandmarkMap | None = None,
    ) -> InlineBackend:
        return cls(landmark_map or LandmarkMap.load(database_path), task_settings)

    @property
    def parallelism(self) -> int:
        return 1

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        started = time.perf_counter()
        results = [self._runner.run(query, task) for task in tasks]
        return SearchRound(results, elapsed_ms=(time.perf_counter() - started) * 1e3)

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
