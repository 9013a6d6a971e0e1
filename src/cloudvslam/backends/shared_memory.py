"""The landmark map and the query features in shared memory, for worker processes on one machine.

The master writes the map's flat arrays once into one file in ``/dev/shm``; every worker maps it
read-only, so the map is held once per machine however many workers there are (and a worker
cannot corrupt it). Query features go through a ring of slots in a second file: per frame the
master copies the keypoints and descriptors into the next slot and sends the workers only the
slot's number and sequence; a worker copies them out and checks the sequence again, so a slot
reused while a very late worker was reading it is detected, never silently mixed. A third file
holds one heartbeat counter per worker slot, the only memory workers write: the master's
watchdog tells a stopped or wedged worker from a busy one by whether its counter still moves.

Files are named ``cloudvslam-<pid>-<random>-map|queries|heartbeats``; files of processes that
no longer run (a master that was killed) are removed when the next pool starts.
"""

from __future__ import annotations

import contextlib
import logging
import mmap
import os
import secrets
import struct
import tempfile
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError
from cloudvslam.types import DESCRIPTOR_BYTES, Camera, Features, QueryFeatures

logger = logging.getLogger(__name__)

_MAP_FIELDS = (
    "ids",
    "world_from_cam",
    "timestamps_ns",
    "camera_index",
    "offsets",
    "keypoints_uv",
    "descriptors",
    "points_world",
    "has_points",
    "descriptor_nodes",
    "node_centroids",
)
_ALIGNMENT = 64
_SLOT_HEAD = struct.Struct("<QI")  # sequence, number of features
_BEAT = struct.Struct("<Q")  # a worker's heartbeat counter


def shared_folder() -> Path:
    """``/dev/shm`` where it exists (memory, not disk), else the temporary folder."""
    folder = Path("/dev/shm")
    return folder if folder.is_dir() else Path(tempfile.gettempdir())


def sweep_stale_files(folder: Path | None = None) -> int:
    """Remove shared-memory files of cloudvslam processes that no longer run; return how many."""
    removed = 0
    for path in (folder or shared_folder()).glob("cloudvslam-*-*"):
        try:
            pid = int(path.name.split("-")[1])
        except (IndexError, ValueError):
            continue
        if _process_alive(pid):
            continue
        with contextlib.suppress(OSError):
            path.unlink()
            removed += 1
    if removed:
        logger.info("removed %d stale shared-memory files", removed)
    return removed


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _new_file(kind: str, size: int) -> tuple[Path, mmap.mmap]:
    path = shared_folder() / f"cloudvslam-{os.getpid()}-{secrets.token_hex(6)}-{kind}"
    descriptor = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
    try:
        os.ftruncate(descriptor, max(size, 1))
        return path, mmap.mmap(descriptor, max(size, 1))
    except OSError as error:
        with contextlib.suppress(OSError):
            path.unlink()
        raise BackendError(f"cannot create shared memory {path} ({error.strerror})") from None
    finally:
        os.close(descriptor)


def _map_read_only(path: str) -> mmap.mmap:
    try:
        descriptor = os.open(path, os.O_RDONLY)
    except OSError as error:
        raise BackendError(f"cannot open shared memory {path} ({error.strerror})") from None
    try:
        return mmap.mmap(descriptor, 0, access=mmap.ACCESS_READ)
    finally:
        os.close(descriptor)


@dataclass(frozen=True)
class SharedMapSpec:
    """What a worker needs to map the shared landmark map (small, sent at start)."""

    path: str
    arrays: tuple[tuple[str, str, tuple[int, ...], int], ...]  # name, dtype, shape, offset
    cameras: tuple[Camera, ...]


