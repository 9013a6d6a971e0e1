"""The interface between the search logic and wherever the search tasks run.

The localizer hands a backend the query features and a round's tasks; the backend returns
one ``TaskResult`` per task (or marks the round partial). Backends never rank, plan or
compute poses, so every backend gives the same answer for the same input.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult


@dataclass
class SearchRound:
    """The results of one round of tasks.

    Attributes:
        results: One result per task that came back, in any order.
        partial: True when some task got no answer before the deadline or from any worker.
        missing_parts: Parts without an answer.
        retries: Tasks re-sent to another worker in this round.
        elapsed_ms: Wall time of the round at the master.
    """

    results: list[TaskResult]
    partial: bool = False
    missing_parts: list[int] = field(default_factory=list)
    retries: int = 0
    elapsed_ms: float = 0.0


class SearchBackend(Protocol):
    """Runs search tasks; created by ``make_backend`` and closed by the caller."""

    name: str

    @property
    def parallelism(self) -> int:
        """How many tasks can run at once (workers); reported, never used to plan the search."""
        ...

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        """Run ``tasks`` for ``query``; give up on missing answers after ``deadline_s`` seconds."""
        ...

    def describe(self) -> dict:
        """Workers, where they run and what they hold (for logs and status commands)."""
        ...

    def close(self) -> None: ...


# Explicit registry, imported lazily so that the core never imports Ray or ROS.
BACKENDS: dict[str, str] = {
    "inline": "cloudvslam.backends.inline:InlineBackend",
    "process": "cloudvslam.backends.process:ProcessBackend",
    "ray": "cloudvslam.backends.ray_backend:RayBackend",
    "ros": "cloudvslam.ros.backend:RosBackend",
}

# Backends whose workers sit behind a network: a frame waits for them at most a deadline,
# derived from the frame period unless configured (see ``default_deadline_s``).
NETWORKED_BACKENDS = frozenset({"ray", "ros"})


def default_deadline_s(backend_name: str, frame_period_s: float | None) -> float | None:
    """The per-frame search deadline when none is configured.

    Local backends wait for every answer (None). Networked ones give a frame three frame
    periods (at least 100 ms): long enough for a full-database search round on a healthy
    cluster, short enough that a dead or stalled worker costs a few dropped frames, not a hang.
    """
    if backend_name not in NETWORKED_BACKENDS:
        return None
    period = frame_period_s if frame_period_s and frame_period_s > 0 else 1.0 / 30.0
    return max(0.1, 3.0 * period)


def make_backend(
    settings: BackendSettings,
    database_path: Path,
    task_settings: TaskSettings,
    landmark_map: LandmarkMap | None = None,
) -> SearchBackend:
    """Start the backend named in ``settings``.

    Args:
        settings: Backend name, worker count, cluster address.
        database_path: The database the workers load.
        task_settings: Matching and verification settings for the workers.
        landmark_map: An already loaded map the backend may share (inline does).

    Raises:
        ConfigError: For an unknown backend name, or one whose optional dependency is missing.
    """
    if settings.name not in BACKENDS:
        raise ConfigError(f"unknown backend {settings.name!r}; known: {', '.join(BACKENDS)}")
    module_name, class_name = BACKENDS[settings.name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise ConfigError(
            f"backend {settings.name!r} needs a package that is not installed ({error.name})"
        ) from None
    backend_class = getattr(module, class_name)
    return backend_class.from_settings(settings, Path(database_path), task_settings, landmark_map)
