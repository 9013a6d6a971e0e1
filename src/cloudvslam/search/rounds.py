"""One round engine for every backend: parts, owners, failover, retries, deadline, stale rounds.

A round is the tasks of one search step of one frame (the paper's 9 parts). The engine gives
each part to a live worker, sends the round through a ``Transport``, and collects one answer
per part until the deadline:

- a worker reported lost has its missing parts re-sent to live workers (retries);
- a worker that is no longer live (a transport's liveness: heartbeats, health checks) loses
  its missing parts the same way;
- a part that is late against the parts of its round that came back (``late_factor`` times
  the slowest of them, at least ``late_min_s``) is also sent to a worker with nothing left to
  do in this round, and the first answer wins: a worker that died silently (no connection
  closes over DDS, a stopped process) costs a frame that much, not a liveness timeout;
- halfway to the deadline (``hedge_after``), missing parts are also sent to workers with
  nothing left to do in this round (hedging), and the first answer wins;
- at the deadline the round is answered from the parts that came back and flagged partial,
  and the transport is told that the round is abandoned (its workers skip what is left);
- an answer of an earlier round is never mixed into a later one.

Transports only move tasks and answers (``send``, ``poll``) and say which workers are usable
(``workers``); they never plan, rank or retry. Several threads may run rounds on one engine at
once (several robots sharing a cluster): whoever waits polls the transport and hands every
answer to the round it belongs to.
"""

from __future__ import annotations

import itertools
import logging
import random
import threading
import time
from collections import Counter
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

from cloudvslam.errors import BackendError
from cloudvslam.types import QueryFeatures, SearchTask, TaskResult

logger = logging.getLogger(__name__)

WorkerKey = int
"""How a transport names one of its workers (a slot index, a ROS worker id)."""


@dataclass(frozen=True)
class RoundKey:
    """Which round of which engine a message belongs to (``engine`` is random per engine)."""

    engine: int
    number: int


@dataclass
class Answer:
    """A worker's answers to some of the parts of a round."""

    round: RoundKey
    worker: WorkerKey
    results: list[TaskResult]


@dataclass
class WorkerLost:
    """A worker that will not answer what it was sent (dead, disconnected, replaced)."""

    worker: WorkerKey
    reason: str


TransportEvent = Answer | WorkerLost


class Transport(Protocol):
    """Moves search tasks to workers and their answers back; knows nothing of rounds' meaning."""

    name: str

    def workers(self) -> list[WorkerKey]:
        """The workers usable now, in a stable order."""
        ...

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        """Send each worker its tasks of the round. A worker that cannot be reached is
        reported by a later ``poll`` as ``WorkerLost``."""
        ...

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        """Answers and lost workers, waiting at most ``timeout_s`` for the first one."""
        ...

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        """Wait (at most ``timeout_s``) until some worker is usable; return the usable ones."""
        ...

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        """The engine stopped waiting for this round: those workers may skip what is left."""
        ...

    def describe(self) -> dict:
        """Workers, where they run and what they hold (for logs and status commands)."""
        ...

    def close(self) -> None: ...


@dataclass
class SearchRound:
    """The results of one round of tasks.

    Attributes:
        results: One result per task that came back, in part order.
        partial: True when some task got no answer before the deadline or from any worker.
        missing_parts: Parts without an answer.
        retries: Tasks re-sent to another worker in this round (late copies included).
        late_copies: Of those, late tasks also sent to an idle worker
            (``RoundSettings.late_factor``).
        elapsed_ms: Wall time of the round at the master.
    """

    results: list[TaskResult]
    partial: bool = False
    missing_parts: list[int] = field(default_factory=list)
    retries: int = 0
    late_copies: int = 0
    elapsed_ms: float = 0.0


@dataclass(frozen=True)
class RoundSettings:
    """How patient the engine is.

    Attributes:
        hedge_after: Share of the deadline after which missing parts also go to idle workers;
            0 disables hedging. Only rounds with a deadline hedge.
        late_factor: A part still missing this many times the slowest answer of its round so
            far is late: it is also sent to an idle worker (with or without a deadline);
            0 disables this. The tasks are deterministic, so a copy changes no answer.
        late_min_s: A part is never late sooner than this after it was sent.
        start_timeout_s: Without a deadline, how long a round waits for any worker to come up.
        poll_s: Longest wait in one poll, so that liveness changes are noticed this often.
    """

    hedge_after: float = 0.5
    late_factor: float = 4.0
    late_min_s: float = 0.1
    start_timeout_s: float = 120.0
    poll_s: float = 0.02


