"""The process backend against the inline reference, and with a worker killed mid-run."""

import numpy as np

from cloudvslam.assembly import task_settings_of
from cloudvslam.backends import make_backend
from cloudvslam.config import BackendSettings, LocalizationConfig
from cloudvslam.database import LandmarkDatabase, LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.features import FeatureExtractor
from cloudvslam.localization import Localizer
from cloudvslam.types import Status


def localize_with(database, dataset, selection, backend_settings, between_frames=None):
    config = LocalizationConfig(backend=backend_settings)
    landmark_map = LandmarkMap.load(database)
    with LandmarkDatabase(database) as store:
        extractor = FeatureExtractor.from_settings(store.feature_settings)
    backend = make_backend(config.backend, database, task_settings_of(config), landmark_map)
    try:
        localizer = Localizer.from_config(landmark_map, backend, extractor, config)
        results = []
        for position, index in enumerate(selection.indices(len(dataset))):
            if between_frames:
                between_frames(position, backend)
            results.append(localizer.localize(dataset.load_frame(index, with_depth=False)))
        return results, backend.describe()
    finally:
        backend.close()


def same_results(first, second):
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        assert (
            a.status,
            a.stage,
            a.rounds,
            a.best_landmark_id,
            a.inliers,
            a.matches,
            a.landmarks_searched,
        ) == (
            b.status,
            b.stage,
            b.rounds,
            b.best_landmark_id,
            b.inliers,
            b.matches,
            b.landmarks_searched,
        )
        if a.world_from_cam is not None:
            np.testing.assert_allclose(a.world_from_cam, b.world_from_cam, atol=1e-9)


def test_process_backend_equals_inline(small_room, small_room_db, small_room_lap):
    dataset = open_dataset(small_room)
    selection = FrameSelection(small_room_lap, None, 4)
    inline, _ = localize_with(small_room_db, dataset, selection, BackendSettings(name="inline"))
    assert sum(result.status is Status.OK for result in inline) >= 0.9 * len(inline)
    for workers in (2, 9):
        processed, description = localize_with(
            small_room_db, dataset, selection, BackendSettings(name="process", workers=workers)
        )
        same_results(inline, processed)
        assert len(description["workers"]) == workers
        used = {
            entry.split(":")[1].split("@")[0]
            for result in processed
            for entry in result.workers.split()
        }
        assert len(used) > 1  # the parts really went to several processes


def test_a_killed_worker_is_replaced_and_no_frame_is_lost(
    small_room, small_room_db, small_room_lap
):
    dataset = open_dataset(small_room)
    selection = FrameSelection(small_room_lap, small_room_lap + 40, 2)

    def kill_worker_one(position, backend):
        if position == 5:
            backend.transport.kill_worker(1)

    results, description = localize_with(
        small_room_db,
        dataset,
        selection,
        BackendSettings(name="process", workers=3),
        kill_worker_one,
    )
    assert len(results) == len(selection.indices(len(dataset)))
    assert all(result.status is not Status.ERROR for result in results)
    assert sum(result.retries for result in results) >= 1  # the dead worker's parts were re-sent
    assert sum(result.status is Status.OK for result in results) >= 0.9 * len(results)
    restarted = [worker for worker in description["workers"] if worker["restarts"]]
    assert len(restarted) == 1 and restarted[0]["alive"]


def test_a_missed_deadline_gives_partial_answers_not_a_hang(
    small_room, small_room_db, small_room_lap
):
    config = LocalizationConfig(backend=BackendSettings(name="process", workers=2))
    landmark_map = LandmarkMap.load(small_room_db)
    backend = make_backend(config.backend, small_room_db, task_settings_of(config), landmark_map)
    try:
        localizer = Localizer.from_config(landmark_map, backend, FeatureExtractor(), config)
        dataset = open_dataset(small_room)
        results = [
            localizer.localize(dataset.load_frame(index, with_depth=False), deadline_s=0.0005)
            for index in range(small_room_lap, small_room_lap + 6)
        ]
        # Then with time enough, the same backend answers fully again (stale answers dropped).
        full = localizer.localize(dataset.load_frame(small_room_lap + 6, with_depth=False))
    finally:
        backend.close()
    assert all(result.partial and result.status is Status.LOST for result in results)
    assert all("partial" in result.message for result in results)
    assert full.status is Status.OK and not full.partial