class SharedMap:
    """The master's copy of a landmark map in shared memory; ``close`` removes it.

    Args:
        landmark_map: The map to share.

    Raises:
        BackendError: If the shared-memory file cannot be created.
    """

    def __init__(self, landmark_map: LandmarkMap) -> None:
        arrays = [np.ascontiguousarray(getattr(landmark_map, name)) for name in _MAP_FIELDS]
        layout, offset = [], 0
        for name, array in zip(_MAP_FIELDS, arrays, strict=True):
            layout.append((name, array.dtype.str, tuple(array.shape), offset))
            offset += -(-array.nbytes // _ALIGNMENT) * _ALIGNMENT
        self.path, self._memory = _new_file("map", offset)
        for (_, _, _, start), array in zip(layout, arrays, strict=True):
            self._memory[start : start + array.nbytes] = array.tobytes()
        self.spec = SharedMapSpec(str(self.path), tuple(layout), tuple(landmark_map.cameras))
        self.nbytes = offset

    def close(self) -> None:
        with contextlib.suppress(ValueError, BufferError):
            self._memory.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


def attach_map(spec: SharedMapSpec) -> tuple[LandmarkMap, mmap.mmap]:
    """A ``LandmarkMap`` whose arrays are read-only views of the shared file.

    Returns:
        The map and the mapping (keep it alive as long as the map is used).

    Raises:
        BackendError: If the file is gone or shorter than the layout says.
    """
    memory = _map_read_only(spec.path)
    fields = {}
    for name, dtype, shape, offset in spec.arrays:
        count = int(np.prod(shape, dtype=np.int64))
        if offset + count * np.dtype(dtype).itemsize > len(memory):
            raise BackendError(f"shared map {spec.path} is shorter than its layout")
        fields[name] = np.frombuffer(memory, dtype=dtype, count=count, offset=offset).reshape(shape)
    return LandmarkMap(cameras=list(spec.cameras), **fields), memory


@dataclass(frozen=True)
class QueryRef:
    """Where a query's features are in the ring: slot, sequence, and the query's header."""

    slot: int
    sequence: int
    frame_index: int
    timestamp_ns: int
    camera: Camera


class QueryRing:
    """The master's ring of query slots.

    Args:
        slots: Frames that can be in flight at once.
        capacity: Features one slot holds; a larger query is sent inline instead.
    """

    def __init__(self, slots: int = 16, capacity: int = 8192) -> None:
        self.slots, self.capacity = slots, capacity
        self.slot_bytes = _SLOT_HEAD.size + capacity * (8 + DESCRIPTOR_BYTES)
        self.path, self._memory = _new_file("queries", slots * self.slot_bytes)
        self._sequence = 0
        self._last: tuple[weakref.ref, QueryRef] | None = None  # the features last put

    def put(self, query: QueryFeatures) -> QueryRef | None:
        """Copy a query into the next slot (once per features object); None if it is too big."""
        features = query.features
        if self._last is not None and self._last[0]() is features:
            return self._last[1]
        count = len(features)
        if count > self.capacity:
            return None
        self._sequence += 1
        slot = self._sequence % self.slots
        start = slot * self.slot_bytes
        head = start + _SLOT_HEAD.size
        keypoints = np.ascontiguousarray(features.keypoints_uv, dtype=np.float32)
        descriptors = np.ascontiguousarray(features.descriptors, dtype=np.uint8)
        self._memory[head : head + keypoints.nbytes] = keypoints.tobytes()
        body = head + count * 8
        self._memory[body : body + descriptors.nbytes] = descriptors.tobytes()
        _SLOT_HEAD.pack_into(self._memory, start, self._sequence, count)
        ref = QueryRef(slot, self._sequence, query.frame_index, query.timestamp_ns, query.camera)
        self._last = (weakref.ref(features), ref)
        return ref

    def close(self) -> None:
        with contextlib.suppress(ValueError, BufferError):
            self._memory.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


class QueryReader:
    """A worker's read-only view of the master's ring."""

    def __init__(self, path: str, slots: int, slot_bytes: int) -> None:
        self._memory = _map_read_only(path)
        self.slots, self.slot_bytes = slots, slot_bytes

    def get(self, ref: QueryRef) -> QueryFeatures | None:
        """A private copy of the query, or None when its slot was reused meanwhile."""
        start = ref.slot * self.slot_bytes
        sequence, count = _SLOT_HEAD.unpack_from(self._memory, start)
        if sequence != ref.sequence:
            return None
        head = start + _SLOT_HEAD.size
        keypoints = np.frombuffer(self._memory, np.float32, count * 2, head).reshape(count, 2)
        descriptors = np.frombuffer(
            self._memory, np.uint8, count * DESCRIPTOR_BYTES, head + count * 8
        ).reshape(count, DESCRIPTOR_BYTES)
        features = Features(keypoints.copy(), descriptors.copy())
        if _SLOT_HEAD.unpack_from(self._memory, start)[0] != ref.sequence:
            return None  # overwritten while copying
        return QueryFeatures(ref.frame_index, ref.timestamp_ns, ref.camera, features)


class HeartbeatBoard:
    """The master's heartbeat counters, one per worker slot; ``close`` removes the file.

    Args:
        slots: Worker slots (a replacement worker takes over its predecessor's slot).
    """

    def __init__(self, slots: int) -> None:
        self.slots = slots
        self.path, self._memory = _new_file("heartbeats", slots * _BEAT.size)

    def count(self, slot: int) -> int:
        """The slot's counter now (it only has to change while its worker lives)."""
        return int(_BEAT.unpack_from(self._memory, slot * _BEAT.size)[0])

    def close(self) -> None:
        with contextlib.suppress(ValueError, BufferError):
            self._memory.close()
        with contextlib.suppress(OSError):
            self.path.unlink()


class HeartbeatWriter:
    """A worker's own counter on the master's board."""

    def __init__(self, path: str, slot: int) -> None:
        try:
            descriptor = os.open(path, os.O_RDWR)
        except OSError as error:
            raise BackendError(f"cannot open heartbeats {path} ({error.strerror})") from None
        try:
            self._memory = mmap.mmap(descriptor, 0)
        finally:
            os.close(descriptor)
        if (slot + 1) * _BEAT.size > len(self._memory):
            raise BackendError(f"heartbeats {path} have no slot {slot}")
        self._offset = slot * _BEAT.size
        # Go on from the predecessor's count, so that the master sees the counter move.
        self._count = int(_BEAT.unpack_from(self._memory, self._offset)[0])

    def beat(self) -> None:
        self._count = (self._count + 1) % (1 << 64)
        _BEAT.pack_into(self._memory, self._offset, self._count)
