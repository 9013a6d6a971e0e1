"""The round engine against a scripted transport: workers that answer, and one that stays
silent while it still counts as live (a SIGKILLed DDS node before its heartbeats time out, a
SIGSTOPped process)."""

from __future__ import annotations

import threading
from collections.abc import Collection, Mapping

import numpy as np

from cloudvslam.search.rounds import (
    Answer,
    RoundEngine,
    RoundKey,
    RoundSettings,
    TransportEvent,
    WorkerKey,
)
from cloudvslam.types import Camera, Features, QueryFeatures, SearchTask, TaskResult


class ScriptedTransport:
    """Workers 0..n-1 that answer every task at once with a result naming them, except the
    ``silent`` ones, which take tasks and never answer; all stay live."""

    name = "scripted"

    def __init__(self, workers: int, silent: Collection[WorkerKey] = ()) -> None:
        self._workers = list(range(workers))
        self._silent = set(silent)
        self._events: list[TransportEvent] = []
        self._arrived = threading.Condition()
        self.sent: list[tuple[WorkerKey, int]] = []  # (worker, part) of every task sent

    def workers(self) -> list[WorkerKey]:
        return list(self._workers)

    def send(
        self, round_key: RoundKey, query: QueryFeatures, work: Mapping[WorkerKey, list[SearchTask]]
    ) -> None:
        with self._arrived:
            for worker, tasks in work.items():
                self.sent.extend((worker, task.part) for task in tasks)
                if worker in self._silent:
                    continue
                results = [TaskResult(task.part, [], f"w{worker}") for task in tasks]
                self._events.append(Answer(round_key, worker, results))
            self._arrived.notify_all()

    def poll(self, timeout_s: float) -> list[TransportEvent]:
        with self._arrived:
            if not self._events:
                self._arrived.wait(timeout_s)
            events, self._events = self._events, []
        return events

    def wait_for_workers(self, timeout_s: float) -> list[WorkerKey]:
        return self.workers()

    def abandon(self, round_key: RoundKey, workers: Collection[WorkerKey]) -> None:
        pass

    def describe(self) -> dict:
        return {"backend": self.name}

    def close(self) -> None:
        pass


def query() -> QueryFeatures:
    features = Features(np.zeros((1, 2), np.float32), np.zeros((1, 32), np.uint8))
    return QueryFeatures(0, 0, Camera(640, 480, 500.0, 500.0, 320.0, 240.0), features)


NINE_PARTS = [SearchTask(part, (part,)) for part in range(9)]


def test_a_silent_worker_s_parts_are_copied_to_idle_workers():
    """A silent but live worker used to hold its round until the deadline (forever without
    one); the deadline here is long, and hedging at its half is off."""
    transport = ScriptedTransport(3, silent={0})
    engine = RoundEngine(transport, RoundSettings(hedge_after=0.0))
    answer = engine.search(query(), NINE_PARTS, deadline_s=60.0)
    assert [result.part for result in answer.results] == list(range(9))
    assert not answer.partial and answer.missing_parts == []
    silent_parts = sorted(part for worker, part in transport.sent if worker == 0)
    assert len(silent_parts) == 3  # one of three workers: 3 of 9 parts
    assert answer.late_copies == 3
    answered_by = {result.part: result.worker for result in answer.results}
    assert {answered_by[part] for part in silent_parts} <= {"w1", "w2"}
    assert answer.retries == 3  # a copy is a re-send too
    assert engine.counts["late_copies"] == 3


def test_copies_of_late_parts_stop_at_the_deadline_when_switched_off():
    """``late_factor=0`` keeps the old behaviour: the round waits for its deadline."""
    transport = ScriptedTransport(3, silent={0})
    engine = RoundEngine(transport, RoundSettings(late_factor=0.0, hedge_after=0.0))
    answer = engine.search(query(), NINE_PARTS, deadline_s=0.3)
    assert answer.partial and len(answer.missing_parts) == 3
    assert answer.late_copies == 0


def test_without_a_deadline_a_silent_worker_costs_no_hang():
    transport = ScriptedTransport(2, silent={1})
    answer = RoundEngine(transport).search(query(), NINE_PARTS)
    assert not answer.partial and {result.worker for result in answer.results} == {"w0"}


def test_no_part_is_copied_when_every_worker_answers():
    transport = ScriptedTransport(3)
    engine = RoundEngine(transport)
    for _ in range(20):
        answer = engine.search(query(), NINE_PARTS)
        assert answer.late_copies == 0 and not answer.partial
    assert len(transport.sent) == 20 * 9


def test_with_every_worker_silent_nothing_is_copied_and_the_deadline_ends_the_round():
    transport = ScriptedTransport(2, silent={0, 1})
    engine = RoundEngine(transport)
    answer = engine.search(query(), NINE_PARTS, deadline_s=0.3)
    assert answer.partial and answer.missing_parts == list(range(9))
    assert answer.late_copies == 0  # no part answered: nothing to be late against
