"""The byte encoding of what the master and the workers exchange over ROS topics.

Pure Python and numpy, no rospy. Query features, task assignments and task results travel as
the ``data`` of ``std_msgs/UInt8MultiArray`` messages (``layout`` left empty); heartbeats as
JSON in ``std_msgs/String``. Every binary record starts with a 4-byte magic and a version
byte; all numbers are little-endian; arrays are C-order without padding. Never pickle: a
worker on another machine (or another Python) must be able to read it. ``docs/ros.md`` has the
same tables.

Features (``CVQF``, master to all workers, once per round)::

    magic 4s | version u8 | session u64 | round u64 | frame_index i64 | timestamp_ns i64
    width u32 | height u32 | fx f64 | fy f64 | cx f64 | cy f64 | n u32
    keypoints_uv f32[n, 2] | descriptors u8[n, 32]

Assignment (``CVQA``, master to all workers; each takes the entries with its id)::

    magic 4s | version u8 | session u64 | round u64 | entries u32
    entries x (worker u32 | part i32 | attempt u32 | count u32 | landmark_ids i64[count])

Result (``CVQR``, one worker to the master, one message per task)::

    magic 4s | version u8 | session u64 | round u64 | worker u32 | part i32 | attempt u32
    landmarks_searched u32 | matching_ms f64 | verification_ms f64 | pairs u64
    node_length u16 | node utf-8 | error_length u16 | error utf-8 (0xFFFF: no error)
    candidates u32 | candidates x (landmark_id i64 | inliers i32 | matches i32 | k u32
        | has_pose u8 | query_indices i32[k] | landmark_indices i32[k]
        | cam_from_world f64[4, 4] if has_pose)
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import DTypeLike

from cloudvslam.errors import CloudVslamError
from cloudvslam.types import (
    DESCRIPTOR_BYTES,
    Camera,
    Candidate,
    Features,
    QueryFeatures,
    SearchTask,
    TaskResult,
)

VERSION = 2  # 2: results carry the descriptor pairs compared
FEATURES_MAGIC = b"CVQF"
ASSIGNMENT_MAGIC = b"CVQA"
RESULT_MAGIC = b"CVQR"
_NO_ERROR = 0xFFFF

_FEATURES_HEAD = struct.Struct("<4sBQQqqIIddddI")
_ASSIGNMENT_HEAD = struct.Struct("<4sBQQI")
_ENTRY_HEAD = struct.Struct("<IiII")
_RESULT_HEAD = struct.Struct("<4sBQQIiIIddQ")
_CANDIDATE_HEAD = struct.Struct("<qiiIB")
_LENGTH = struct.Struct("<H")
_COUNT = struct.Struct("<I")


class WireError(CloudVslamError):
    """A message on a search topic is truncated, of another kind or of another version."""


@dataclass(frozen=True)
class RoundId:
    """Which round of which master a message belongs to (``session`` is random per master)."""

    session: int
    round: int


@dataclass(frozen=True)
class Assignment:
    """One task of a round given to one worker; ``attempt`` counts re-sends (0 = first)."""

    worker: int
    task: SearchTask
    attempt: int = 0


@dataclass
class WorkerResult:
    """A decoded result message: the round, the worker, the attempt and the ``TaskResult``."""

    round_id: RoundId
    worker: int
    attempt: int
    result: TaskResult


@dataclass
class Heartbeat:
    """What a worker announces a few times a second on the workers topic (JSON).

    Attributes:
        worker: The worker's id (``--id``).
        node: Host name.
        pid: Process id.
        landmarks: Landmarks in the worker's map.
        fingerprint: ``map_fingerprint`` of that map; the master ignores workers whose
            fingerprint differs from its own database's.
        connected: The worker's features and assignment subscriptions have a publisher and
            its result publisher has a subscriber, so messages can flow both ways.
        kernel: Hamming kernel in use.
        tasks_done: Tasks answered since start.
        ros_name: The worker's ROS node name, so that the master can check its own
            connections to it.
    """

    worker: int
    node: str = ""
    pid: int = 0
    landmarks: int = 0
    fingerprint: str = ""
    connected: bool = False
    kernel: str = ""
    tasks_done: int = 0
    ros_name: str = ""
    extra: dict = field(default_factory=dict)

    def to_json(self) -> str:
        fields = {key: value for key, value in vars(self).items() if key != "extra"}
        return json.dumps({**fields, **self.extra}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Heartbeat:
        """Raises WireError if the text is not a heartbeat."""
        try:
            fields = json.loads(text)
        except (ValueError, TypeError, RecursionError) as error:
            raise WireError(f"not a worker heartbeat: {str(error)[:200]}") from None
        if not isinstance(fields, dict):
            raise WireError(f"not a worker heartbeat: a JSON {type(fields).__name__}")
        known = {name: fields.pop(name) for name in list(fields) if name in _HEARTBEAT_FIELDS}
        if "worker" not in known:
            raise WireError("not a worker heartbeat: no worker id")
        for name, value in known.items():
            kind = _HEARTBEAT_FIELDS[name]
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                raise WireError(
                    f"not a worker heartbeat: {name} {str(value)[:40]!r} is not {kind.__name__}"
                )
        return cls(**known, extra=fields)


_HEARTBEAT_FIELDS = {
    "worker": int,
    "node": str,
    "pid": int,
    "landmarks": int,
    "fingerprint": str,
    "connected": bool,
    "kernel": str,
    "tasks_done": int,
    "ros_name": str,
}


def encode_features(round_id: RoundId, query: QueryFeatures) -> bytes:
    """The features record of one round."""
    camera = query.camera
    keypoints = np.ascontiguousarray(query.features.keypoints_uv, dtype="<f4").reshape(-1, 2)
    descriptors = np.ascontiguousarray(query.features.descriptors, dtype=np.uint8)
    count = len(descriptors)
    if len(keypoints) != count or descriptors.shape[1:] != (DESCRIPTOR_BYTES,):
        raise WireError(
            f"features of frame {query.frame_index}: {len(keypoints)} keypoints for "
            f"{descriptors.shape} descriptors"
        )
    head = _FEATURES_HEAD.pack(
        FEATURES_MAGIC,
        VERSION,
        round_id.session,
        round_id.round,
        query.frame_index,
        query.timestamp_ns,
        camera.width,
        camera.height,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        count,
    )
    return head + keypoints.tobytes() + descriptors.tobytes()


def decode_features(data: bytes) -> tuple[RoundId, QueryFeatures]:
    """Raises WireError for a truncated or foreign record."""
    reader = _Reader(data, FEATURES_MAGIC, "features")
    (_, _, session, round_number, frame_index, stamp, width, height, fx, fy, cx, cy, count) = (
        reader.unpack(_FEATURES_HEAD)
    )
    keypoints = reader.array("<f4", count * 2).reshape(count, 2).astype(np.float32)
    descriptors = reader.array(np.uint8, count * DESCRIPTOR_BYTES).reshape(count, DESCRIPTOR_BYTES)
    reader.finish()
    if width == 0 or height == 0 or not (0 < fx < math.inf and 0 < fy < math.inf):
        raise WireError(
            f"features of frame {frame_index}: camera {width}x{height} fx {fx} fy {fy} is not "
            "a camera (positive size and focal lengths)"
        )
    if not (math.isfinite(cx) and math.isfinite(cy)) or not np.all(np.isfinite(keypoints)):
        raise WireError(f"features of frame {frame_index}: non-finite principal point or keypoints")
    query = QueryFeatures(
        frame_index,
        stamp,
        Camera(width, height, fx, fy, cx, cy),
        Features(keypoints, descriptors.copy()),
    )
    return RoundId(session, round_number), query


def encode_assignment(round_id: RoundId, assignments: list[Assignment]) -> bytes:
    parts = [
        _ASSIGNMENT_HEAD.pack(
            ASSIGNMENT_MAGIC, VERSION, round_id.session, round_id.round, len(assignments)
        )
    ]
    for entry in assignments:
        ids = np.asarray(entry.task.landmark_ids, dtype="<i8")
        parts.append(_ENTRY_HEAD.pack(entry.worker, entry.task.part, entry.attempt, len(ids)))
        parts.append(ids.tobytes())
    return b"".join(parts)


def decode_assignment(data: bytes) -> tuple[RoundId, list[Assignment]]:
    """Raises WireError for a truncated or foreign record."""
    reader = _Reader(data, ASSIGNMENT_MAGIC, "assignment")
    _, _, session, round_number, entries = reader.unpack(_ASSIGNMENT_HEAD)
    assignments = []
    for _ in range(entries):
        worker, part, attempt, count = reader.unpack(_ENTRY_HEAD)
        ids = tuple(int(value) for value in reader.array("<i8", count))
        assignments.append(Assignment(worker, SearchTask(part, ids), attempt))
    reader.finish()
    return RoundId(session, round_number), assignments


def encode_result(round_id: RoundId, worker: int, attempt: int, result: TaskResult) -> bytes:
    node = result.node.encode()[:0xFFFE]
    parts = [
        _RESULT_HEAD.pack(
            RESULT_MAGIC,
            VERSION,
            round_id.session,
            round_id.round,
            worker,
            result.part,
            attempt,
            result.landmarks_searched,
            result.matching_ms,
            result.verification_ms,
            result.pairs,
        ),
        _LENGTH.pack(len(node)),
        node,
    ]
    if result.error is None:
        parts.append(_LENGTH.pack(_NO_ERROR))
    else:
        error = result.error.encode()[:0xFFFE]
        parts += [_LENGTH.pack(len(error)), error]
    parts.append(_COUNT.pack(len(result.candidates)))
    for candidate in result.candidates:
        query_indices = np.asarray(candidate.query_indices, dtype="<i4")
        landmark_indices = np.asarray(candidate.landmark_indices, dtype="<i4")
        has_pose = candidate.cam_from_world is not None
        parts.append(
            _CANDIDATE_HEAD.pack(
                candidate.landmark_id,
                candidate.inliers,
                candidate.matches,
                len(query_indices),
                int(has_pose),
            )
        )
        parts += [query_indices.tobytes(), landmark_indices.tobytes()]
        if has_pose:
            parts.append(np.asarray(candidate.cam_from_world, dtype="<f8").reshape(16).tobytes())
    return b"".join(parts)


def decode_result(data: bytes, worker_label: str = "") -> WorkerResult:
    """Decode a result; the ``TaskResult`` gets ``worker_label`` (default ``ros-<id>``).

    Raises:
        WireError: For a truncated or foreign record.
    """
    reader = _Reader(data, RESULT_MAGIC, "result")
    (
        _,
        _,
        session,
        round_number,
        worker,
        part,
        attempt,
        searched,
        matching_ms,
        verification_ms,
        pairs,
    ) = reader.unpack(_RESULT_HEAD)
    node = reader.text()
    (error_length,) = reader.unpack(_LENGTH)
    error = (
        None if error_length == _NO_ERROR else reader.take(error_length).decode(errors="replace")
    )
    (count,) = reader.unpack(_COUNT)
    candidates = []
    for _ in range(count):
        landmark_id, inliers, matches, k, has_pose = reader.unpack(_CANDIDATE_HEAD)
        query_indices = reader.array("<i4", k).astype(np.int32)
        landmark_indices = reader.array("<i4", k).astype(np.int32)
        pose = reader.array("<f8", 16).reshape(4, 4).astype(np.float64) if has_pose else None
        if has_pose > 1 or (k > 0 and (query_indices.min() < 0 or landmark_indices.min() < 0)):
            raise WireError(
                f"result candidate {landmark_id}: has_pose {has_pose} or negative indices"
            )
        if pose is not None and not np.all(np.isfinite(pose)):
            raise WireError(f"result candidate {landmark_id}: the pose is not finite")
        candidates.append(
            Candidate(landmark_id, inliers, matches, query_indices, landmark_indices, pose)
        )
    reader.finish()
    result = TaskResult(
        part=part,
        candidates=candidates,
        worker=worker_label or f"ros-{worker}",
        node=node,
        matching_ms=matching_ms,
        verification_ms=verification_ms,
        landmarks_searched=searched,
        error=error,
        pairs=pairs,
    )
    return WorkerResult(RoundId(session, round_number), worker, attempt, result)


def map_fingerprint(ids: np.ndarray, world_from_cam: np.ndarray, descriptors: np.ndarray) -> str:
    """A short hash of a landmark map, so that the master can tell a worker holds the same one."""
    import hashlib

    digest = hashlib.blake2b(digest_size=8)
    for array in (ids, world_from_cam, descriptors):
        digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()


class _Reader:
    """Reads a record front to back; every shortfall becomes a WireError naming the record."""

    def __init__(self, data: bytes, magic: bytes, kind: str) -> None:
        try:
            self._view = memoryview(bytes(data) if not isinstance(data, bytes) else data)
        except (TypeError, ValueError) as error:
            raise WireError(f"a {kind} record must be bytes ({error})") from None
        self._position = 0
        self._kind = kind
        if bytes(self._view[:4]) != magic:
            raise WireError(
                f"not a {kind} record (magic {bytes(self._view[:4])!r}, want {magic!r})"
            )
        if len(self._view) > 4 and self._view[4] != VERSION:
            raise WireError(f"{kind} record of version {self._view[4]}, this reads {VERSION}")

    def take(self, size: int) -> bytes:
        end = self._position + size
        if size < 0 or end > len(self._view):
            raise WireError(
                f"{self._kind} record truncated: needs {end} bytes, has {len(self._view)}"
            )
        chunk = self._view[self._position : end]
        self._position = end
        return bytes(chunk)

    def unpack(self, layout: struct.Struct) -> tuple:
        return layout.unpack(self.take(layout.size))

    def array(self, dtype: DTypeLike, count: int) -> np.ndarray:
        element = np.dtype(dtype)
        return np.frombuffer(self.take(count * element.itemsize), dtype=element)

    def text(self) -> str:
        (length,) = self.unpack(_LENGTH)
        return self.take(length).decode(errors="replace")

    def finish(self) -> None:
        if self._position != len(self._view):
            raise WireError(
                f"{self._kind} record has {len(self._view) - self._position} trailing bytes"
            )
