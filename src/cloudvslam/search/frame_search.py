"""The paper's search for one frame: the neighbourhood of the previous location in 9 parts,
grown after each failure, then the whole database.

Each round is planned (``planner``), shortlisted by retrieval when large (``shortlist``), run
by the round engine of a backend, and its candidates merged with the earlier rounds' and
ranked (``ranking``). The outcome is a plain record; the localizer turns it into a pose.
A ``SearchTrace`` (a viewer's recorder), when given, is told about every round.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from cloudvslam.config import SearchSettings
from cloudvslam.search.plane import GroundPlane
from cloudvslam.search.planner import SearchPlanner
from cloudvslam.search.ranking import accepted, rank
from cloudvslam.search.rounds import SearchRound
from cloudvslam.search.shortlist import QueryWords, Shortlist
from cloudvslam.types import Candidate, QueryFeatures, SearchTask, Stage

logger = logging.getLogger(__name__)

SEARCH_TIMINGS = ("planning", "retrieval", "search", "matching", "verification")
"""Stages a frame search times (milliseconds); matching and verification are summed over the
frame's tasks (worker CPU time), search is the wall time of the rounds at the master."""


class RoundRunner(Protocol):
    """What runs a round: a backend's round engine."""

    def search(
        self, query: QueryFeatures, tasks: list[SearchTask], deadline_s: float | None = None
    ) -> SearchRound: ...


@dataclass(frozen=True)
class RoundPlan:
    """What one round searched, for a ``SearchTrace``.

    Attributes:
        stage: The round's stage.
        tasks: Its parts, as sent (after the shortlist).
        center_xyz: (3,) the prior the square is centred on; None for the whole database.
        radius_m: Half the square's side; None for the whole database.
        plane: The ground plane the square lies in.
        grid: Cells per side of the square (part ``p`` is cell ``(p % grid, p // grid)``).
    """

    stage: Stage
    tasks: list[SearchTask]
    center_xyz: np.ndarray | None
    radius_m: float | None
    plane: GroundPlane
    grid: int


class SearchTrace(Protocol):
    """Told about each round of each frame's search (a viewer's recorder). Called on the
    searching thread, so it should only hand the records on."""

    def round_done(
        self, query: QueryFeatures, plan: RoundPlan, answer: SearchRound, ranked: list[Candidate]
    ) -> None:
        """``answer`` came back for ``plan``; ``ranked`` is every candidate so far, best first."""
        ...


@dataclass
class SearchOutcome:
    """Everything one frame's search found and what it cost.

    Attributes:
        ranked: Every candidate of every round, best first.
        best: The accepted best candidate, or None (lost).
        stage: The last stage searched.
        rounds: Rounds run.
        landmarks_searched: Landmarks matched, over all rounds.
        descriptor_pairs: Descriptor pairs compared, over all rounds.
        partial: Some part got no answer (deadline, or no worker).
        out_of_time: A round was not run for lack of time.
        retries: Parts re-sent to another worker.
        assignments: ``<stage><part>:<worker>@<node>`` of each answered part.
        timings_ms: ``SEARCH_TIMINGS`` in milliseconds.
    """

    ranked: list[Candidate] = field(default_factory=list)
    best: Candidate | None = None
    stage: Stage = Stage.NONE
    rounds: int = 0
    landmarks_searched: int = 0
    descriptor_pairs: int = 0
    partial: bool = False
    out_of_time: bool = False
    retries: int = 0
    assignments: list[str] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=lambda: dict.fromkeys(SEARCH_TIMINGS, 0.0))


