"""The TF tree of a bag: every edge's samples, chains between frames, poses at a stamp.

For a chain, every edge is taken at the sample nearest the stamp. Edges that change over time
must have a sample within the association window; static edges (from ``/tf_static``, or
constant in ``/tf``) can come from any time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cloudvslam.datasets.tum import MAX_POSE_VALUE, associate_nearest
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw


class XyzFields(Protocol):
    """A ``geometry_msgs/Vector3`` or ``Point`` as read from a bag."""

    @property
    def x(self) -> float: ...

    @property
    def y(self) -> float: ...

    @property
    def z(self) -> float: ...


class QuaternionFields(XyzFields, Protocol):
    """A ``geometry_msgs/Quaternion`` as read from a bag."""

    @property
    def w(self) -> float: ...


@dataclass
class Edge:
    """Samples of one TF edge ``parent_from_child``, sorted by stamp."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    static: bool


class TfTree:
    """TF edges as they are added, by (parent, child) frame names."""

    def __init__(self) -> None:
        self._samples: dict[tuple[str, str], list[tuple[int, np.ndarray]]] = {}
        self._static: set[tuple[str, str]] = set()

    def add(self, parent: str, child: str, stamp_ns: int, pose: np.ndarray, static: bool) -> None:
        key = (frame_name(parent), frame_name(child))
        self._samples.setdefault(key, []).append((stamp_ns, pose))
        if static:
            self._static.add(key)

    def chain(self, parent: str, child: str) -> list[Edge] | None:
        """The edges from ``parent`` down to ``child``, parent first, or None."""
        parent_of = {edge_child: edge_parent for edge_parent, edge_child in self._samples}
        keys: list[tuple[str, str]] = []
        frame = frame_name(child)
        while frame != frame_name(parent):
            if frame not in parent_of or len(keys) > len(parent_of):
                return None
            keys.append((parent_of[frame], frame))
            frame = parent_of[frame]
        chain = []
        for key in reversed(keys):
            entries = sorted(self._samples[key], key=lambda entry: entry[0])
            poses = np.array([pose for _, pose in entries])
            constant = bool(np.allclose(poses, poses[0], atol=1e-9))
            stamps = np.array([stamp for stamp, _ in entries], dtype=np.int64)
            chain.append(Edge(stamps, poses, key in self._static or constant))
        return chain


def chain_pose(chain: list[Edge], stamp_ns: int, max_difference_ns: int) -> np.ndarray | None:
    """``parent_from_child`` of a chain at ``stamp_ns``, or None where a moving edge has no
    sample within ``max_difference_ns``."""
    pose = np.eye(4)
    for edge in chain:
        if edge.static:
            position = int(np.argmin(np.abs(edge.stamps_ns - stamp_ns)))
        else:
            position = int(
                associate_nearest(np.array([stamp_ns]), edge.stamps_ns, max_difference_ns)[0]
            )
            if position < 0:
                return None
        pose = pose @ edge.poses[position]
    return pose


def frame_name(name: str) -> str:
    """TF frame names without the leading slash of older bags (``/world`` is ``world``)."""
    return name.lstrip("/")


def pose_of(translation: XyzFields, rotation: QuaternionFields, where: str) -> np.ndarray:
    """A pose from a message's translation and rotation quaternion.

    Raises:
        DatasetError: Naming the message, if a value is not finite or the quaternion is zero.
    """
    position = np.array([translation.x, translation.y, translation.z], dtype=np.float64)
    quaternion = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    if not np.all(np.abs(np.concatenate([position, quaternion])) <= MAX_POSE_VALUE):
        raise DatasetError(f"{where}: pose values are not finite (or beyond {MAX_POSE_VALUE:.0e})")
    try:
        return pose_from_rt(rotation_from_quat_xyzw(quaternion), position)
    except ValueError as error:
        raise DatasetError(f"{where}: {error}") from None
