"""A camera in a process of its own: the dataset played at its recorded rate into shared memory.

Reading and decoding a dataset's files is what a camera driver does, not the robot's
computer; so that a benchmark can charge the robot only for what the robot computes, the
camera can run as another process (``cloudvslam camera``). It writes each frame, at its release
time, into a ring of slots in ``/dev/shm`` and tells the robot over a Unix socket which slot
holds which frame. The robot (``CameraFeed``, a ``playback.FrameFeed``) maps the ring and
copies out only the newest frame when it is free to take one; frames it never took are
dropped, exactly as with the in-process player. Like a driver's DMA buffers, the pixels are
never copied through the socket.

The socket carries one JSON line per message: a hello (ring layout, frame count), one line
per released frame (sequence, slot, position, release time on the shared monotonic clock
``time.perf_counter``), and an end line.
"""

from __future__ import annotations

import contextlib
import json
import logging
import mmap
import os
import socket
import struct
import threading
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cloudvslam.backends.shared_memory import shared_folder, sweep_stale_files
from cloudvslam.datasets import Dataset
from cloudvslam.errors import BackendError, DatasetError
from cloudvslam.outputs import check_socket_path, remove_stale_socket
from cloudvslam.playback import START_DELAY_S, Delivery, Waker, load_frame
from cloudvslam.types import Camera, Frame, LocalizationResult, Status

logger = logging.getLogger(__name__)

SLOTS = 4
HEADER_BYTES = 4096
JPEG_BYTES = 4 * 1024 * 1024
CONNECT_TIMEOUT_S = 60.0
_SEQUENCE = struct.Struct("<QI")  # sequence, header length


