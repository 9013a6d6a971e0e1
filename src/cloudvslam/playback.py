"""Running frames through a localizer: every frame in order, or real-time playback with drops.

Real-time playback stands in for the paper's ROS playback node: a player releases each frame
at its recorded time (scaled by ``rate``) into a one-frame slot; the localizer always takes the
newest frame, and a frame overwritten before the localizer took it is dropped. So throughput
and drops are what a robot streaming at that rate would see. The player is a thread here
(``DatasetPlayer``) or a camera process feeding shared memory (``camera.CameraFeed``).

The frames go to a ``FrameProcessor``: the localizer in this process (one frame at a time), or
a master in the cloud (``remote``), which may hold a few frames at once (``window``) so that the
link's latency overlaps the work.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import FrameError
from cloudvslam.localization import Localizer
from cloudvslam.types import Frame, LocalizationResult, Status

FrameProgress = Callable[[int, int, LocalizationResult], None]
"""Called with (frames done, frames in the run, the result just done)."""

START_DELAY_S = 0.05  # the first frame is released this long after playback starts


class Waker:
    """What the run loop sleeps on: woken when a frame arrives or a result comes back."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._pending = False

    def notify(self) -> None:
        with self._condition:
            self._pending = True
            self._condition.notify_all()

    def wait(self, timeout_s: float) -> None:
        with self._condition:
            if not self._pending:
                self._condition.wait(timeout_s)
            self._pending = False


class FrameProcessor(Protocol):
    """Localizes submitted frames; results come back from ``collect`` in submission order."""

    window: int  # frames it may hold at once

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None: ...

    def collect(self) -> list[LocalizationResult]:
        """The results that are done (never blocks)."""
        ...


class LocalProcessor:
    """The localizer of this process: each submitted frame is localized at once."""

    window = 1

    def __init__(self, localizer: Localizer) -> None:
        self.localizer = localizer
        self._done: list[LocalizationResult] = []

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None:
        self._done.append(self.localizer.localize(frame, deadline_s, use_prior))

    def collect(self) -> list[LocalizationResult]:
        done, self._done = self._done, []
        return done

    def close(self) -> None:
        pass  # nothing runs between calls


@dataclass
class Delivery:
    """A frame (or the error result of a frame that could not be read) and when it arrived."""

    position: int
    item: Frame | LocalizationResult
    arrival: float  # time.perf_counter()


class FrameFeed(Protocol):
    """Where frames come from during a run."""

    total: int  # frames the feed delivers or drops, positions 0 .. total - 1

    def take(self) -> Delivery | None:
        """The newest frame not taken yet, or None when there is none right now."""
        ...

    @property
    def finished(self) -> bool:
        """Every frame was delivered or dropped."""
        ...

    def dropped_positions(self) -> list[int]:
        """Positions of frames replaced before they were taken."""
        ...

    def close(self) -> None: ...


@dataclass
class RunRecord:
    """The results of one run, one per selected frame (dropped frames included), in order."""

    results: list[LocalizationResult]
    wall_s: float
    realtime: bool
    rate: float
    cpu_s: float = 0.0  # CPU time of this process (all threads) during the run
    # Ctrl-C or SIGTERM stopped the run: ``results`` holds the frames finished before it.
    interrupted: KeyboardInterrupt | None = None
    selected: int | None = None  # frames selected (``len(results)`` unless interrupted)

    @property
    def processed(self) -> int:
        return sum(result.status is not Status.DROPPED for result in self.results)

    @property
    def throughput_hz(self) -> float:
        return self.processed / self.wall_s if self.wall_s > 0 else 0.0


def load_frame(
    dataset: Dataset, index: int, with_jpeg: bool = False, with_depth: bool = False
) -> Frame | LocalizationResult:
    """A query frame, or an error result naming the frame.

    Args:
        with_jpeg: Also attach the colour file's bytes when it is a JPEG (a camera that
            delivers JPEG, whose bytes a robot can send as they are).
        with_depth: Also load the depth (registered to colour): the RGB-D pose uses it;
            colour-only poses do not, and reading depth costs time.
    """
    try:
        frame = dataset.load_frame(index, with_depth=with_depth)
    except FrameError as error:
        return LocalizationResult(
            index, dataset.timestamp_ns(index), Status.ERROR, message=str(error)
        )
    if with_jpeg and frame.source.lower().endswith((".jpg", ".jpeg")):
        try:
            with open(frame.source, "rb") as handle:
                frame.color_jpeg = handle.read()
        except OSError:
            frame.color_jpeg = None
    return frame


