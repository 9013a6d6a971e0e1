"""A bounded soak: 1,000 bad frames from 20 robots at once against one ``cloudvslam serve``
(a subprocess, so that its memory is its own), while well-behaved robots are all answered and
the master's peak memory stays within what its caps allow."""

from __future__ import annotations

import contextlib
import os
import random
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from bad_frames import CAMERA, MEGABYTE, message_head, raw_frame, with_depth, zero_depth_stream

from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.playback import Waker, run_sequence
from cloudvslam.remote.client import RemoteMaster
from cloudvslam.remote.protocol import (
    BYE,
    ERROR,
    FRAME,
    HELLO,
    MAX_MESSAGE_BYTES,
    RECEIVE_CHUNK_BYTES,
    RESULT,
    WELCOME,
    FrameMessage,
    decode_result,
    encode_frame,
    encode_json,
    receive_message,
    send_message,
)
from cloudvslam.remote.security import TOKEN_VARIABLE
from cloudvslam.remote.server import MAX_WAITING
from cloudvslam.types import Features, Status

TOKEN = "soak-test-token-0123456789abcdef"
BAD_ROBOTS = 20
BAD_FRAMES_EACH = 50
DECLARED_IDLE_BYTES = 60 * MEGABYTE  # what each robot's idle connection declares


def in_session_frames() -> dict[str, bytes]:
    """Bodies of frames the master refuses and answers, the session going on."""
    nan_keypoints = np.array([[np.nan, 3.0], [4.0, 5.0]], np.float32)
    nan_frame = FrameMessage(
        7, 70, 0, CAMERA, features=Features(nan_keypoints, np.zeros((2, 32), np.uint8))
    )
    raw = encode_frame(raw_frame(8))
    return {
        "bomb beyond the absolute cap": with_depth(raw, 8192, 8192, zero_depth_stream(8192, 8192)),
        "bomb beyond the camera": with_depth(raw, 4096, 4096, zero_depth_stream(4096, 4096)),
        "bomb within the caps": with_depth(raw, 480, 640, zero_depth_stream(1024, 1024)),
        "nan keypoints": encode_frame(nan_frame),
        "wrong raw size": raw[:200] + raw[260:],
        "truncated body": raw[:50],
    }


def stream_breakers() -> dict[str, bytes]:
    """Bytes after the hello that break the framing: the master says why and hangs up."""
    return {
        "wrong magic": b"XXXX" + message_head(FRAME, 10)[4:] + bytes(10),
        "huge declared length": message_head(FRAME, MAX_MESSAGE_BYTES + 1),
        "truncated stream": message_head(FRAME, 5000) + bytes(100),  # then the robot leaves
    }


def hello(connection: socket.socket, robot: str) -> None:
    send_message(connection, HELLO, encode_json({"robot": robot, "token": TOKEN}))
    assert receive_message(connection)[0] == WELCOME


def bad_robot(port: int, number: int, tally: dict, errors: list) -> None:
    """One robot's bad frames: 50 of them, refused and answered; those that break the framing
    each on a connection of its own."""
    rng = random.Random(number)
    refused, breakers = in_session_frames(), stream_breakers()
    kinds = [*refused, *breakers]
    try:
        session = socket.create_connection(("127.0.0.1", port), timeout=30)
        hello(session, f"bad-{number}")
        for _ in range(BAD_FRAMES_EACH):
            kind = rng.choice(kinds)
            if kind in refused:
                send_message(session, FRAME, refused[kind])
                answer, body = receive_message(session)
                if kind == "truncated body":  # no frame index to answer with
                    assert answer == ERROR and b"refused a frame" in body, kind
                else:
                    assert answer == RESULT, kind
                    assert decode_result(body)[0].status is Status.ERROR, kind
            else:
                with socket.create_connection(("127.0.0.1", port), timeout=30) as breaker:
                    hello(breaker, f"breaker-{number}")
                    breaker.sendall(breakers[kind])
                    if kind == "truncated stream":
                        breaker.shutdown(socket.SHUT_WR)
                    with contextlib.suppress(ConnectionResetError):
                        assert receive_message(breaker)[0] == ERROR, kind
            tally[kind] = tally.get(kind, 0) + 1
        send_message(session, BYE, b"")
        session.close()
    except Exception as error:  # the test reports it
        errors.append(f"bad robot {number}: {error!r}")


def idle_declarer(port: int) -> socket.socket:
    """A robot that declares a 60 MB frame, sends 1 kB of it, and waits."""
    connection = socket.create_connection(("127.0.0.1", port), timeout=30)
    hello(connection, "declarer")
    connection.sendall(message_head(FRAME, DECLARED_IDLE_BYTES) + bytes(1024))
    return connection


