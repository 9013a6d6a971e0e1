"""The byte encoding of features, assignments and results of --backend ros (no ROS needed)."""

from __future__ import annotations

import numpy as np
import pytest

from cloudvslam.ros.wire import (
    Assignment,
    Heartbeat,
    RoundId,
    WireError,
    decode_assignment,
    decode_features,
    decode_result,
    encode_assignment,
    encode_features,
    encode_result,
)
from cloudvslam.types import Camera, Candidate, Features, QueryFeatures, SearchTask, TaskResult

RNG = np.random.default_rng(3)
CAMERA = Camera(640, 480, 585.0, 585.5, 320.25, 240.75)


def make_query(count=300) -> QueryFeatures:
    return QueryFeatures(
        frame_index=512,
        timestamp_ns=17_066_666_667,
        camera=CAMERA,
        features=Features(
            RNG.uniform(0, 640, (count, 2)).astype(np.float32),
            RNG.integers(0, 256, (count, 32), dtype=np.uint8),
        ),
    )


def test_features_round_trip_exactly():
    query = make_query()
    round_id, decoded = decode_features(encode_features(RoundId(2**62 + 5, 41), query))
    assert round_id == RoundId(2**62 + 5, 41)
    assert (decoded.frame_index, decoded.timestamp_ns, decoded.camera) == (
        query.frame_index,
        query.timestamp_ns,
        query.camera,
    )
    np.testing.assert_array_equal(decoded.features.keypoints_uv, query.features.keypoints_uv)
    np.testing.assert_array_equal(decoded.features.descriptors, query.features.descriptors)
    assert decoded.features.keypoints_uv.dtype == np.float32


def test_zero_features_round_trip():
    _, decoded = decode_features(encode_features(RoundId(1, 1), make_query(0)))
    assert len(decoded.features) == 0 and decoded.features.descriptors.shape == (0, 32)


def test_assignments_round_trip():
    entries = [
        Assignment(0, SearchTask(3, (1, 2, 2**40)), 0),
        Assignment(7, SearchTask(4, ()), 2),
    ]
    round_id, decoded = decode_assignment(encode_assignment(RoundId(9, 10), entries))
    assert round_id == RoundId(9, 10) and decoded == entries


def test_results_round_trip_with_and_without_pose_and_error():
    pose = np.eye(4)
    pose[:3, 3] = [0.5, -1.25, 3.0]
    result = TaskResult(
        part=5,
        candidates=[
            Candidate(
                11,
                40,
                55,
                np.arange(40, dtype=np.int32),
                np.arange(40, 80, dtype=np.int32),
                pose,
            ),
            Candidate(12, 0, 13, np.zeros(0, np.int32), np.zeros(0, np.int32), None),
        ],
        worker="ros-2",
        node="cloud-node-7",
        matching_ms=1.5,
        verification_ms=2.25,
        landmarks_searched=17,
        error=None,
    )
    decoded = decode_result(encode_result(RoundId(4, 8), 2, 1, result))
    assert (decoded.round_id, decoded.worker, decoded.attempt) == (RoundId(4, 8), 2, 1)
    got = decoded.result
    assert (got.part, got.worker, got.node, got.landmarks_searched, got.error) == (
        5,
        "ros-2",
        "cloud-node-7",
        17,
        None,
    )
    assert (got.matching_ms, got.verification_ms) == (1.5, 2.25)
    for want, have in zip(result.candidates, got.candidates, strict=True):
        assert (have.landmark_id, have.inliers, have.matches) == (
            want.landmark_id,
            want.inliers,
            want.matches,
        )
        np.testing.assert_array_equal(have.query_indices, want.query_indices)
        np.testing.assert_array_equal(have.landmark_indices, want.landmark_indices)
        if want.cam_from_world is None:
            assert have.cam_from_world is None
        else:
            np.testing.assert_array_equal(have.cam_from_world, want.cam_from_world)

    failed = TaskResult(part=1, candidates=[], node="n", error="landmark 9 is not in this map")
    assert decode_result(encode_result(RoundId(1, 1), 0, 0, failed)).result.error == failed.error


def test_foreign_truncated_and_padded_records_are_rejected():
    data = encode_features(RoundId(1, 2), make_query(10))
    with pytest.raises(WireError, match="not a assignment record"):
        decode_assignment(data)
    with pytest.raises(WireError, match="truncated"):
        decode_features(data[:-1])
    with pytest.raises(WireError, match="trailing"):
        decode_features(data + b"\x00")
    with pytest.raises(WireError, match="version"):
        decode_features(data[:4] + b"\x09" + data[5:])


