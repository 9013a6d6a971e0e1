"""Nothing a robot declares costs the master before its bytes arrive, nothing small expands into
something large, and a robot that stops talking is disconnected (so is a master, for a robot)."""

from __future__ import annotations

import socket
import struct
import threading
import time
import tracemalloc
import zlib

import cv2
import numpy as np
import pytest
from bad_frames import (
    CAMERA,
    MEGABYTE,
    message_head,
    raw_frame,
    with_depth,
    zero_depth_stream,
)

from cloudvslam.errors import BackendError
from cloudvslam.image_codec import EncodedImage, encode_image
from cloudvslam.remote import server as server_module
from cloudvslam.remote.client import RemoteMaster
from cloudvslam.remote.protocol import (
    ERROR,
    FRAME,
    HELLO,
    MAX_KEYPOINTS,
    RECEIVE_CHUNK_BYTES,
    RESULT,
    WELCOME,
    FrameMessage,
    ProtocolError,
    decode_frame,
    decode_result,
    encode_frame,
    encode_json,
    encoded_image_size,
    receive_message,
    send_message,
)
from cloudvslam.types import Camera, Features, Status
from conftest import address_of, running_master


def peak_bytes_of(call) -> int:
    tracemalloc.start()
    try:
        call()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


def test_zero_depth_stream_is_the_zlib_of_zeros():
    stream = zero_depth_stream(512, 512)
    assert zlib.decompress(stream) == bytes(512 * 512 * 4)


def test_a_declared_length_costs_nothing_until_its_bytes_arrive():
    """A 60 MB length prefix followed by 1 kB: the receiver held 60 MB at once (bytearray of
    the declared length); now it holds what came, in chunks."""
    robot, master = socket.socketpair()
    with robot, master:
        robot.sendall(message_head(FRAME, 60 * MEGABYTE) + b"\x01" * 1000)
        robot.shutdown(socket.SHUT_WR)

        def receive() -> None:
            with pytest.raises(ProtocolError, match="closed in the middle of a message"):
                receive_message(master)

        peak = peak_bytes_of(receive)
    print(f"peak {peak / MEGABYTE:.2f} MB for a 60 MB declaration")
    assert peak < RECEIVE_CHUNK_BYTES + MEGABYTE


def test_a_message_arrives_whole_across_many_chunks():
    robot, master = socket.socketpair()
    body = np.random.default_rng(5).integers(0, 256, 3 * RECEIVE_CHUNK_BYTES + 17, np.uint8)
    with robot, master:
        sender = threading.Thread(target=send_message, args=(robot, FRAME, body.tobytes()))
        sender.start()
        kind, received = receive_message(master)
        sender.join()
    assert kind == FRAME and received == body.tobytes()


def test_a_larger_message_than_allowed_is_refused_before_its_body():
    robot, master = socket.socketpair()
    with robot, master:
        robot.sendall(message_head(HELLO, 100_000))
        with pytest.raises(ProtocolError, match="100000-byte hello is larger than 65536"):
            receive_message(master, max_bytes=65536)


def test_a_zlib_depth_bomb_is_refused_before_it_expands():
    """260 kB declaring an 8192 x 8192 depth for a 320 x 240 camera cost 268 MB a frame."""
    body = with_depth(encode_frame(raw_frame()), 8192, 8192, zero_depth_stream(8192, 8192))
    assert len(body) < MEGABYTE

    def decode(body: bytes, why: str) -> int:
        def refused() -> None:
            with pytest.raises(ProtocolError, match=why):
                decode_frame(body)

        return peak_bytes_of(refused)

    peak = decode(body, "depth size 8192x8192 has more than 16777216 pixels")
    print(f"bomb of {len(body)} bytes: peak {peak / MEGABYTE:.2f} MB")
    assert peak < 4 * len(body)
    body = with_depth(encode_frame(raw_frame()), 4096, 4096, zero_depth_stream(4096, 4096))
    peak = decode(body, "depth size 4096x4096 for a 320x240 colour camera")
    assert peak < 4 * len(body)
    # Within the size caps (twice the camera a side), a stream that expands further than its
    # declared size stops at that size.
    body = with_depth(encode_frame(raw_frame()), 480, 640, zero_depth_stream(1024, 1024))
    peak = decode(body, "not decompress to exactly 1228800 bytes")
    assert peak < 4 * len(body) + 3 * 480 * 640 * 4


