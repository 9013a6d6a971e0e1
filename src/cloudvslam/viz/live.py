"""Logging a run while it runs, off the localization thread.

The localizer's threads only keep references: each round of the search (``SearchRecorder``,
as the ``FrameSearch``'s trace) is held by its frame until the frame's result comes
(``progress``, a ``FrameProgress``), which puts them on a queue together. A logger thread
converts them, reads the frame's image from the dataset (its file's bytes, logged as they are
unless the recorder shows a camera with distortion undistorted; a frame that is no file is
decoded), and logs them, so the run pays a list append per round and one queue put per frame.

Where the recording goes: an ``.rrd`` file (``open_file_stream``), or the web viewer served on
this machine (``serve_live``).
"""

from __future__ import annotations

import logging
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import rerun as rr

from cloudvslam.datasets import Dataset
from cloudvslam.errors import FrameError
from cloudvslam.types import Frame, LocalizationResult, Status
from cloudvslam.viz.frames import FrameRecorder, FrameView
from cloudvslam.viz.image_files import ImageFile, read_image_file
from cloudvslam.viz.recording import default_blueprint
from cloudvslam.viz.trace import RawRound, SearchRecorder, describe_round

logger = logging.getLogger(__name__)

APPLICATION_ID = "cloudvslam"
IMAGE_BACKLOG = 32  # more frames waiting than this: the images of the waiting ones are skipped
_STOP = object()


def open_file_stream(path: Path, robots: tuple[str, ...] = ("robot",)) -> rr.RecordingStream:
    """A new recording (of its own, not the global one) streamed to an ``.rrd`` file, with
    the viewer's layout for ``robots``."""
    stream = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
    stream.save(path, default_blueprint=default_blueprint(list(robots)))
    return stream


def serve_live(
    stream: rr.RecordingStream, host: str = "127.0.0.1", robots: tuple[str, ...] = ("robot",)
) -> str:
    """Serve the recording and the web viewer (with the layout for ``robots``) on ``host``;
    the viewer's URL.

    The viewer's port is chosen free here (Rerun does not tell which it picked)."""
    relay = stream.serve_relay(
        bind_ip=host, grpc_port=0, default_blueprint=default_blueprint(list(robots))
    )
    port = free_port(host)
    rr.serve_web_viewer(bind_ip=host, web_port=port, open_browser=False, connect_to=relay)
    return f"http://{host}:{port}/?url={relay}"


def free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


class LiveLogger:
    """Logs a run's rounds and results on a thread of its own.

    Args:
        recorder: Where the frames are logged (its recording and robot).
        dataset: The run's frames, for their images (None: no images).

    Attributes:
        search_recorder: The trace to give the ``FrameSearch`` (``localizer.search.trace``).
    """

    def __init__(self, recorder: FrameRecorder, dataset: Dataset | None = None) -> None:
        self.recorder = recorder
        self.dataset = dataset
        self._queue: queue.Queue[object] = queue.Queue()
        # Rounds by frame, until the frame's result: the search may run on another thread
        # than the one reporting results (``PipelinedProcessor``); dict and list operations
        # are atomic there.
        self._rounds: dict[int, list[RawRound]] = {}
        self.search_recorder = SearchRecorder(self._hold)
        self._results = 0
        self.failure: BaseException | None = None
        self.cpu_s = 0.0  # CPU time of the logger thread, once it stopped (``close``)
        self._thread = threading.Thread(target=self._drain, name="viz-logger", daemon=True)
        self._thread.start()

    def progress(self, done: int, total: int, result: LocalizationResult) -> None:
        """A ``FrameProgress``: hands the result on, with the frames dropped so far (those
        done that gave no result); the image is read from the dataset."""
        self._results += 1
        self._put(result, done - self._results, None)

    def record(self, result: LocalizationResult, frame: Frame, dropped: int) -> None:
        """A result with its frame, from a caller that has no dataset to read it from (a ROS
        node), and the frames dropped so far. The frame is not held while the logger is
        behind by more than ``IMAGE_BACKLOG`` frames (its image would be skipped anyway)."""
        kept = frame if self._queue.qsize() <= IMAGE_BACKLOG else None
        self._put(result, dropped, kept)

    def _put(self, result: LocalizationResult, dropped: int, frame: Frame | None) -> None:
        rounds = self._rounds.pop(result.frame_index, [])
        self._queue.put((result, dropped, rounds, frame))

    def _hold(self, raw: RawRound) -> None:
        self._rounds.setdefault(raw.query.frame_index, []).append(raw)

    def close(self) -> None:
        """Log what is queued, then the whole paths; flush the recording."""
        self._queue.put(_STOP)
        self._thread.join()
        if self.failure is None:
            self.recorder.finish()
        self.recorder.stream.flush()
        if self.failure is not None:
            logger.warning("the viewer's logger stopped: %s", self.failure)

    def _drain(self) -> None:
        while (item := self._queue.get()) is not _STOP:
            if self.failure is not None:
                continue  # keep emptying the queue; the run must not wait on a broken logger
            try:
                self._log(item)
            except Exception as error:  # a viewer's fault must never stop the localization
                self.failure = error
        self.cpu_s = time.thread_time()  # what the viewer took from the run's CPU

    def _log(self, item: object) -> None:
        assert isinstance(item, tuple)  # only (result, dropped, rounds, frame) are queued
        result, dropped, raw_rounds, frame = item
        rounds = [describe_round(raw) for raw in raw_rounds]
        image_file = None
        if self._queue.qsize() > IMAGE_BACKLOG or result.status is Status.DROPPED:
            frame = None
        elif frame is None:
            image_file = self._image_file(result.frame_index)
            if image_file is None:
                frame = self._frame(result.frame_index)
        view = FrameView(result, frame, rounds, dropped=dropped, image_file=image_file)
        self.recorder.record(view)

    def _image_file(self, index: int) -> ImageFile | None:
        """The frame's file as stored (None: the dataset has none): shown as it is, or decoded
        at the size it is shown (``FrameRecorder.image_mode``)."""
        if self.dataset is None:
            return None
        return read_image_file(self.dataset, index)

    def _frame(self, index: int) -> Frame | None:
        if self.dataset is None:
            return None
        try:
            return self.dataset.load_frame(index, with_depth=False)
        except FrameError:
            return None


def tee_progress(
    *callbacks: Callable[[int, int, LocalizationResult], None] | None,
) -> Callable[[int, int, LocalizationResult], None]:
    """One ``FrameProgress`` that calls each of ``callbacks`` (None ones skipped)."""
    present = [callback for callback in callbacks if callback is not None]

    def progress(done: int, total: int, result: LocalizationResult) -> None:
        for callback in present:
            callback(done, total, result)

    return progress