def test_heartbeats_are_json_and_keep_unknown_fields():
    beat = Heartbeat(worker=3, node="n", pid=10, landmarks=34, connected=True, extra={"x": 1})
    decoded = Heartbeat.from_json(beat.to_json())
    assert decoded == beat
    with pytest.raises(WireError):
        Heartbeat.from_json("[1, 2]")


def test_an_error_text_that_is_not_utf8_is_kept_not_a_crash():
    failed = TaskResult(part=1, candidates=[], node="n", error="x")
    data = bytearray(encode_result(RoundId(1, 1), 0, 0, failed))
    position = data.index(b"x")
    data[position : position + 1] = b"\xff"
    assert decode_result(bytes(data)).result.error == "\ufffd"


def test_data_that_is_not_bytes_is_a_wire_error():
    with pytest.raises(WireError, match="must be bytes"):
        decode_features([67, 86, 81, 70, 300])
    with pytest.raises(WireError, match="must be bytes"):
        decode_assignment(None)


@pytest.mark.parametrize(
    "camera",
    [
        Camera(640, 480, float("nan"), 585.0, 320.0, 240.0),
        Camera(640, 480, 585.0, -1.0, 320.0, 240.0),
        Camera(640, 480, 585.0, 585.0, float("inf"), 240.0),
        Camera(0, 480, 585.0, 585.0, 320.0, 240.0),
    ],
)
def test_features_with_an_unusable_camera_are_rejected(camera):
    query = make_query(3)
    query.camera = camera
    with pytest.raises(WireError, match="frame 512"):
        decode_features(encode_features(RoundId(1, 1), query))


def test_features_with_non_finite_keypoints_are_rejected():
    query = make_query(3)
    query.features.keypoints_uv[1, 0] = np.nan
    with pytest.raises(WireError, match="non-finite"):
        decode_features(encode_features(RoundId(1, 1), query))


def test_candidates_with_negative_indices_or_a_non_finite_pose_are_rejected():
    bad_index = Candidate(3, 1, 1, np.array([-1], np.int32), np.array([0], np.int32), None)
    bad_pose = Candidate(
        4, 1, 1, np.array([0], np.int32), np.array([0], np.int32), np.full((4, 4), np.nan)
    )
    for candidate, message in ((bad_index, "negative"), (bad_pose, "not finite")):
        data = encode_result(RoundId(1, 1), 0, 0, TaskResult(part=0, candidates=[candidate]))
        with pytest.raises(WireError, match=message):
            decode_result(data)


@pytest.mark.parametrize(
    "text",
    [
        "[" * 100_000,
        '{"worker": "three"}',
        '{"worker": 1, "pid": "x"}',
        '{"worker": true}',
        "7",
        "{}",
    ],
)
def test_malformed_heartbeats_are_wire_errors(text):
    with pytest.raises(WireError, match="not a worker heartbeat"):
        Heartbeat.from_json(text)


def test_the_monitor_reads_before_and_after_the_first_answer():
    """Its live line and summary exist before any status came (no latency yet), then give
    the latency of the answered frames."""
    import json

    from cloudvslam.ros.common.monitor import Monitor

    monitor = Monitor()
    monitor.on_image(1_000)
    assert "0 answered" in monitor.live_line() and "latency" not in monitor.live_line()
    assert "in the node                  -" in monitor.summary().text()
    monitor.on_status(json.dumps({"status": "ok", "stamp_ns": 1_000, "latency_ms": 12.5}))
    line = monitor.live_line()
    assert "1 answered (1 ok" in line and "latency p50" in line
    assert monitor.summary().node_latency_ms["p50"] == 12.5


def test_the_monitor_gives_stamp_to_answer_only_for_stamps_of_this_clock():
    """Recorded stamps (7-Scenes: seconds from 0) against this machine's clock gave "image
    stamp -> answer here p50 1798101189342.7 ms"; now that row says why it is empty. Stamps
    of now (``play --stamp now``) give the latency."""
    import json
    import time

    from cloudvslam.ros.common.monitor import Monitor

    recorded, live = Monitor(), Monitor()
    for index in range(3):
        recorded.on_status(json.dumps({"status": "ok", "stamp_ns": index * 33_000_000}))
        stamp = time.time_ns() - 40_000_000  # an image stamped 40 ms ago
        live.on_status(json.dumps({"status": "ok", "stamp_ns": stamp}))
    old = recorded.summary()
    assert old.stamps_on_this_clock is False and not old.stamp_to_answer_ms.get("count")
    assert "image stamps are not this machine's clock" in old.text()
    new = live.summary()
    assert new.stamps_on_this_clock is True and new.stamp_to_answer_ms["count"] == 3
    assert 40.0 <= new.stamp_to_answer_ms["p50"] < 1_000.0
    assert "not this machine's clock" not in new.text()
