"""A stopped (SIGSTOP) worker of the process backend is found by its heartbeat, killed and
replaced, offline too, and the run gives the inline backend's answers.

The test stops a real worker process. In case the watchdog misses it, a safety timer resumes
the worker (SIGCONT) after ``RESUME_AFTER_S``, so that a broken watchdog fails the test's checks
(the stopped process is still there) instead of hanging the test run.
"""

import contextlib
import logging
import os
import signal
import threading
from pathlib import Path

import pytest
from test_process import same_results

from cloudvslam.assembly import task_settings_of
from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.inline import inline_backend
from cloudvslam.backends.process import ProcessTransport
from cloudvslam.backends.shared_memory import shared_folder
from cloudvslam.config import BackendSettings, LocalizationConfig
from cloudvslam.database import LandmarkDatabase, LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import BackendError
from cloudvslam.features import FeatureExtractor
from cloudvslam.localization import Localizer
from cloudvslam.types import QueryFeatures, SearchTask, Status, TaskResult

HUNG_AFTER_S = 1.0  # short, so that the test is fast; a false alarm only costs a restart
RESUME_AFTER_S = 60.0
REPLACED_WITHIN_S = 60.0  # an upper bound for a new worker's start, not a timing margin


def _stop(pid: int) -> threading.Timer:
    """SIGSTOP ``pid``, with a timer that resumes it should nothing else end it."""
    os.kill(pid, signal.SIGSTOP)

    def resume() -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGCONT)

    timer = threading.Timer(RESUME_AFTER_S, resume)
    timer.daemon = True
    timer.start()
    return timer


def _pids(backend: SearchBackend) -> list[int]:
    return [worker["pid"] for worker in backend.describe()["workers"]]


def _own_shared_files() -> set[str]:
    return {path.name for path in shared_folder().glob(f"cloudvslam-{os.getpid()}-*")}


def _process_backend(landmark_map: LandmarkMap, config: LocalizationConfig, workers: int):
    transport = ProcessTransport(
        landmark_map, task_settings_of(config), workers, hung_after_s=HUNG_AFTER_S
    )
    return SearchBackend(transport)


def _assert_replaced(backend: SearchBackend, slot: int, stopped_pid: int, workers: int) -> None:
    live = backend.transport.wait_for_workers(REPLACED_WITHIN_S, count=workers)
    assert len(live) == workers == backend.workers
    assert not Path(f"/proc/{stopped_pid}").exists()  # killed and reaped, not a zombie
    described = backend.describe()["workers"][slot]
    assert described["pid"] != stopped_pid and described["alive"]
    assert described["restarts"] >= 1


def _summary(results: list[TaskResult]) -> list[tuple]:
    """What a task answered, without who ran it or how long it took."""
    return [
        (
            result.part,
            result.error,
            [
                (
                    candidate.landmark_id,
                    candidate.inliers,
                    candidate.matches,
                    tuple(candidate.query_indices),
                    tuple(candidate.landmark_indices),
                )
                for candidate in result.candidates
            ],
        )
        for result in results
    ]


def _hung_warnings(caplog, prefix: str) -> list[str]:
    return [
        record.getMessage()
        for record in caplog.records
        if record.name == "cloudvslam.backends.process"
        and record.levelno == logging.WARNING
        and record.getMessage().startswith(prefix)
    ]


def _single_part_rounds(landmark_map: LandmarkMap) -> tuple[QueryFeatures, list[list[SearchTask]]]:
    """A landmark's own features against one landmark per round: the rounds that go to a
    stopped worker have no answered part to be late against (late copies cannot help), so
    without a deadline only the watchdog can finish them."""
    landmark = landmark_map.landmark(int(landmark_map.ids[0]))
    query = QueryFeatures(0, 0, landmark.camera, landmark.features)
    return query, [[SearchTask(0, (int(landmark_id),))] for landmark_id in landmark_map.ids[:4]]


def test_a_stopped_worker_is_replaced_offline_and_the_run_equals_inline(
    small_room, small_room_db, small_room_lap, caplog
):
    caplog.set_level(logging.WARNING)
    config = LocalizationConfig(backend=BackendSettings(name="process", workers=2))
    landmark_map = LandmarkMap.load(small_room_db)
    with LandmarkDatabase(small_room_db) as store:
        extractor = FeatureExtractor.from_settings(store.feature_settings)
    dataset = open_dataset(small_room)
    frames = [
        dataset.load_frame(index, with_depth=False)
        for index in FrameSelection(small_room_lap, small_room_lap + 40, 2).indices(len(dataset))
    ]
    query, rounds = _single_part_rounds(landmark_map)
    reference = inline_backend(landmark_map, task_settings_of(config))
    expected_rounds = [reference.search(query, tasks).results for tasks in rounds]
    inline = Localizer.from_config(landmark_map, reference, extractor, config)
    expected = [inline.localize(frame) for frame in frames]
    files_before = _own_shared_files()
    backend = _process_backend(landmark_map, config, workers=2)
    try:
        localizer = Localizer.from_config(landmark_map, backend, extractor, config)
        results = [localizer.localize(frame) for frame in frames[:3]]
        stopped_pid = _pids(backend)[1]
        timer = _stop(stopped_pid)
        answers = [backend.search(query, tasks) for tasks in rounds]  # no deadline: offline
        results += [localizer.localize(frame) for frame in frames[3:]]
        timer.cancel()
        _assert_replaced(backend, 1, stopped_pid, workers=2)
    finally:
        backend.close()
    assert [_summary(answer.results) for answer in answers] == [
        _summary(wanted) for wanted in expected_rounds
    ]
    assert not any(answer.partial for answer in answers)
    assert all(result.status is not Status.ERROR for result in results)
    same_results(expected, results)
    assert len(_hung_warnings(caplog, f"process-1 (pid {stopped_pid}) hung")) == 1
    assert _own_shared_files() == files_before  # the pool's shared memory is gone, none leaked


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_hung_after_must_be_a_positive_number_of_seconds(small_room_db, bad):
    landmark_map = LandmarkMap.load(small_room_db)
    with pytest.raises(BackendError, match="hung_after_s must be a positive number"):
        ProcessTransport(landmark_map, task_settings_of(LocalizationConfig()), 1, hung_after_s=bad)