class SequenceFeed:
    """Every selected frame in order, each loaded when it is taken (no playback, no drops)."""

    def __init__(
        self,
        dataset: Dataset,
        indices: list[int],
        with_jpeg: bool = False,
        with_depth: bool = False,
    ) -> None:
        self.dataset, self.indices, self.with_jpeg = dataset, indices, with_jpeg
        self.with_depth = with_depth
        self.total = len(indices)
        self._next = 0

    def take(self) -> Delivery | None:
        if self._next >= self.total:
            return None
        position, self._next = self._next, self._next + 1
        item = load_frame(self.dataset, self.indices[position], self.with_jpeg, self.with_depth)
        return Delivery(position, item, time.perf_counter())

    @property
    def finished(self) -> bool:
        return self._next >= self.total

    def dropped_positions(self) -> list[int]:
        return []

    def close(self) -> None:
        pass


class LatestFrameSlot:
    """A one-frame mailbox: putting a frame replaces (drops) one not yet taken."""

    def __init__(self, waker: Waker | None = None) -> None:
        self._lock = threading.Lock()
        self._item: Delivery | None = None
        self._finished = False
        self._waker = waker
        self.dropped: list[int] = []

    def put(self, delivery: Delivery) -> None:
        with self._lock:
            if self._item is not None:
                self.dropped.append(self._item.position)
            self._item = delivery
        if self._waker:
            self._waker.notify()

    def finish(self) -> None:
        with self._lock:
            self._finished = True
        if self._waker:
            self._waker.notify()

    def take(self) -> Delivery | None:
        with self._lock:
            item, self._item = self._item, None
            return item

    @property
    def finished(self) -> bool:
        with self._lock:
            return self._finished and self._item is None


class DatasetPlayer:
    """The paper's playback node as a thread: frames released at their recorded times.

    Each frame is decoded ahead of its release time; ``take`` gives the newest released frame.

    Args:
        dataset: The sequence.
        indices: Frames to play, in order.
        rate: Speed factor of the recorded times (2.0 plays twice as fast).
        waker: Woken at each release.
        with_jpeg: Attach the colour file's JPEG bytes (see ``load_frame``).
        clock, sleep: Time source and sleep (replaceable for tests).
        with_depth: Load each frame's depth too (see ``load_frame``).
    """

    def __init__(
        self,
        dataset: Dataset,
        indices: list[int],
        rate: float,
        waker: Waker | None = None,
        with_jpeg: bool = False,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        with_depth: bool = False,
    ) -> None:
        self.total = len(indices)
        self._with_depth = with_depth
        self._slot = LatestFrameSlot(waker)
        self._dataset, self._indices, self._rate = dataset, indices, rate
        self._with_jpeg, self._clock, self._sleep = with_jpeg, clock, sleep
        self._stop = threading.Event()
        self.started_at = clock() + START_DELAY_S
        self._thread = threading.Thread(target=self._play, name="cloudvslam-player", daemon=True)
        self._thread.start()

    def _play(self) -> None:
        try:
            if not self._indices:
                return
            first_stamp = self._dataset.timestamp_ns(self._indices[0])
            for position, index in enumerate(self._indices):
                if self._stop.is_set():
                    break
                item = load_frame(self._dataset, index, self._with_jpeg, self._with_depth)
                offset_s = (self._dataset.timestamp_ns(index) - first_stamp) / 1e9 / self._rate
                release = self.started_at + offset_s
                delay = release - self._clock()
                if delay > 0:
                    self._sleep(delay)
                self._slot.put(Delivery(position, item, max(release, self._clock())))
        finally:
            self._slot.finish()

    def take(self) -> Delivery | None:
        return self._slot.take()

    @property
    def finished(self) -> bool:
        return self._slot.finished

    def dropped_positions(self) -> list[int]:
        return list(self._slot.dropped)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)


def run_feed(
    feed: FrameFeed,
    processor: FrameProcessor,
    waker: Waker,
    deadline_s: float | None = None,
    use_prior: bool = True,
    progress: FrameProgress | None = None,
    clock: Callable[[], float] = time.perf_counter,
    idle_s: float = 0.05,
    finished: dict[int, LocalizationResult] | None = None,
    stop: threading.Event | None = None,
) -> dict[int, LocalizationResult]:
    """Feed frames to the processor as it has room, newest first; collect its results
    (into ``finished``, if given: what an interrupt leaves of the run). ``stop`` set is an
    interrupt from another thread (``KeyboardInterrupt``: a fleet's robots on Ctrl-C).

    Returns:
        The result of every position: delivered frames' results (with ``end_to_end`` from the
        frame's arrival to its result), and ``dropped`` for frames replaced before taken.
    """
    by_position: dict[int, LocalizationResult] = {} if finished is None else finished
    in_flight: dict[int, tuple[int, float]] = {}  # frame index -> (position, arrival)

    def finish(position: int, result: LocalizationResult, arrival: float) -> None:
        result.timings_ms["end_to_end"] = (clock() - arrival) * 1e3
        by_position[position] = result
        if progress:
            progress(len(by_position) + len(feed.dropped_positions()), feed.total, result)

    while True:
        if stop is not None and stop.is_set():
            raise KeyboardInterrupt("stopped")
        collected = processor.collect()
        for result in collected:
            position, arrival = in_flight.pop(result.frame_index)
            finish(position, result, arrival)
        submitted = False
        while len(in_flight) < processor.window and (delivery := feed.take()) is not None:
            if isinstance(delivery.item, LocalizationResult):  # unreadable: nothing to send
                finish(delivery.position, delivery.item, delivery.arrival)
                continue
            in_flight[delivery.item.index] = (delivery.position, delivery.arrival)
            processor.submit(delivery.item, deadline_s, use_prior)
            submitted = True
        if not in_flight and feed.finished:
            break
        if not collected and not submitted:
            waker.wait(idle_s)
    return by_position