def test_image_sizes_are_capped_absolutely():
    huge = Camera(32768, 32768, 500.0, 500.0, 16384.0, 16384.0)
    body = encode_frame(raw_frame(camera=CAMERA))
    head = bytearray(body)
    struct.pack_into("<II", head, 24, huge.width, huge.height)
    with pytest.raises(ProtocolError, match="image size 32768x32768 is out of range"):
        decode_frame(bytes(head))
    struct.pack_into("<II", head, 24, 8192, 4096)  # each side allowed, not the pixels
    with pytest.raises(ProtocolError, match="more than 16777216 pixels"):
        decode_frame(bytes(head))


def test_encoded_image_size_reads_what_opencv_wrote():
    image = np.zeros((37, 53, 3), np.uint8)
    for codec in ("png", "jpeg"):
        assert encoded_image_size(codec, encode_image(image, codec).payload) == (53, 37)
    assert encoded_image_size("jpeg", b"\xff\xd8\x00garbage") is None
    assert encoded_image_size("png", b"not a png") is None


@pytest.mark.parametrize("codec", ["png", "jpeg"])
def test_an_image_declaring_another_size_than_its_camera_is_refused_before_decoding(codec):
    """A small PNG or JPEG whose header declares 20000 x 20000 made the decoder allocate it."""
    data = bytearray(cv2.imencode(f".{codec[:3]}", np.zeros((240, 320), np.uint8))[1].tobytes())
    if codec == "png":
        struct.pack_into(">II", data, 16, 20000, 20000)
    else:
        offset = data.index(b"\xff\xc0")
        struct.pack_into(">HH", data, offset + 5, 20000, 20000)
    message = raw_frame()
    message.image = EncodedImage(codec, bytes(data), (240, 320))
    with pytest.raises(ProtocolError, match=r"image of \(20000, 20000\) pixels .* 320x240"):
        decode_frame(encode_frame(message))


def features_frame(keypoints_uv: np.ndarray) -> FrameMessage:
    descriptors = np.zeros((len(keypoints_uv), 32), np.uint8)
    return FrameMessage(3, 30, 0, CAMERA, features=Features(keypoints_uv, descriptors))


def test_keypoints_are_capped_in_number_and_must_be_finite_pixels():
    good = np.array([[0.0, 0.0], [319.0, 239.0], [-20.0, 250.0]], np.float32)  # undistorted
    assert len(decode_frame(encode_frame(features_frame(good))).features) == 3
    for bad, why in (
        ([[np.nan, 5.0]], "1 keypoints are not finite"),
        ([[np.inf, 5.0]], "1 keypoints are not finite"),
        ([[5.0, 1e6]], "far outside its 320x240 image"),
    ):
        with pytest.raises(ProtocolError, match=why):
            decode_frame(encode_frame(features_frame(np.array(bad, np.float32))))
    many = np.zeros((MAX_KEYPOINTS + 1, 2), np.float32)
    with pytest.raises(ProtocolError, match=f"{MAX_KEYPOINTS + 1} keypoints, more than"):
        decode_frame(encode_frame(features_frame(many)))


def greeted(master) -> socket.socket:
    connection = socket.create_connection(master.address, timeout=10)
    send_message(connection, HELLO, encode_json({"robot": "slow"}))
    assert receive_message(connection)[0] == WELCOME
    return connection


def error_then_close(connection: socket.socket) -> str:
    kind, body = receive_message(connection)
    assert kind == ERROR
    assert receive_message(connection) is None  # then the master hangs up
    return body.decode()


