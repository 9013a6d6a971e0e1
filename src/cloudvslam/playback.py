"""Running a localizer over a sequence: every frame in order, or real-time playback.

Real-time playback stands in for the paper's ROS playback node: a player thread releases each
frame at its recorded time (scaled by ``rate``) into a one-frame slot; the localizer always
takes the newest frame, and a frame overwritten before the localizer took it is dropped. So
throughput and drops are what a robot streaming at that rate would see.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import FrameError
from cloudvslam.localization import Localizer
from cloudvslam.types import Frame, LocalizationResult, Status

ProgressCallback = Callable[[int, int, LocalizationResult], None]


@dataclass
class RunRecord:
    """The results of one run, one per selected frame (dropped frames included), in order."""

    results: list[LocalizationResult]
    wall_s: float
    realtime: bool
    rate: float
    extra: dict = field(default_factory=dict)

    @property
    def processed(self) -> int:
        return sum(result.status is not Status.DROPPED for result in self.results)

    @property
    def throughput_hz(self) -> float:
        return self.processed / self.wall_s if self.wall_s > 0 else 0.0


def _load(dataset: Dataset, index: int) -> Frame | LocalizationResult:
    """A frame without depth (queries use colour only), or an error result naming the frame."""
    try:
        return dataset.load_frame(index, with_depth=False)
    except FrameError as error:
        return LocalizationResult(
            index, dataset.timestamp_ns(index), Status.ERROR, message=str(error)
        )


def run_sequence(
    dataset: Dataset,
    localizer: Localizer,
    selection: FrameSelection | None = None,
    realtime: bool = False,
    rate: float = 1.0,
    deadline_s: float | None = None,
    use_prior: bool = True,
    progress: ProgressCallback | None = None,
) -> RunRecord:
    """Localize the selected frames of ``dataset``.

    Args:
        realtime: Release frames at their recorded times and drop those that arrive while the
            localizer is busy; otherwise process every frame as fast as possible.
        rate: Playback speed factor for real-time playback.
        deadline_s: Per-frame search deadline passed to the localizer.
        use_prior: False searches every frame as if the robot had just been switched on.
    """
    indices = list((selection or FrameSelection()).indices(len(dataset)))
    if realtime:
        return _run_realtime(dataset, localizer, indices, rate, deadline_s, use_prior, progress)
    results: list[LocalizationResult] = []
    started = time.perf_counter()
    for done, index in enumerate(indices, start=1):
        loaded = _load(dataset, index)
        result = (
            loaded
            if isinstance(loaded, LocalizationResult)
            else localizer.localize(loaded, deadline_s, use_prior)
        )
        result.timings_ms.setdefault("end_to_end", result.timings_ms.get("total", 0.0))
        results.append(result)
        if progress:
            progress(done, len(indices), result)
    return RunRecord(results, time.perf_counter() - started, realtime=False, rate=rate)


class _LatestFrameSlot:
    """A one-frame mailbox: putting a frame replaces (drops) one not yet taken."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: tuple[int, Frame | LocalizationResult, float] | None = None
        self._finished = False
        self.dropped: list[int] = []

    def put(self, position: int, item: Frame | LocalizationResult, arrival: float) -> None:
        with self._condition:
            if self._item is not None:
                self.dropped.append(self._item[0])
            self._item = (position, item, arrival)
            self._condition.notify()

    def finish(self) -> None:
        with self._condition:
            self._finished = True
            self._condition.notify()

    def take(self) -> tuple[int, Frame | LocalizationResult, float] | None:
        """The newest frame, waiting for one; None when the player is done and the slot empty."""
        with self._condition:
            while self._item is None and not self._finished:
                self._condition.wait()
            item, self._item = self._item, None
            return item


def _run_realtime(
    dataset: Dataset,
    localizer: Localizer,
    indices: list[int],
    rate: float,
    deadline_s: float | None,
    use_prior: bool,
    progress: ProgressCallback | None,
) -> RunRecord:
    slot = _LatestFrameSlot()
    if not indices:
        return RunRecord([], 0.0, realtime=True, rate=rate)
    first_stamp = dataset.timestamp_ns(indices[0])
    start_at = time.perf_counter() + 0.05

    def play() -> None:
        try:
            for position, index in enumerate(indices):
                item = _load(dataset, index)  # decoded ahead of its release time
                release = start_at + (dataset.timestamp_ns(index) - first_stamp) / 1e9 / rate
                delay = release - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                slot.put(position, item, max(release, time.perf_counter()))
        finally:
            slot.finish()

    player = threading.Thread(target=play, name="cloudvslam-player", daemon=True)
    by_position: dict[int, LocalizationResult] = {}
    player.start()
    done = 0
    while (taken := slot.take()) is not None:
        position, item, arrival = taken
        result = (
            item
            if isinstance(item, LocalizationResult)
            else localizer.localize(item, deadline_s, use_prior)
        )
        result.timings_ms["end_to_end"] = (time.perf_counter() - arrival) * 1e3
        by_position[position] = result
        done += 1
        if progress:
            progress(len(by_position) + len(slot.dropped), len(indices), result)
    player.join()
    wall = time.perf_counter() - start_at
    for position in slot.dropped:
        index = indices[position]
        by_position[position] = LocalizationResult(
            index, dataset.timestamp_ns(index), Status.DROPPED
        )
    results = [by_position[position] for position in range(len(indices))]
    return RunRecord(results, wall, realtime=True, rate=rate)