def good_robot(port: int, dataset, indices: list[int], outcome: dict, name: str) -> None:
    waker = Waker()
    robot = RemoteMaster(f"127.0.0.1:{port}", name, "robot", waker=waker, token=TOKEN.encode())
    try:
        frames = _Frames(dataset, indices)
        outcome[name] = run_sequence(frames, robot, FrameSelection(), waker=waker).results
    finally:
        robot.close()


class _Frames:
    """Some of a dataset's frames behind the dataset protocol."""

    def __init__(self, dataset, indices: list[int]) -> None:
        self._dataset, self._indices = dataset, indices
        self.path, self.camera, self.format_name = dataset.path, dataset.camera, "frames"
        self.has_depth = False

    def __len__(self) -> int:
        return len(self._indices)

    def timestamp_ns(self, index: int) -> int:
        return self._dataset.timestamp_ns(self._indices[index])

    def ground_truth(self, index: int):
        return None

    def load_frame(self, index: int, *, with_depth: bool = True):
        return self._dataset.load_frame(self._indices[index], with_depth=False)


def memory_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


def started_serve(database: Path, folder: Path) -> tuple[subprocess.Popen, int, Path]:
    token_file = folder / "token"
    token_file.write_text(TOKEN + "\n")
    token_file.chmod(0o600)
    log = folder / "serve.log"
    environment = {k: v for k, v in os.environ.items() if k != TOKEN_VARIABLE}
    command = [sys.executable, "-m", "cloudvslam.cli", "serve", "--db", str(database)]
    command += ["--listen", "127.0.0.1:0", "--token-file", str(token_file)]
    with open(log, "w") as output:
        process = subprocess.Popen(
            command, stdout=output, stderr=subprocess.STDOUT, env=environment
        )
    give_up = time.monotonic() + 60
    while "ready:" not in log.read_text():
        assert process.poll() is None and time.monotonic() < give_up, log.read_text()
        time.sleep(0.05)
    line = next(line for line in log.read_text().splitlines() if "ready:" in line)
    port = int(line.split("127.0.0.1:")[1].split()[0])
    return process, port, log


def test_a_thousand_bad_frames_from_twenty_robots_cost_bounded_memory(
    small_room, small_room_db, small_room_lap, tmp_path
):
    process, port, log = started_serve(small_room_db, tmp_path)
    try:
        baseline_kb = memory_kb(process.pid, "VmRSS")
        declarers = [idle_declarer(port) for _ in range(BAD_ROBOTS)]
        tally: dict[str, int] = {}
        errors: list[str] = []
        outcome: dict = {}
        dataset = open_dataset(small_room)
        threads = [
            threading.Thread(target=bad_robot, args=(port, number, tally, errors))
            for number in range(BAD_ROBOTS)
        ]
        threads += [
            threading.Thread(
                target=good_robot,
                args=(
                    port,
                    dataset,
                    list(range(small_room_lap + k, small_room_lap + 40, 4)),
                    outcome,
                    f"good-{k}",
                ),
            )
            for k in (0, 2)
        ]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
        peak_kb = memory_kb(process.pid, "VmHWM")
        for connection in declarers:
            connection.close()
    finally:
        process.terminate()
        process.wait(timeout=30)
    assert not errors, errors[:5]
    assert sum(tally.values()) == BAD_ROBOTS * BAD_FRAMES_EACH, tally
    assert len(outcome) == 2
    for name, results in outcome.items():  # every frame answered, none refused or dropped
        assert len(results) == 10, name
        answers = [(r.frame_index, r.status, r.message) for r in results]
        assert all(r.status not in (Status.ERROR, Status.DROPPED) for r in results), answers
        assert sum(r.status is Status.OK for r in results) >= 8, answers
    # What the caps allow above the loaded master: per robot connection, the largest message
    # really sent (received in chunks, then one copy) and what it may decode to (an image and
    # a depth of at most twice the camera a side, converted once); per good robot its queue;
    # and 64 MB for threads and the allocator.
    largest = max(len(body) for body in in_session_frames().values())
    decoded = CAMERA.width * CAMERA.height * 3 + 2 * (2 * CAMERA.width * 2 * CAMERA.height * 4)
    per_connection = 2 * largest + RECEIVE_CHUNK_BYTES + decoded
    bound = BAD_ROBOTS * per_connection + 2 * (MAX_WAITING + 2) * decoded + 64 * MEGABYTE
    grown = (peak_kb - baseline_kb) * 1024
    print(
        f"\nserve: {BAD_ROBOTS * BAD_FRAMES_EACH} bad frames {dict(sorted(tally.items()))}; "
        f"RSS {baseline_kb / 1024:.0f} MB loaded, peak {peak_kb / 1024:.0f} MB "
        f"(+{grown / MEGABYTE:.0f} MB; bound +{bound / MEGABYTE:.0f} MB; {BAD_ROBOTS} idle "
        "robots declared "
        f"{BAD_ROBOTS * DECLARED_IDLE_BYTES / MEGABYTE:.0f} MB)"
    )
    assert grown < bound, log.read_text()[-2000:]