def test_a_refused_frame_is_answered_and_the_session_goes_on(small_room_db):
    with running_master(small_room_db) as master, greeted(master) as robot:
        bomb = with_depth(encode_frame(raw_frame(4)), 8192, 8192, zero_depth_stream(8192, 8192))
        send_message(robot, FRAME, bomb)
        send_message(robot, FRAME, b"\x00" * 7)  # not even a header: an error message
        send_message(robot, FRAME, encode_frame(raw_frame(5)))
        kind, body = receive_message(robot)
        assert kind == RESULT
        refused = decode_result(body)[0]
        assert (refused.frame_index, refused.status) == (4, Status.ERROR)
        assert refused.message.startswith("the master refused this frame: frame 4: depth size")
        kind, body = receive_message(robot)
        assert kind == ERROR and b"refused a frame: truncated message" in body
        kind, body = receive_message(robot)
        answered = decode_result(body)[0]
        assert kind == RESULT and answered.frame_index == 5
        assert answered.status is not Status.ERROR, answered.message  # localized (no features)
    assert master.sessions[0].stats.refused == 2


def test_a_robot_that_sends_nothing_is_disconnected_after_the_idle_timeout(small_room_db):
    with running_master(small_room_db, {"idle_timeout_s": 0.3}) as master:
        with greeted(master) as robot:
            started = time.monotonic()
            message = error_then_close(robot)
            waited = time.monotonic() - started
        assert "no message for 0.3 s (idle timeout)" in message
        assert waited >= 0.3


def test_a_message_that_stops_halfway_times_out(small_room_db):
    with running_master(small_room_db, {"message_timeout_s": 0.3}) as master:
        with greeted(master) as robot:
            robot.sendall(message_head(FRAME, 5000) + b"\x00" * 100)
            message = error_then_close(robot)
        assert "a message stopped after 100 of 5000 bytes (message timeout)" in message


def test_a_robot_that_never_says_hello_is_disconnected(small_room_db, monkeypatch):
    monkeypatch.setattr(server_module, "HELLO_TIMEOUT_S", 0.3)
    with running_master(small_room_db) as master:
        with socket.create_connection(master.address, timeout=10) as robot:
            assert "no message for 0.3 s (idle timeout)" in error_then_close(robot)
        with socket.create_connection(master.address, timeout=10) as robot:
            robot.sendall(message_head(HELLO, 40) + b"{")  # a hello that stops
            assert "(message timeout)" in error_then_close(robot)
        robot = RemoteMaster(address_of(master), "after-the-silent-ones", "robot")
        robot.close()


def test_a_master_that_trickles_its_welcome_is_given_up(tmp_path):
    """A master that sends its welcome one byte at a time, for ever: each byte came within the
    socket's timeout, so the robot waited for ever; now the welcome must arrive whole within
    ``answer_timeout_s``."""
    listener = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def trickle() -> None:
        connection, _ = listener.accept()
        with connection:
            connection.recv(65536)  # the hello
            connection.sendall(message_head(WELCOME, 10_000))
            while not stop.wait(0.05):
                connection.sendall(b" ")

    thread = threading.Thread(target=trickle, daemon=True)
    thread.start()
    outcome: list[BaseException | None] = []

    def connect() -> None:
        try:
            host, port = listener.getsockname()
            RemoteMaster(f"{host}:{port}", answer_timeout_s=0.5)
            outcome.append(None)
        except BackendError as error:
            outcome.append(error)

    robot = threading.Thread(target=connect, daemon=True)
    robot.start()
    robot.join(timeout=20)
    stop.set()
    listener.close()
    assert outcome, "the robot still waits for the welcome"
    assert "did not welcome this robot" in str(outcome[0])
    assert "(message timeout)" in str(outcome[0])


def test_robots_beyond_the_connection_cap_are_turned_away(small_room_db, monkeypatch):
    monkeypatch.setattr(server_module, "MAX_CONNECTIONS", 2)
    with running_master(small_room_db) as master:
        first, second = (greeted(master) for _ in range(2))
        with first, second, socket.create_connection(master.address, timeout=10) as third:
            assert third.recv(1) == b""  # closed at once, before any hello
        give_up = time.monotonic() + 10  # the sessions of the two end as they see them leave
        while True:
            try:
                RemoteMaster(address_of(master), "once-there-is-room", "robot").close()
                break
            except BackendError:
                assert time.monotonic() < give_up, "no room after the robots left"
                time.sleep(0.05)