class CameraPlayer:
    """The camera process's side: plays frames into the ring for one robot.

    Args:
        dataset: The sequence.
        indices: Frames to play, in order.
        rate: Speed factor of the recorded times.
        socket_path: The Unix socket the robot connects to.
        with_jpeg: Deliver the colour file's JPEG bytes too (a camera that gives JPEG).

    Raises:
        DatasetError: If there is nothing to play.
        ConfigError: If anything but a stale socket is at ``socket_path`` (a file, a folder,
            a socket another camera listens on): nothing is replaced, nothing is created.
        BackendError: If the socket or the shared memory cannot be created.
    """

    def __init__(
        self,
        dataset: Dataset,
        indices: list[int],
        rate: float,
        socket_path: Path,
        with_jpeg: bool = False,
    ) -> None:
        if not indices:
            raise DatasetError(f"{dataset.path}: no frames selected to play")
        self.dataset, self.indices, self.rate, self.with_jpeg = dataset, indices, rate, with_jpeg
        self.socket_path = Path(socket_path)
        camera = dataset.camera
        self.pixel_bytes = camera.width * camera.height * 3
        self.slot_bytes = HEADER_BYTES + self.pixel_bytes + (JPEG_BYTES if with_jpeg else 0)
        check_socket_path(self.socket_path, (dataset.path,))  # before anything is created
        remove_stale_socket(self.socket_path)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._listener.bind(str(self.socket_path))
        except OSError as error:
            self._listener.close()
            raise BackendError(f"cannot listen on {self.socket_path} ({error.strerror})") from None
        self._bound = True
        try:
            self._memory, self.memory_path = _create_ring(SLOTS * self.slot_bytes)
        except BaseException:
            self.close()
            raise
        self._listener.listen(1)
        self.published = 0

    def play(self, connect_timeout_s: float = CONNECT_TIMEOUT_S) -> int:
        """Wait for the robot, then release every frame at its time; return frames released."""
        self._listener.settimeout(connect_timeout_s)
        try:
            robot, _ = self._listener.accept()
        except TimeoutError:
            raise BackendError(
                f"no robot connected to {self.socket_path} within {connect_timeout_s:.0f} s"
            ) from None
        with robot:

            def send(message: object) -> None:  # one line, sent at once (no buffering)
                robot.sendall((json.dumps(message) + "\n").encode())

            hello = {
                "memory": str(self.memory_path),
                "slots": SLOTS,
                "slot_bytes": self.slot_bytes,
                "header_bytes": HEADER_BYTES,
                "pixel_bytes": self.pixel_bytes,
                "total": len(self.indices),
            }
            send(hello)
            first_stamp = self.dataset.timestamp_ns(self.indices[0])
            started_at = time.perf_counter() + START_DELAY_S
            send({"started_at": started_at})
            for position, index in enumerate(self.indices):
                item = load_frame(self.dataset, index, self.with_jpeg)
                offset_s = (self.dataset.timestamp_ns(index) - first_stamp) / 1e9 / self.rate
                release = started_at + offset_s
                delay = release - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                sequence = position + 1
                slot = sequence % SLOTS
                self._write(slot, sequence, position, item)
                arrival = max(release, time.perf_counter())
                try:
                    send([sequence, slot, position, arrival])
                except OSError:
                    logger.warning("the robot went away after %d frames", position)
                    return position
                self.published += 1
            with contextlib.suppress(OSError):
                send({"end": self.published})
        return self.published

    def _write(
        self, slot: int, sequence: int, position: int, item: Frame | LocalizationResult
    ) -> None:
        start = slot * self.slot_bytes
        header: dict = {"position": position}
        if isinstance(item, LocalizationResult):
            header.update(index=item.frame_index, stamp=item.timestamp_ns, error=item.message)
        else:
            pixels = np.ascontiguousarray(item.color_bgr)
            if pixels.nbytes > self.pixel_bytes or pixels.ndim != 3:
                header.update(
                    index=item.index,
                    stamp=item.timestamp_ns,
                    error=f"{item.source}: a {pixels.shape} image does not fit the camera's "
                    f"{self.dataset.camera.width}x{self.dataset.camera.height} frames",
                )
            else:
                jpeg = (
                    item.color_jpeg
                    if item.color_jpeg and len(item.color_jpeg) <= JPEG_BYTES
                    else None
                )
                header.update(
                    index=item.index,
                    stamp=item.timestamp_ns,
                    camera=asdict(item.camera),
                    shape=list(pixels.shape),
                    source=item.source,
                    jpeg=len(jpeg) if jpeg else 0,
                )
                body = start + HEADER_BYTES
                self._memory[body : body + pixels.nbytes] = pixels.tobytes()
                if jpeg:
                    jpeg_start = body + self.pixel_bytes
                    self._memory[jpeg_start : jpeg_start + len(jpeg)] = jpeg
        text = json.dumps(header).encode()[: HEADER_BYTES - _SEQUENCE.size]
        self._memory[start + _SEQUENCE.size : start + _SEQUENCE.size + len(text)] = text
        _SEQUENCE.pack_into(self._memory, start, sequence, len(text))

    def close(self) -> None:
        with contextlib.suppress(OSError, AttributeError):
            self._listener.close()
        if getattr(self, "_bound", False):  # only the socket this player made
            self._bound = False
            remove_stale_socket(self.socket_path)
        with contextlib.suppress(ValueError, BufferError, AttributeError):
            self._memory.close()
        with contextlib.suppress(OSError, AttributeError):
            self.memory_path.unlink()


def _create_ring(size: int) -> tuple[mmap.mmap, Path]:
    """A new shared-memory file of ``size`` bytes in ``/dev/shm``, mapped; removed on error.

    Raises:
        BackendError: If it cannot be created (no space in ``/dev/shm``).
    """
    sweep_stale_files()
    path = shared_folder() / f"cloudvslam-{os.getpid()}-{os.urandom(6).hex()}-camera"
    try:
        descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    except OSError as error:
        raise BackendError(f"{path}: cannot create the frame ring ({error.strerror})") from None
    try:
        os.ftruncate(descriptor, size)
        return mmap.mmap(descriptor, size), path
    except BaseException as error:
        with contextlib.suppress(OSError):
            path.unlink()
        if isinstance(error, OSError):
            raise BackendError(f"{path}: cannot create the frame ring ({error.strerror})") from None
        raise
    finally:
        os.close(descriptor)


