"""The ros backend in this process against a real worker node: deadlines, stale answers."""

from __future__ import annotations

import time

import numpy as np
import pytest

from cloudvslam.backends.inline import inline_backend
from cloudvslam.building import build_database
from cloudvslam.database import LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import BackendError
from cloudvslam.features import FeatureExtractor
from cloudvslam.ros.wire import map_fingerprint
from cloudvslam.search.task import TaskSettings
from cloudvslam.synth import SynthSettings, generate_frames
from cloudvslam.types import QueryFeatures, SearchTask

pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    """A small synthetic map and one query frame of it."""
    from cloudvslam.datasets.tum import write_tum_sequence

    folder = tmp_path_factory.mktemp("room")
    settings = SynthSettings(width=320, height=240, lap_seconds=4, laps=1)
    write_tum_sequence(folder / "sequence", generate_frames(settings))
    database = folder / "map.db"
    build_database(open_dataset(folder / "sequence"), database, selection=FrameSelection(0, 120))
    frame = open_dataset(folder / "sequence").load_frame(37, with_depth=False)
    features = FeatureExtractor().extract(frame.color_bgr)
    return database, QueryFeatures(frame.index, frame.timestamp_ns, frame.camera, features)


def fingerprint_of(landmark_map):
    return map_fingerprint(landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors)


def test_without_workers_the_backend_says_so(test_node, room):
    from cloudvslam.ros.backend import RosTransport

    landmark_map = LandmarkMap.load(room[0])
    started = time.monotonic()
    with pytest.raises(BackendError, match="no search worker"):
        RosTransport(
            TaskSettings(),
            fingerprint_of(landmark_map),
            expected_workers=2,
            namespace="/empty_search",
            startup_timeout_s=0.5,
        )
    assert time.monotonic() - started < 10


def test_late_answers_make_a_round_partial_and_are_discarded_later(nodes, test_node, room):
    from cloudvslam.backends import SearchBackend
    from cloudvslam.ros.backend import RosTransport

    database, query = room
    landmark_map = LandmarkMap.load(database)
    worker = nodes.start(
        "worker", "worker", "--id", "4", "--db", str(database), "--namespace", "/room_search"
    )
    transport = RosTransport(
        TaskSettings(),
        fingerprint_of(landmark_map),
        expected_workers=1,
        namespace="/room_search",
        startup_timeout_s=120,
    )
    backend = SearchBackend(transport, networked=True)
    try:
        assert transport.workers() == [4], nodes.log(worker)
        ids = tuple(int(value) for value in landmark_map.ids)
        tasks = [SearchTask(part, ids[part::3]) for part in range(3)]
        late = backend.search(query, tasks, deadline_s=0.0)
        assert late.partial and late.missing_parts == [0, 1, 2] and not late.results

        full = backend.search(query, tasks, deadline_s=30.0)
        assert not full.partial and sorted(r.part for r in full.results) == [0, 1, 2]
        inline = inline_backend(landmark_map, TaskSettings()).search(query, tasks)
        for got, want in zip(
            sorted(full.results, key=lambda r: r.part),
            sorted(inline.results, key=lambda r: r.part),
            strict=True,
        ):
            assert got.worker == "ros-4" and got.landmarks_searched == want.landmarks_searched
            assert [c.landmark_id for c in got.candidates] == [
                c.landmark_id for c in want.candidates
            ]
            for have, expected in zip(got.candidates, want.candidates, strict=True):
                assert (have.inliers, have.matches) == (expected.inliers, expected.matches)
                np.testing.assert_array_equal(have.query_indices, expected.query_indices)
        # The first round's answers came after its deadline (or were skipped by the worker,
        # which saw a newer round); none of them reached the second round.
        give_up = time.monotonic() + 5
        while backend.describe()["workers"][0]["tasks_done"] < 3 and time.monotonic() < give_up:
            time.sleep(0.05)  # heartbeats report the count ten times a second
        described = backend.describe()["workers"][0]
        assert described["worker"] == "ros-4" and described["tasks_done"] >= 3
    finally:
        backend.close()