def run_sequence(
    dataset: Dataset,
    processor: FrameProcessor | Localizer,
    selection: FrameSelection | None = None,
    realtime: bool = False,
    rate: float = 1.0,
    deadline_s: float | None = None,
    use_prior: bool = True,
    progress: FrameProgress | None = None,
    waker: Waker | None = None,
    feed: FrameFeed | None = None,
    with_jpeg: bool = False,
    with_depth: bool = False,
    stop: threading.Event | None = None,
) -> RunRecord:
    """Localize the selected frames of ``dataset``.

    Args:
        processor: A ``FrameProcessor``, or a ``Localizer`` (run in this process).
        realtime: Release frames at their recorded times and drop those that arrive while the
            processor is busy; otherwise process every frame as fast as possible.
        rate: Playback speed factor for real-time playback.
        deadline_s: Per-frame search deadline passed to the localizer.
        use_prior: False searches every frame as if the robot had just been switched on.
        waker: The waker the processor notifies when results come back (remote processors).
        feed: Where frames come from instead of this process's player (a camera process).
        with_jpeg: Frames carry their JPEG file bytes (for a robot that sends them as they are).
        with_depth: Frames carry their depth (for the RGB-D pose).
        stop: Set by another thread to stop the run as Ctrl-C does (a partial record).
    """
    if isinstance(processor, Localizer):
        processor = LocalProcessor(processor)
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    waker = waker or Waker()
    started = time.perf_counter()
    cpu_started = time.process_time()
    if feed is None:
        feed = (
            DatasetPlayer(dataset, indices, rate, waker, with_jpeg, with_depth=with_depth)
            if realtime
            else SequenceFeed(dataset, indices, with_jpeg, with_depth)
        )
    by_position: dict[int, LocalizationResult] = {}
    interrupted = None
    try:
        run_feed(
            feed, processor, waker, deadline_s, use_prior, progress, finished=by_position, stop=stop
        )
    except KeyboardInterrupt as interrupt:  # keep what finished: a partial run
        interrupted = interrupt
    finally:
        dropped = feed.dropped_positions()
        feed.close()
    cpu_s = time.process_time() - cpu_started
    wall = time.perf_counter() - (getattr(feed, "started_at", None) or started)
    if interrupted is not None:
        return _partial_record(
            by_position, dropped, indices, dataset, wall, realtime, rate, cpu_s, interrupted
        )
    for position in dropped:
        index = indices[position]
        by_position[position] = LocalizationResult(
            index, dataset.timestamp_ns(index), Status.DROPPED
        )
    missing = [position for position in range(len(indices)) if position not in by_position]
    for position in missing:  # a feed that stopped early (a camera process that died)
        index = indices[position]
        by_position[position] = LocalizationResult(
            index, dataset.timestamp_ns(index), Status.DROPPED, message="never delivered"
        )
    results = [by_position[position] for position in range(len(indices))]
    return RunRecord(results, wall, realtime, rate, cpu_s, selected=len(indices))


def _partial_record(
    by_position: dict[int, LocalizationResult],
    dropped: list[int],
    indices: list[int],
    dataset: Dataset,
    wall_s: float,
    realtime: bool,
    rate: float,
    cpu_s: float,
    interrupt: KeyboardInterrupt,
) -> RunRecord:
    """The frames an interrupt left: those finished, and those dropped before the last of them
    (frames still in flight, or never released, are not part of the run)."""
    last = max(by_position, default=-1)
    for position in dropped:
        if position < last and position not in by_position:
            index = indices[position]
            by_position[position] = LocalizationResult(
                index, dataset.timestamp_ns(index), Status.DROPPED
            )
    results = [by_position[position] for position in sorted(by_position)]
    return RunRecord(results, wall_s, realtime, rate, cpu_s, interrupt, len(indices))