@dataclass
class _Round:
    key: RoundKey
    query: QueryFeatures
    pending: dict[int, SearchTask]
    owner: dict[int, WorkerKey] = field(default_factory=dict)
    results: dict[int, TaskResult] = field(default_factory=dict)
    retries: Counter[int] = field(default_factory=Counter)
    lost: list[WorkerKey] = field(default_factory=list)
    sent_at: dict[int, float] = field(default_factory=dict)  # part -> its last send
    slowest_answer_s: float = 0.0  # of the parts answered so far, since their send
    late_copied: set[int] = field(default_factory=set)  # parts copied for lateness


class RoundEngine:
    """Runs rounds of search tasks over a transport.

    Args:
        transport: Where the tasks run.
        settings: Hedging and waiting.
    """

    def __init__(self, transport: Transport, settings: RoundSettings | None = None) -> None:
        self.transport = transport
        self.settings = settings or RoundSettings()
        self._engine_id = random.getrandbits(63)
        self._numbers = itertools.count(1)
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)
        self._polling = False
        self._active: dict[RoundKey, _Round] = {}
        self._counts: Counter[str] = Counter()

    @property
    def counts(self) -> dict[str, int]:
        """Rounds, partial rounds, retries, hedged parts and stale answers so far."""
        with self._lock:
            return dict(self._counts)

    def search(
        self, query: QueryFeatures, tasks: Sequence[SearchTask], deadline_s: float | None = None
    ) -> SearchRound:
        """Run ``tasks`` for ``query``; answer partially when ``deadline_s`` seconds pass.

        Raises:
            BackendError: Without a deadline, when no worker is usable within the start timeout.
        """
        started = time.perf_counter()
        if not tasks:
            return SearchRound([])
        deadline = None if deadline_s is None else started + deadline_s
        key = RoundKey(self._engine_id, next(self._numbers))
        current = _Round(key, query, {task.part: task for task in tasks})
        with self._lock:
            self._active[key] = current
            self._counts["rounds"] += 1
        try:
            self._run(current, started, deadline)
        finally:
            with self._lock:
                del self._active[key]
                unanswered = {
                    current.owner[part] for part in current.pending if part in current.owner
                }
                partial = bool(current.pending)
                self._counts["partial_rounds"] += partial
                self._counts["retries"] += sum(current.retries.values())
                self._counts["late_copies"] += len(current.late_copied)
            if unanswered:
                self.transport.abandon(key, unanswered)
        return SearchRound(
            results=[current.results[part] for part in sorted(current.results)],
            partial=partial,
            missing_parts=sorted(current.pending),
            retries=sum(current.retries.values()),
            late_copies=len(current.late_copied),
            elapsed_ms=(time.perf_counter() - started) * 1e3,
        )

    def _run(self, current: _Round, started: float, deadline: float | None) -> None:
        live = self.transport.workers()
        if not live:
            live = self._wait_for_workers(deadline)
            if not live:
                return
        # Rotate the first worker per round so that small rounds spread over all workers.
        offset = current.key.number % len(live)
        self._assign(current, list(current.pending.values()), live[offset:] + live[:offset])
        hedge_at = None
        if deadline is not None and self.settings.hedge_after > 0:
            hedge_at = started + self.settings.hedge_after * (deadline - started)
        while True:
            with self._lock:
                if not current.pending:
                    return
            now = time.perf_counter()
            if deadline is not None and now >= deadline:
                return
            if hedge_at is not None and now >= hedge_at:
                hedge_at = None
                self._hedge(current)
            late_at = self._copy_late_parts(current, now)
            limits = [limit - now for limit in (deadline, hedge_at, late_at) if limit is not None]
            self._wait(current, max(0.0, min([*limits, self.settings.poll_s])))
            self._reassign_orphans(current, deadline)

    def _assign(self, current: _Round, tasks: list[SearchTask], targets: list[WorkerKey]) -> None:
        work: dict[WorkerKey, list[SearchTask]] = {}
        with self._lock:
            for position, task in enumerate(tasks):
                if task.part not in current.pending:
                    continue
                worker = targets[position % len(targets)]
                if task.part in current.owner:
                    current.retries[task.part] += 1
                current.owner[task.part] = worker
                current.sent_at[task.part] = time.perf_counter()
                work.setdefault(worker, []).append(task)
        if work:
            self.transport.send(current.key, current.query, work)

    def _idle_workers(self, current: _Round) -> list[WorkerKey]:
        """Usable workers that owe this round nothing."""
        with self._lock:
            busy = {current.owner[part] for part in current.pending}
        return [worker for worker in self.transport.workers() if worker not in busy]

    def _send_copies(
        self, current: _Round, tasks: list[SearchTask], idle: list[WorkerKey], late: bool
    ) -> None:
        """Send ``tasks`` to ``idle`` workers as well; they stay owned by their first worker,
        and whichever answers first wins."""
        work: dict[WorkerKey, list[SearchTask]] = {}
        with self._lock:
            for position, task in enumerate(tasks):
                current.retries[task.part] += 1
                if late:
                    current.late_copied.add(task.part)
                work.setdefault(idle[position % len(idle)], []).append(task)
        self.transport.send(current.key, current.query, work)

    def _hedge(self, current: _Round) -> None:
        with self._lock:
            missing = [current.pending[part] for part in sorted(current.pending)]
        idle = self._idle_workers(current)
        if missing and idle:
            with self._lock:
                self._counts["hedged_parts"] += len(missing)
            self._send_copies(current, missing, idle, late=False)

    def _copy_late_parts(self, current: _Round, now: float) -> float | None:
        """Copy the round's late parts to idle workers; return when the next part is late
        (None: no part can be late yet, or none is left to copy)."""
        factor = self.settings.late_factor
        with self._lock:
            if factor <= 0 or not current.results:
                return None
            patience = max(self.settings.late_min_s, factor * current.slowest_answer_s)
            due = {
                part: current.sent_at[part] + patience
                for part in current.pending
                if part not in current.late_copied and part in current.sent_at
            }
        late = [current.pending[part] for part, at in sorted(due.items()) if at <= now]
        if late and (idle := self._idle_workers(current)):
            self._send_copies(current, late, idle, late=True)
            due = {part: at for part, at in due.items() if at > now}
        return min(due.values(), default=None)

    def _reassign_orphans(self, current: _Round, deadline: float | None) -> None:
        """Parts whose worker was lost or is no longer usable go to usable workers."""
        with self._lock:
            lost, current.lost = set(current.lost), []
            owners = {part: current.owner.get(part) for part in current.pending}
        if not owners:
            return
        live = self.transport.workers()
        orphans = [
            current.pending[part]
            for part, owner in sorted(owners.items())
            if owner in lost or owner not in live
        ]
        if not orphans:
            return
        targets = [worker for worker in live if worker not in lost]
        if not targets:
            targets = self._wait_for_workers(deadline)
            if not targets:
                return
        logger.warning(
            "parts %s of round %d lost their worker; re-sent to %s",
            [task.part for task in orphans],
            current.key.number,
            targets,
        )
        self._assign(current, orphans, targets)

    def _wait_for_workers(self, deadline: float | None) -> list[WorkerKey]:
        limit = (
            self.settings.start_timeout_s if deadline is None else deadline - time.perf_counter()
        )
        live = self.transport.wait_for_workers(max(0.0, limit))
        if not live and deadline is None:
            raise BackendError(
                f"no {self.transport.name} worker is usable after {limit:.0f} s of waiting"
            )
        return live

    def _wait(self, current: _Round, timeout_s: float) -> None:
        """Let answers arrive for ``timeout_s``: poll the transport, or, while another thread
        polls it, wait to be handed what belongs to this round."""
        with self._lock:
            if self._polling:
                self._arrived.wait(timeout_s)
                return
            self._polling = True
        events: list[TransportEvent] = []
        try:
            events = self.transport.poll(timeout_s)
        finally:
            with self._lock:
                self._polling = False
                self._route(events)
                self._arrived.notify_all()

    def _route(self, events: list[TransportEvent]) -> None:
        """Hand each event to its round (lock held)."""
        for event in events:
            if isinstance(event, WorkerLost):
                logger.warning(
                    "%s worker %s lost: %s", self.transport.name, event.worker, event.reason
                )
                for active in self._active.values():
                    active.lost.append(event.worker)
                continue
            target = self._active.get(event.round)
            if target is None:
                self._counts["stale_answers"] += 1
                continue
            now = time.perf_counter()
            for result in event.results:
                if result.part in target.pending:
                    result.retries = target.retries.get(result.part, 0)
                    target.results[result.part] = result
                    del target.pending[result.part]
                    sent = target.sent_at.get(result.part, now)
                    target.slowest_answer_s = max(target.slowest_answer_s, now - sent)

    def close(self) -> None:
        self.transport.close()
