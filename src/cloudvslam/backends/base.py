"""What the localizer calls to run a round: the round engine over a transport.

A backend is the core's one round engine (``search.rounds``) over a transport: ``inline`` runs
the tasks in the calling thread, ``process`` in worker processes on this machine, ``ray`` on
the nodes of a Ray cluster, ``ros`` on worker nodes over ROS topics. Transports never rank,
plan or compute poses, so every backend gives the same answer for the same input.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.search.rounds import RoundEngine, RoundSettings, SearchRound, Transport
from cloudvslam.types import QueryFeatures, SearchTask

# A realtime frame waits for networked workers at most this many frame periods, and at least
# ``MIN_NETWORK_DEADLINE_S``: long enough for a full-database round on a healthy cluster, short
# enough that a dead or stalled worker costs a few dropped frames, not a hang.
NETWORK_DEADLINE_PERIODS = 3.0
MIN_NETWORK_DEADLINE_S = 0.1
DEFAULT_FRAME_PERIOD_S = 1.0 / 30.0
WARM_UP_TIMEOUT_S = 120.0


class SearchBackend:
    """The round engine over one transport.

    Args:
        transport: Where the tasks run.
        round_settings: Hedging and waiting of the engine.
        networked: Whether the workers sit behind a network (then realtime frames get a
            deadline by default, see ``deadline_for``).
    """

    def __init__(
        self,
        transport: Transport,
        round_settings: RoundSettings | None = None,
        networked: bool = False,
    ) -> None:
        self.transport = transport
        self.engine = RoundEngine(transport, round_settings)
        self.networked = networked

    @property
    def name(self) -> str:
        return self.transport.name

    @property
    def workers(self) -> int:
        """How many workers are usable now (reported, never used to plan the search)."""
        return len(self.transport.workers())

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        """Run ``tasks`` for ``query``; give up on missing answers after ``deadline_s`` seconds."""
        return self.engine.search(query, tasks, deadline_s)

    def warm_up(self, landmark_map: LandmarkMap, timeout_s: float = WARM_UP_TIMEOUT_S) -> None:
        """Run one task on every worker before the first frame, so that no frame pays for a
        worker's first call (imports, caches, connections).

        The query is a landmark's own features matched against that landmark, which runs
        matching and verification. Raises ``BackendError`` if a worker does not answer.
        """
        if not len(landmark_map):
            return
        landmark = landmark_map.landmark(int(landmark_map.ids[0]))
        query = QueryFeatures(-1, 0, landmark.camera, landmark.features)
        started = time.perf_counter()
        live = self.transport.workers() or self.transport.wait_for_workers(timeout_s)
        tasks = [SearchTask(part, (landmark.id,)) for part in range(max(1, len(live)))]
        remaining = max(0.0, timeout_s - (time.perf_counter() - started))
        answer = self.engine.search(query, tasks, remaining)
        if answer.partial:
            raise BackendError(
                f"{self.name}: {len(answer.missing_parts)} of {len(tasks)} workers did not "
                f"answer a first task within {timeout_s:.0f} s"
            )

    def describe(self) -> dict:
        description = self.transport.describe()
        description["rounds"] = self.engine.counts
        return description

    def close(self) -> None:
        self.engine.close()


def deadline_for(networked: bool, realtime: bool, frame_period_s: float | None) -> float | None:
    """The per-frame search deadline when none is configured.

    Offline runs (every frame processed) have none: every answer is waited for, so the result
    does not depend on the machine's load. Realtime frames on networked workers get
    ``NETWORK_DEADLINE_PERIODS`` frame periods, at least ``MIN_NETWORK_DEADLINE_S``; local
    workers are waited for.
    """
    if not realtime or not networked:
        return None
    period = frame_period_s if frame_period_s and frame_period_s > 0 else DEFAULT_FRAME_PERIOD_S
    return max(MIN_NETWORK_DEADLINE_S, NETWORK_DEADLINE_PERIODS * period)