class CameraFeed:
    """The robot's side: the newest frame of a camera process, copied out when taken.

    Args:
        socket_path: The camera's Unix socket (``cloudvslam camera --socket``).
        waker: Notified at each released frame.
        connect_timeout_s: How long to wait for the camera to be there.

    Raises:
        BackendError: If no camera answers at the socket.
    """

    def __init__(
        self,
        socket_path: Path,
        waker: Waker | None = None,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
    ) -> None:
        self._waker = waker
        self._socket = _connect(Path(socket_path), connect_timeout_s)
        self._lines = self._socket.makefile("r")
        hello = json.loads(self._lines.readline() or "{}")
        if "memory" not in hello:
            raise BackendError(f"{socket_path}: not a cloudvslam camera")
        self.total = int(hello["total"])
        self._slots, self._slot_bytes = int(hello["slots"]), int(hello["slot_bytes"])
        self._header_bytes, self._pixel_bytes = (
            int(hello["header_bytes"]),
            int(hello["pixel_bytes"]),
        )
        descriptor = os.open(hello["memory"], os.O_RDONLY)
        try:
            self._memory = mmap.mmap(descriptor, 0, access=mmap.ACCESS_READ)
        finally:
            os.close(descriptor)
        self.started_at = float(json.loads(self._lines.readline())["started_at"])
        self._lock = threading.Lock()
        self._newest: tuple[int, int, int, float] | None = None
        self._dropped: list[int] = []
        self._ended = False
        self._reader = threading.Thread(target=self._read, name="cloudvslam-camera", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        try:
            for line in self._lines:
                message = json.loads(line)
                if isinstance(message, dict):
                    break  # the end
                sequence, slot, position, arrival = message
                with self._lock:
                    if self._newest is not None:
                        self._dropped.append(self._newest[2])
                    self._newest = (int(sequence), int(slot), int(position), float(arrival))
                if self._waker:
                    self._waker.notify()
        except (OSError, ValueError) as error:
            logger.warning("the camera stream ended: %s", error)
        finally:
            with self._lock:
                self._ended = True
            if self._waker:
                self._waker.notify()

    def take(self) -> Delivery | None:
        with self._lock:
            newest, self._newest = self._newest, None
        if newest is None:
            return None
        sequence, slot, position, arrival = newest
        item = self._copy(slot, sequence, position)
        if item is None:  # overwritten while copying: the camera lapped the robot
            with self._lock:
                self._dropped.append(position)
            return None
        return Delivery(position, item, arrival)

    def _copy(self, slot: int, sequence: int, position: int) -> Frame | LocalizationResult | None:
        start = slot * self._slot_bytes
        found, length = _SEQUENCE.unpack_from(self._memory, start)
        if found != sequence:
            return None
        header = json.loads(self._memory[start + _SEQUENCE.size : start + _SEQUENCE.size + length])
        if "error" in header:
            item: Frame | LocalizationResult = LocalizationResult(
                header["index"], header["stamp"], Status.ERROR, message=header["error"]
            )
        else:
            shape = tuple(header["shape"])
            body = start + self._header_bytes
            count = int(np.prod(shape))
            pixels = np.frombuffer(self._memory, np.uint8, count, body).reshape(shape).copy()
            jpeg = None
            if header["jpeg"]:
                jpeg_start = body + self._pixel_bytes
                jpeg = bytes(self._memory[jpeg_start : jpeg_start + header["jpeg"]])
            item = Frame(
                header["index"],
                header["stamp"],
                pixels,
                Camera(**header["camera"]),
                source=header["source"],
                color_jpeg=jpeg,
            )
        if _SEQUENCE.unpack_from(self._memory, start)[0] != sequence:
            return None
        return item

    @property
    def finished(self) -> bool:
        with self._lock:
            return self._ended and self._newest is None

    def dropped_positions(self) -> list[int]:
        with self._lock:
            return list(self._dropped)

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self._socket.close()
        self._reader.join(timeout=5)
        with contextlib.suppress(ValueError, BufferError):
            self._memory.close()


def _connect(path: Path, timeout_s: float) -> socket.socket:
    give_up = time.monotonic() + timeout_s
    while True:
        connection = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            connection.connect(str(path))
            return connection
        except OSError as error:
            connection.close()
            if time.monotonic() > give_up:
                raise BackendError(
                    f"no camera at {path} ({error.strerror}); start `cloudvslam camera` first"
                ) from None
            time.sleep(0.1)


def play_camera(
    dataset: Dataset,
    indices: list[int],
    rate: float,
    socket_path: Path,
    with_jpeg: bool = False,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
) -> int:
    """``cloudvslam camera``: wait for a robot on ``socket_path``, play, clean up.

    Returns:
        Frames released.
    """
    player = CameraPlayer(dataset, indices, rate, socket_path, with_jpeg)
    try:
        return player.play(connect_timeout_s)
    finally:
        player.close()