class FrameSearch:
    """Runs the paper's rounds for one query at a time.

    Args:
        planner: Splits landmarks into the parts of a round.
        shortlist: Retrieval in front of large rounds.
        rounds: The backend that runs a round.
        settings: Radius, growth, failures before the whole database, inliers needed.
        trace: Told about every round (None: nothing is recorded, at no cost).
    """

    def __init__(
        self,
        planner: SearchPlanner,
        shortlist: Shortlist,
        rounds: RoundRunner,
        settings: SearchSettings,
        trace: SearchTrace | None = None,
    ) -> None:
        self.planner = planner
        self.shortlist = shortlist
        self.rounds = rounds
        self.settings = settings
        self.trace = trace

    def run(
        self, query: QueryFeatures, prior_xyz: np.ndarray | None, deadline: float | None
    ) -> SearchOutcome:
        """Search around ``prior_xyz`` (or the whole database without one) until a candidate
        is accepted, every round is done, or ``deadline`` (a ``time.perf_counter`` instant)
        has passed."""
        state = _FrameState(query, deadline, self.shortlist.words(query.features))
        settings = self.settings
        covered_all = False
        if prior_xyz is not None:
            radius = settings.radius_m
            for attempt in range(settings.max_failures):
                if attempt and state.past_deadline():
                    state.outcome.out_of_time = True
                    return state.outcome
                planned = time.perf_counter()
                tasks = self.planner.neighbourhood(prior_xyz, radius, exclude=state.searched)
                covered_all = self.planner.covers_all(prior_xyz, radius)
                state.add_time("planning", planned)
                stage = Stage.NEIGHBOURHOOD if attempt == 0 else Stage.EXPANDED
                if self._round(state, tasks, stage, prior_xyz, radius) or covered_all:
                    break
                radius *= settings.growth
        outcome = state.outcome
        if outcome.best is not None:
            return outcome
        if covered_all:
            outcome.stage = Stage.FULL  # the neighbourhood already held every landmark
            return outcome
        if prior_xyz is not None and state.past_deadline():
            outcome.out_of_time = True
            return outcome
        planned = time.perf_counter()
        tasks = self.planner.whole(settings.full_parts, exclude=state.searched)
        state.add_time("planning", planned)
        self._round(state, tasks, Stage.FULL)
        return outcome

    def _round(
        self,
        state: _FrameState,
        tasks: list[SearchTask],
        stage: Stage,
        center_xyz: np.ndarray | None = None,
        radius_m: float | None = None,
    ) -> bool:
        """One round (around ``center_xyz``, or of the whole database without it); whether a
        candidate is accepted after it."""
        outcome = state.outcome
        shortlisted = time.perf_counter()
        tasks = self.shortlist.select(tasks, stage, state.words)
        state.add_time("retrieval", shortlisted)
        if not tasks:
            return False
        outcome.rounds += 1
        outcome.stage = stage
        remaining = state.remaining()
        answer = self.rounds.search(state.query, tasks, remaining)
        timings = outcome.timings_ms
        timings["search"] += answer.elapsed_ms
        outcome.partial |= answer.partial
        outcome.retries += answer.retries
        for task in tasks:
            state.searched.update(task.landmark_ids)
        candidates = list(outcome.ranked)
        for result in answer.results:  # in part order
            timings["matching"] += result.matching_ms
            timings["verification"] += result.verification_ms
            outcome.landmarks_searched += result.landmarks_searched
            outcome.descriptor_pairs += result.pairs
            candidates.extend(result.candidates)
            outcome.assignments.append(
                f"{stage.value[0]}{result.part}:{result.worker}@{result.node}"
            )
            if result.error:
                logger.warning(
                    "frame %d part %d: %s", state.query.frame_index, result.part, result.error
                )
        outcome.ranked = rank(candidates)
        outcome.best = accepted(outcome.ranked, self.settings.min_inliers)
        if self.trace is not None:
            plan = RoundPlan(
                stage, tasks, center_xyz, radius_m, self.planner.plane, self.planner.grid
            )
            self.trace.round_done(state.query, plan, answer, outcome.ranked)
        return outcome.best is not None


class _FrameState:
    """What one frame's rounds share: the query, its deadline and words, what was searched."""

    def __init__(
        self, query: QueryFeatures, deadline: float | None, words: QueryWords | None
    ) -> None:
        self.query = query
        self.deadline = deadline
        self.words = words
        self.searched: set[int] = set()
        self.outcome = SearchOutcome()

    def past_deadline(self) -> bool:
        return self.deadline is not None and time.perf_counter() >= self.deadline

    def remaining(self) -> float | None:
        return None if self.deadline is None else max(0.0, self.deadline - time.perf_counter())

    def add_time(self, stage: str, started: float) -> None:
        self.outcome.timings_ms[stage] += (time.perf_counter() - started) * 1e3
