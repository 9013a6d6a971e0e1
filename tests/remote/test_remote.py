"""The master in the cloud over TCP, and the camera process: same answers as the localizer here."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudvslam.assembly import load_map, started_backend
from cloudvslam.camera import CameraFeed, CameraPlayer
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import BackendError
from cloudvslam.pipeline import localize_dataset
from cloudvslam.playback import Waker, run_sequence
from cloudvslam.remote.client import RemoteMaster
from cloudvslam.remote.protocol import (
    BYE,
    ERROR,
    FRAME,
    HELLO,
    RESULT,
    WELCOME,
    decode_result,
    encode_frame,
    encode_json,
    frame_message,
    receive_message,
    send_message,
)
from cloudvslam.remote.server import LocalizationServer
from cloudvslam.types import Status


@pytest.fixture(scope="module")
def master(small_room_db):
    """``cloudvslam serve`` in a thread: inline backend, a free loopback port."""
    config = LocalizationConfig()
    loaded = load_map(small_room_db)
    with started_backend(config, small_room_db, loaded) as backend:
        server = LocalizationServer(loaded, config, backend, "127.0.0.1", 0)
        thread = server.start()
        yield server
        server.stop()
        thread.join(timeout=10)


def address_of(server) -> str:
    return f"{server.address[0]}:{server.address[1]}"


def run(small_room, small_room_db, out, selection, **backend):
    config = make_settings(LocalizationConfig, {"backend": backend} if backend else {})
    database = None if backend.get("name") == "remote" else small_room_db
    return localize_dataset(small_room, database, out, config, selection)


def test_a_remote_master_gives_the_very_same_trajectory(
    master, small_room, small_room_db, small_room_lap, tmp_path
):
    selection = FrameSelection(small_room_lap, None, 3)
    here = run(small_room, small_room_db, tmp_path / "here", selection)
    remote = {"name": "remote", "address": address_of(master)}
    features = run(small_room, small_room_db, tmp_path / "features", selection, **remote)
    run(
        small_room,
        small_room_db,
        tmp_path / "png",
        selection,
        extract_on="cloud",
        image_codec="png",
        **remote,
    )
    reference = (tmp_path / "here" / "trajectory.txt").read_bytes()
    assert here.evaluation.success_of_queries["10cm_10deg"] > 0.9
    # ORB on the robot or (lossless images) in the cloud: the same features, the same poses.
    assert (tmp_path / "features" / "trajectory.txt").read_bytes() == reference
    assert (tmp_path / "png" / "trajectory.txt").read_bytes() == reference
    described = features.config["run"]["backend"]
    assert described["backend"] == "remote" and described["bytes_up"] > 0
    assert described["master"]["landmarks"] == 24


def test_several_robots_with_different_cameras_at_once(
    master, small_room, small_room_lap, tmp_path
):
    dataset = open_dataset(small_room)
    indices = list(range(small_room_lap, small_room_lap + 60, 2))

    def localize(scale: float, results: dict) -> None:
        waker = Waker()
        robot = RemoteMaster(address_of(master), f"robot-{scale}", "robot", window=2, waker=waker)
        try:
            frames = []
            for index in indices:
                frame = dataset.load_frame(index, with_depth=False)
                if scale != 1.0:  # a smaller camera: image and intrinsics scaled to match
                    frame.color_bgr = cv2.resize(frame.color_bgr, None, fx=scale, fy=scale)
                    frame.camera = frame.camera.scaled(scale)
                frames.append(frame)
            record = run_sequence(
                _FramesDataset(dataset, frames), robot, FrameSelection(), waker=waker
            )
            results[scale] = record.results
        finally:
            robot.close()

    results: dict = {}
    threads = [threading.Thread(target=localize, args=(s, results)) for s in (1.0, 0.5)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=300)
    for scale in (1.0, 0.5):
        assert len(results[scale]) == len(indices)
        errors = []
        for index, result in zip(indices, results[scale], strict=True):
            assert result.frame_index == index
            truth = dataset.ground_truth(index)
            if result.status is Status.OK:
                errors.append(np.linalg.norm(result.world_from_cam[:3, 3] - truth[:3, 3]))
        assert len(errors) >= 0.9 * len(indices), scale
        assert np.median(errors) < 0.03, scale


class _FramesDataset:
    """Prepared frames behind the dataset protocol (what a robot's camera would give)."""

    def __init__(self, dataset, frames) -> None:
        self._frames, self.path, self.camera = frames, dataset.path, frames[0].camera
        self.format_name, self.has_depth = "frames", False

    def __len__(self) -> int:
        return len(self._frames)

    def timestamp_ns(self, index: int) -> int:
        return self._frames[index].timestamp_ns

    def ground_truth(self, index: int):
        return None

    def load_frame(self, index: int, *, with_depth: bool = True):
        return self._frames[index]


def test_a_malformed_robot_is_told_and_the_master_serves_the_next(master):
    with socket.create_connection(master.address, timeout=10) as rogue:
        send_message(rogue, HELLO, encode_json({"robot": "rogue"}))
        receive_message(rogue)  # the welcome
        send_message(rogue, FRAME, b"\x00" * 7)  # not a frame
        kind, body = receive_message(rogue)
        assert kind == ERROR and b"truncated" in body
    robot = RemoteMaster(address_of(master), "after-the-rogue", "robot")
    try:
        assert robot.welcome["landmarks"] == 24
    finally:
        robot.close()


def test_a_frame_that_breaks_the_master_is_an_error_answer_and_the_session_goes_on(
    master, small_room
):
    """Keypoints holding NaN failed deep in the search (not a CloudVslamError) and ended the
    session's worker thread: the robot waited for ever. Now that frame is refused when it is
    decoded, answered with an error naming what, and the next is localized."""
    frame = open_dataset(small_room).load_frame(30, with_depth=False)
    good = frame_message(frame, None, True, "raw", master.loaded.extractor)
    broken = frame_message(frame, None, True, "raw", master.loaded.extractor)
    broken.features.keypoints_uv[:5] = np.nan
    broken.frame_index = 29
    with socket.create_connection(master.address, timeout=30) as robot:
        send_message(robot, HELLO, encode_json({"robot": "nan-keypoints"}))
        assert receive_message(robot)[0] == WELCOME
        for message in (broken, good):
            send_message(robot, FRAME, encode_frame(message))
        answers = []
        for _ in range(2):
            kind, body = receive_message(robot)
            assert kind == RESULT
            answers.append(decode_result(body)[0])
        send_message(robot, BYE, b"")
    first, second = sorted(answers, key=lambda result: result.frame_index)
    assert first.frame_index == 29 and first.status is Status.ERROR
    assert first.message.startswith("the master refused this frame: frame 29: 5 keypoints are")
    assert second.frame_index == 30 and second.status is Status.OK


def test_a_master_that_stops_answering_fails_the_frames_instead_of_hanging(small_room):
    """A master that welcomes the robot, then never answers: every frame in flight, and every
    later one, is an error after ``answer_timeout_s`` (a robot never waits for ever)."""
    from cloudvslam.config import FeatureSettings
    from cloudvslam.remote.protocol import VERSION

    listener = socket.create_server(("127.0.0.1", 0))
    accepted = []

    def silent_master():
        connection, _ = listener.accept()
        accepted.append(connection)
        receive_message(connection)  # the hello
        welcome = {
            "protocol": VERSION,
            "session": 1,
            "features": FeatureSettings().model_dump(),
            "backend": "inline",
            "workers": 1,
            "landmarks": 1,
            "pose_mode": "auto",
        }
        send_message(connection, WELCOME, encode_json(welcome))

    thread = threading.Thread(target=silent_master, daemon=True)
    thread.start()
    host, port = listener.getsockname()
    robot = RemoteMaster(f"{host}:{port}", "waiting", "robot", answer_timeout_s=0.5)
    try:
        frames = [open_dataset(small_room).load_frame(index) for index in (10, 11)]
        robot.submit(frames[0], None, True)
        give_up, results = time.monotonic() + 10, []
        while not results and time.monotonic() < give_up:
            time.sleep(0.05)
            results += robot.collect()
        assert [result.frame_index for result in results] == [10]
        assert results[0].status is Status.ERROR
        assert "sent nothing for 0.5 s with 1 frame(s) in flight" in results[0].message
        robot.submit(frames[1], None, True)  # the master is lost: answered at once
        later = robot.collect()
        assert [(result.frame_index, result.status) for result in later] == [(11, Status.ERROR)]
    finally:
        robot.close()
        for connection in accepted:
            connection.close()
        listener.close()


def test_no_master_is_a_clear_error():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(BackendError, match="cannot reach the master"):
        RemoteMaster(f"127.0.0.1:{port}")


def test_a_camera_process_feeds_every_frame_in_real_time(
    small_room, small_room_db, small_room_lap, tmp_path
):
    dataset = open_dataset(small_room)
    indices = list(range(small_room_lap, small_room_lap + 40))
    socket_path = Path(tmp_path) / "camera.sock"
    player = CameraPlayer(dataset, indices, 1.0, socket_path)
    thread = threading.Thread(target=player.play, daemon=True)
    thread.start()
    try:
        config = LocalizationConfig()
        loaded = load_map(small_room_db)
        with started_backend(config, small_room_db, loaded) as backend:
            from cloudvslam.assembly import make_localizer

            localizer = make_localizer(loaded, config, backend)
            waker = Waker()
            feed = CameraFeed(socket_path, waker)
            record = run_sequence(
                dataset,
                localizer,
                FrameSelection(small_room_lap, small_room_lap + 40),
                realtime=True,
                waker=waker,
                feed=feed,
            )
    finally:
        thread.join(timeout=30)
        player.close()
    # 10 Hz frames and a localizer much faster than that: nothing dropped, all answered.
    assert [result.frame_index for result in record.results] == indices
    assert player.published == 40
    assert sum(result.status is Status.OK for result in record.results) >= 36
    assert all(result.timings_ms["end_to_end"] < 1000 for result in record.results)
    assert not player.memory_path.exists()  # the ring is removed with the camera


def test_frames_carry_depth_and_distortion_losslessly_and_bad_depth_is_a_protocol_error():
    from cloudvslam.features import FeatureExtractor
    from cloudvslam.remote.protocol import ProtocolError, decode_frame, encode_frame, frame_message
    from cloudvslam.rgbd_pose import keypoint_depths
    from cloudvslam.types import Camera, Frame

    rng = np.random.default_rng(3)
    camera = Camera(160, 120, 150.0, 150.0, 80.0, 60.0, k1=-0.13, k2=0.09)  # distorted
    image = (rng.random((120, 160, 3)) * 255).astype(np.uint8)
    depth = (0.5 + 3 * rng.random((120, 160))).astype(np.float32)
    depth[:10] = np.nan  # holes stay holes
    frame = Frame(7, 70, image, camera, depth_m=depth)
    extractor = FeatureExtractor()
    sent = frame_message(frame, None, True, "png", extractor)
    received = decode_frame(encode_frame(sent))
    assert received.camera == camera  # the distortion travels, and the robot undistorts
    local = extractor.extract(image, camera=camera)
    np.testing.assert_array_equal(received.features.keypoints_uv, local.keypoints_uv)
    expected = keypoint_depths(received.features.keypoints_uv, depth, camera)
    np.testing.assert_array_equal(received.keypoint_depth_m, expected)
    assert np.isfinite(expected).sum() > 10
    received = decode_frame(encode_frame(frame_message(frame, None, True, "png")))
    np.testing.assert_array_equal(received.depth_m, depth)  # NaN compares equal here
    no_depth = Frame(7, 70, image, camera)
    assert decode_frame(encode_frame(frame_message(no_depth, None, True, "png"))).depth_m is None
    body = encode_frame(frame_message(frame, None, True, "png"))
    with pytest.raises(ProtocolError, match="depth"):
        decode_frame(body[:-5])  # truncated depth
    with pytest.raises(ProtocolError, match="depth"):
        decode_frame(body[:-40] + b"\x00" * 40)  # corrupt zlib stream
