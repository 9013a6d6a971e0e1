"""The localizer of this process in two stages on two threads: while a frame is searched and
posed, the next frame's ORB features are extracted.

Extracting features does not depend on earlier frames; the search does (each pose is the next
frame's prior). So the first stage may run one frame ahead of the second, and both keep frame
order: the poses are the same, byte for byte, as one frame at a time (``LocalProcessor``).
OpenCV's ORB and the native Hamming kernel release the GIL, so on two cores the stages
overlap. The processor holds two frames (``window``): one per stage, so that real-time
playback takes the next frame as soon as the first stage is free.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import dataclass

from cloudvslam.localization import Localizer, PreparedQuery
from cloudvslam.playback import Waker
from cloudvslam.types import Frame, LocalizationResult


@dataclass
class _Job:
    frame: Frame
    deadline_s: float | None
    use_prior: bool
    submitted: float
    prepared: PreparedQuery | LocalizationResult | None = None


class PipelinedProcessor:
    """A ``FrameProcessor`` over ``localizer``: features on one thread, search and pose on
    another, results in submission order.

    Args:
        localizer: The localizer; only this processor's threads use it while it runs.
        waker: Notified whenever a result is done (the run loop sleeps on it).

    An error the localizer raises (a backend with no worker left) is raised again by the
    next ``collect``; ``close`` stops both threads.
    """

    window = 2

    def __init__(self, localizer: Localizer, waker: Waker) -> None:
        self.localizer = localizer
        self._waker = waker
        self._to_extract: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._to_search: queue.SimpleQueue[_Job | None] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._done: list[LocalizationResult] = []
        self._failure: BaseException | None = None
        self._threads = [
            threading.Thread(target=self._extract, name="cloudvslam-features", daemon=True),
            threading.Thread(target=self._search, name="cloudvslam-search", daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None:
        self._to_extract.put(_Job(frame, deadline_s, use_prior, time.perf_counter()))

    def collect(self) -> list[LocalizationResult]:
        with self._lock:
            if self._failure is not None:
                raise self._failure
            done, self._done = self._done, []
        return done

    def close(self) -> None:
        self._to_extract.put(None)
        for thread in self._threads:
            thread.join(timeout=60)

    def _extract(self) -> None:
        try:
            while (job := self._to_extract.get()) is not None:
                job.prepared = self.localizer.prepare(job.frame)
                self._to_search.put(job)
        except BaseException as error:  # reported by collect; the run loop stops there
            self._fail(error)
        finally:
            self._to_search.put(None)

    def _search(self) -> None:
        try:
            while (job := self._to_search.get()) is not None:
                assert job.prepared is not None
                result = self.localizer.localize_prepared(
                    job.prepared, job.deadline_s, job.use_prior
                )
                with self._lock:
                    self._done.append(result)
                self._waker.notify()
        except BaseException as error:
            self._fail(error)

    def _fail(self, error: BaseException) -> None:
        with self._lock:
            self._failure = self._failure or error
        self._waker.notify()
