"""Real-time drop accounting with a fake clock: which frames are dropped, and their latency."""

from __future__ import annotations

import numpy as np

from cloudvslam.playback import Delivery, LatestFrameSlot, run_feed
from cloudvslam.types import Camera, Frame, LocalizationResult, Status

CAMERA = Camera(8, 8, 5.0, 5.0, 4.0, 4.0)


class VirtualClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class ScriptedFeed:
    """Frames released at fixed times; ``take`` gives the newest released one (older untaken
    ones are dropped), as the one-frame slot does."""

    def __init__(self, clock: VirtualClock, releases: list[float]) -> None:
        self.clock, self.releases = clock, releases
        self.total = len(releases)
        self._next = 0  # first frame not yet released into the slot
        self._slot = LatestFrameSlot()

    def release_due(self) -> None:
        while self._next < self.total and self.releases[self._next] <= self.clock.now + 1e-12:
            frame = Frame(self._next, self._next, np.zeros((8, 8, 3), np.uint8), CAMERA)
            self._slot.put(Delivery(self._next, frame, self.releases[self._next]))
            self._next += 1
        if self._next == self.total:
            self._slot.finish()

    def take(self):
        self.release_due()
        return self._slot.take()

    @property
    def finished(self) -> bool:
        self.release_due()
        return self._slot.finished

    def dropped_positions(self) -> list[int]:
        return list(self._slot.dropped)

    def next_release(self) -> float:
        return self.releases[self._next] if self._next < self.total else float("inf")

    def close(self) -> None:
        pass


class SlowProcessor:
    """Takes ``busy_s`` per frame of virtual time."""

    window = 1

    def __init__(self, clock: VirtualClock, busy_s: float) -> None:
        self.clock, self.busy_s = clock, busy_s
        self.running: tuple[float, Frame] | None = None

    def submit(self, frame, deadline_s, use_prior) -> None:
        assert self.running is None
        self.running = (self.clock.now + self.busy_s, frame)

    def collect(self) -> list[LocalizationResult]:
        if self.running is None or self.running[0] > self.clock.now + 1e-12:
            return []
        _, frame = self.running
        self.running = None
        return [LocalizationResult(frame.index, frame.timestamp_ns, Status.OK)]

    def next_event(self) -> float:
        return float("inf") if self.running is None else self.running[0]


class JumpingWaker:
    """Sleeping moves the virtual clock to the next release or result."""

    def __init__(self, clock, feed, processor) -> None:
        self.clock, self.feed, self.processor = clock, feed, processor

    def wait(self, timeout_s: float) -> None:
        self.feed.release_due()  # what the player thread releases on its own
        self.clock.now = min(
            self.feed.next_release(), self.processor.next_event(), self.clock.now + timeout_s
        )
        self.feed.release_due()

    def notify(self) -> None:
        pass


def test_a_busy_localizer_drops_the_frames_overwritten_while_it_works():
    # Frames every 33 ms, 50 ms of work each. By hand: f0 taken at 0 (done 50); f1 at 50
    # (done 100); at 100 f2 and f3 are out: f3 is taken, f2 dropped (done 150); f4 at 150
    # (done 200); f5 at 200 (done 250).
    clock = VirtualClock()
    feed = ScriptedFeed(clock, [0.0, 0.033, 0.066, 0.099, 0.132, 0.165])
    processor = SlowProcessor(clock, 0.050)
    results = run_feed(feed, processor, JumpingWaker(clock, feed, processor), clock=clock)
    assert feed.dropped_positions() == [2]
    assert sorted(results) == [0, 1, 3, 4, 5]
    latency = {position: results[position].timings_ms["end_to_end"] for position in results}
    expected = {0: 50.0, 1: 67.0, 3: 51.0, 4: 68.0, 5: 85.0}
    for position, milliseconds in expected.items():
        assert abs(latency[position] - milliseconds) < 1e-6, (position, latency[position])


def test_a_fast_localizer_drops_nothing():
    clock = VirtualClock()
    releases = [index * 0.033 for index in range(30)]
    feed = ScriptedFeed(clock, releases)
    processor = SlowProcessor(clock, 0.010)
    results = run_feed(feed, processor, JumpingWaker(clock, feed, processor), clock=clock)
    assert feed.dropped_positions() == [] and sorted(results) == list(range(30))
    assert all(abs(r.timings_ms["end_to_end"] - 10.0) < 1e-6 for r in results.values())


def test_the_slot_keeps_only_the_newest_frame():
    slot = LatestFrameSlot()
    frame = Frame(0, 0, np.zeros((8, 8, 3), np.uint8), CAMERA)
    for position in range(3):
        slot.put(Delivery(position, frame, float(position)))
    assert slot.take().position == 2 and slot.take() is None
    assert slot.dropped == [0, 1]
    assert not slot.finished
    slot.finish()
    assert slot.finished
