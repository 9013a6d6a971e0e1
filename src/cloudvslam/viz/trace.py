"""The paper's search as a viewer sees it: one plain record per round of each frame.

``SearchRecorder`` is the ``SearchTrace`` a ``FrameSearch`` calls on its searching thread: it
only hands the round's objects on (no copies, no conversion), so tracing costs next to
nothing there. ``describe_round`` turns them into a ``RoundTrace`` later, on the thread that
logs them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cloudvslam.search.frame_search import RoundPlan
from cloudvslam.search.rounds import SearchRound
from cloudvslam.types import Candidate, QueryFeatures, Stage


@dataclass(frozen=True)
class PartTrace:
    """One part (task) of a round and what came of it.

    Attributes:
        part: The part number (a cell ``(part % grid, part // grid)`` of a square).
        landmark_ids: The landmarks the part held.
        worker: ``worker@node`` that answered it; empty when no answer came back.
        best_inliers: Inliers of the part's best candidate (0: none verified).
        best_landmark_id: That candidate's landmark, or None.
        error: Why the part failed, or None.
    """

    part: int
    landmark_ids: tuple[int, ...]
    worker: str
    best_inliers: int
    best_landmark_id: int | None
    error: str | None

    @property
    def answered(self) -> bool:
        return bool(self.worker) and self.error is None


@dataclass(frozen=True)
class RoundTrace:
    """One round of one frame's search.

    Attributes:
        frame_index: The query frame.
        number: The round's place in the frame's search (0: the first).
        stage: neighbourhood, expanded or full.
        center_uv: (2,) the square's centre in the ground plane; None for the whole database.
        radius_m: Half the square's side; None for the whole database.
        grid: Cells per side of the square.
        parts: The round's parts, in part order.
        best_landmark_id: The best candidate over the frame's rounds so far, or None.
        best_inliers: Its inliers.
        inlier_query_indices: (K,) query keypoints that are inliers of that candidate (None:
            unknown, a replanned round).
        keypoints_uv: (N, 2) the query's keypoints, undistorted pixels (None: unknown).
    """

    frame_index: int
    number: int
    stage: Stage
    center_uv: np.ndarray | None
    radius_m: float | None
    grid: int
    parts: tuple[PartTrace, ...]
    best_landmark_id: int | None
    best_inliers: int
    inlier_query_indices: np.ndarray | None
    keypoints_uv: np.ndarray | None


@dataclass(frozen=True)
class RawRound:
    """What the search thread hands on for one round, unconverted."""

    number: int
    query: QueryFeatures
    plan: RoundPlan
    answer: SearchRound
    best: Candidate | None


class SearchRecorder:
    """A ``SearchTrace`` that passes each round to ``sink`` (e.g. a queue's ``put``).

    Args:
        sink: Called on the searching thread with each round's ``RawRound``.
    """

    def __init__(self, sink: Callable[[RawRound], None]) -> None:
        self.sink = sink
        self._frame: int | None = None
        self._number = 0

    def round_done(
        self, query: QueryFeatures, plan: RoundPlan, answer: SearchRound, ranked: list[Candidate]
    ) -> None:
        if query.frame_index != self._frame:
            self._frame, self._number = query.frame_index, 0
        self.sink(RawRound(self._number, query, plan, answer, ranked[0] if ranked else None))
        self._number += 1


def describe_round(raw: RawRound) -> RoundTrace:
    """The plain record of a round the search handed on."""
    plan = raw.plan
    answered = {result.part: result for result in raw.answer.results}
    parts = []
    for task in plan.tasks:
        result = answered.get(task.part)
        top = result.candidates[0] if result is not None and result.candidates else None
        parts.append(
            PartTrace(
                part=task.part,
                landmark_ids=task.landmark_ids,
                worker="" if result is None else f"{result.worker}@{result.node}",
                best_inliers=0 if top is None else top.inliers,
                best_landmark_id=None if top is None else top.landmark_id,
                error="no answer" if result is None else result.error,
            )
        )
    center_uv = None if plan.center_xyz is None else plan.plane.project(plan.center_xyz)
    best = raw.best
    return RoundTrace(
        frame_index=raw.query.frame_index,
        number=raw.number,
        stage=plan.stage,
        center_uv=center_uv,
        radius_m=plan.radius_m,
        grid=plan.grid,
        parts=tuple(parts),
        best_landmark_id=None if best is None else best.landmark_id,
        best_inliers=0 if best is None else best.inliers,
        inlier_query_indices=np.zeros(0, np.int32) if best is None else best.query_indices,
        keypoints_uv=raw.query.features.keypoints_uv,
    )


def cell_bounds(center_uv: np.ndarray, radius_m: float, grid: int, part: int) -> np.ndarray:
    """(2, 2) minimum and maximum corner of a part's cell in the ground plane, as the planner
    cuts the square (``SearchPlanner.neighbourhood``)."""
    size = 2.0 * radius_m / grid
    low = np.asarray(center_uv) - radius_m + size * np.array([part % grid, part // grid])
    return np.array([low, low + size])
