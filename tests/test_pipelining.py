"""The two-stage frame pipeline: the same trajectory as one frame at a time, results in order,
and errors of either stage raised where the run loop collects."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection
from cloudvslam.errors import BackendError
from cloudvslam.localization import PreparedQuery
from cloudvslam.pipeline import localize_dataset
from cloudvslam.pipelining import PipelinedProcessor
from cloudvslam.playback import Waker
from cloudvslam.types import Camera, Features, Frame, LocalizationResult, QueryFeatures, Status

CAMERA = Camera(8, 8, 5.0, 5.0, 4.0, 4.0)


def test_the_offline_trajectory_is_byte_for_byte_that_of_one_frame_at_a_time(
    small_room, small_room_db, small_room_lap, tmp_path
):
    selection = FrameSelection(small_room_lap, small_room_lap + 60)
    runs = {}
    for pipeline in (True, False):
        config = make_settings(LocalizationConfig, {"playback": {"pipeline": pipeline}})
        out = tmp_path / f"pipeline-{pipeline}"
        runs[pipeline] = localize_dataset(small_room, small_room_db, out, config, selection)
    with_pipeline, without = (tmp_path / f"pipeline-{flag}" for flag in (True, False))
    trajectory = (with_pipeline / "trajectory.txt").read_bytes()
    assert trajectory == (without / "trajectory.txt").read_bytes()
    assert len(trajectory.splitlines()) > 50  # most of the 60 frames were localized
    assert runs[True].record.results[0].pose_source.value == "rgbd"
    for a, b in zip(runs[True].record.results, runs[False].record.results, strict=True):
        assert (a.frame_index, a.status, a.best_landmark_id, a.inliers, a.rounds) == (
            b.frame_index,
            b.status,
            b.best_landmark_id,
            b.inliers,
            b.rounds,
        )


class RecordingLocalizer:
    """Prepares and localizes frames, recording the order of each stage; the search of frame
    ``fail_at`` raises (a backend that lost every worker)."""

    def __init__(self, fail_at: int | None = None) -> None:
        self.prepared: list[int] = []
        self.searched: list[int] = []
        self.fail_at = fail_at
        self.both_busy = threading.Event()
        self._searching = threading.Event()

    def prepare(self, frame: Frame) -> PreparedQuery | LocalizationResult:
        self.prepared.append(frame.index)
        if self._searching.is_set():
            self.both_busy.set()  # a frame was prepared while another was being searched
        if frame.index == 3:
            return LocalizationResult(frame.index, frame.timestamp_ns, Status.ERROR, message="bad")
        features = Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
        return PreparedQuery(QueryFeatures(frame.index, frame.timestamp_ns, CAMERA, features), 1.0)

    def localize_prepared(self, prepared, deadline_s, use_prior) -> LocalizationResult:
        if isinstance(prepared, LocalizationResult):
            return prepared
        index = prepared.query.frame_index
        if index == self.fail_at:
            raise BackendError("no ray worker is usable after 120 s of waiting")
        self._searching.set()
        self.both_busy.wait(0.2)  # give the first stage a chance to run alongside
        self._searching.clear()
        self.searched.append(index)
        return LocalizationResult(index, prepared.query.timestamp_ns, Status.OK)


def frame(index: int) -> Frame:
    return Frame(index, index * 1000, np.zeros((8, 8, 3), np.uint8), CAMERA)


def run_all(processor: PipelinedProcessor, count: int, waker: Waker) -> list[LocalizationResult]:
    results: list[LocalizationResult] = []
    submitted = 0
    while len(results) < count:
        while submitted < count and submitted - len(results) < processor.window:
            processor.submit(frame(submitted), None, True)
            submitted += 1
        results.extend(processor.collect())
        waker.wait(0.05)
    return results


def test_results_come_back_in_submission_order_and_the_stages_overlap():
    localizer = RecordingLocalizer()
    waker = Waker()
    processor = PipelinedProcessor(localizer, waker)  # type: ignore[arg-type]
    try:
        results = run_all(processor, 8, waker)
    finally:
        processor.close()
    assert [result.frame_index for result in results] == list(range(8))
    assert results[3].status is Status.ERROR and results[3].message == "bad"
    assert localizer.prepared == list(range(8))
    assert localizer.searched == [0, 1, 2, 4, 5, 6, 7]
    assert localizer.both_busy.is_set()


def test_an_error_of_the_search_stage_is_raised_by_collect():
    localizer = RecordingLocalizer(fail_at=2)
    waker = Waker()
    processor = PipelinedProcessor(localizer, waker)  # type: ignore[arg-type]
    try:
        with pytest.raises(BackendError, match="no ray worker"):
            run_all(processor, 6, waker)
    finally:
        processor.close()
