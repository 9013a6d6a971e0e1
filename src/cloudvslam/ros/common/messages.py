"""Message fields both ROS versions share, filled and read by name (no rospy, no rclpy).

``geometry_msgs/PoseStamped``, ``TransformStamped`` and ``sensor_msgs/CameraInfo`` have the
same fields in ROS 1 and ROS 2, except the header's stamp (``secs``/``nsecs`` vs ``sec``/
``nanosec``), ROS 2's missing ``seq``, and CameraInfo's matrices (``K`` vs ``k``); the node
layers handle those and call these functions with plain values.

The player's frame ids: ``cloudvslam ros play`` / ``ros2 play`` put the dataset's frame index
and recorded stamp into the colour image's ``header.frame_id`` after a ``#``
(``openni_rgb_optical_frame#frame=512,stamp=1305031102175304000,sent=12``), so that a
localizer's results folder can name the dataset's frames and stamps even when the messages are
stamped with the publish time (``--stamp now``); ``sent`` counts the colour images the player
published before this one, so that a localizer counts the images lost before it (a gap) in
ROS 1 and ROS 2 alike. ``split_frame_id`` reads it back; other publishers' frame ids pass
through unchanged.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cloudvslam.datasets.camera_info import camera_from_info
from cloudvslam.errors import FrameError
from cloudvslam.geometry import pose_from_rt, quat_xyzw_from_rotation, rotation_from_quat_xyzw
from cloudvslam.types import Camera

_FRAME_INFO = re.compile(
    r"^(?P<frame>[^#]*)#frame=(?P<index>-?\d{1,18}),stamp=(?P<stamp>-?\d{1,20})"
    r"(?:,sent=(?P<sent>\d{1,18}))?$"
)


class PointFields(Protocol):
    """A ``geometry_msgs/Point`` or ``Vector3``."""

    x: float
    y: float
    z: float


class QuaternionFields(PointFields, Protocol):
    """A ``geometry_msgs/Quaternion``."""

    w: float


class PoseFields(Protocol):
    """A ``geometry_msgs/Pose``."""

    @property
    def position(self) -> PointFields: ...

    @property
    def orientation(self) -> QuaternionFields: ...


class PoseWithCovarianceFields(Protocol):
    """A ``geometry_msgs/PoseWithCovariance``."""

    @property
    def pose(self) -> PoseFields: ...

    covariance: list[float]


class TransformFields(Protocol):
    """A ``geometry_msgs/Transform``."""

    @property
    def translation(self) -> PointFields: ...

    @property
    def rotation(self) -> QuaternionFields: ...


@dataclass(frozen=True)
class FrameTag:
    """What a colour image's ``frame_id`` says: the TF frame, and the player's frame info."""

    frame: str
    dataset_index: int | None = None
    dataset_stamp_ns: int | None = None
    sent: int | None = None  # colour images the player published before this one


def tagged_frame_id(frame: str, dataset_index: int, dataset_stamp_ns: int, sent: int) -> str:
    """The frame id the player gives a colour image (see the module's docstring)."""
    return f"{frame}#frame={int(dataset_index)},stamp={int(dataset_stamp_ns)},sent={int(sent)}"


def split_frame_id(frame_id: str) -> FrameTag:
    """The TF frame and, when the player put them there, the dataset index and stamp."""
    match = _FRAME_INFO.match(frame_id or "")
    if match is None:
        return FrameTag(frame_id or "")
    sent = None if match["sent"] is None else int(match["sent"])
    return FrameTag(match["frame"], int(match["index"]), int(match["stamp"]), sent)


def fill_pose(pose: PoseFields, world_from_cam: np.ndarray) -> object:
    """Fill a ``geometry_msgs/Pose`` (position, orientation x y z w) from a (4, 4) pose."""
    x, y, z = (float(value) for value in world_from_cam[:3, 3])
    pose.position.x, pose.position.y, pose.position.z = x, y, z
    qx, qy, qz, qw = (float(value) for value in quat_xyzw_from_rotation(world_from_cam[:3, :3]))
    orientation = pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = qx, qy, qz, qw
    return pose


def fill_pose_with_covariance(
    pose: PoseWithCovarianceFields, world_from_cam: np.ndarray, world_covariance: np.ndarray
) -> object:
    """Fill a ``geometry_msgs/PoseWithCovariance`` from a (4, 4) pose and its (6, 6)
    covariance (x, y, z, rotation about the fixed X, Y, Z axes; 36 floats row-major)."""
    covariance = np.asarray(world_covariance, dtype=np.float64)
    if covariance.shape != (6, 6):
        raise ValueError(f"a pose covariance is (6, 6), got {covariance.shape}")
    fill_pose(pose.pose, world_from_cam)
    pose.covariance = [float(value) for value in covariance.reshape(-1)]
    return pose


def position_of(pose: PoseFields) -> np.ndarray:
    """The (3,) position of a ``geometry_msgs/Pose``."""
    position = pose.position
    return np.array([position.x, position.y, position.z], dtype=np.float64)


def pose_of(pose: PoseFields) -> np.ndarray:
    """The (4, 4) pose of a ``geometry_msgs/Pose``."""
    orientation = pose.orientation
    return pose_from_rt(
        rotation_from_quat_xyzw(
            np.array([orientation.x, orientation.y, orientation.z, orientation.w])
        ),
        position_of(pose),
    )


def fill_transform(transform: TransformFields, parent_from_child: np.ndarray) -> object:
    """Fill a ``geometry_msgs/Transform`` (translation, rotation) from a (4, 4) pose."""
    transform.translation.x, transform.translation.y, transform.translation.z = (
        float(value) for value in parent_from_child[:3, 3]
    )
    quat = quat_xyzw_from_rotation(parent_from_child[:3, :3])
    rotation = transform.rotation
    rotation.x, rotation.y, rotation.z, rotation.w = (float(value) for value in quat)
    return transform


def transform_of(transform: TransformFields) -> np.ndarray:
    """The (4, 4) ``parent_from_child`` of a ``geometry_msgs/Transform``; a quaternion is
    normalised, a zero one raises FrameError."""
    rotation, translation = transform.rotation, transform.translation
    quat = np.array([rotation.x, rotation.y, rotation.z, rotation.w], dtype=np.float64)
    norm = float(np.linalg.norm(quat))
    if not (np.isfinite(norm) and norm > 1e-9):
        raise FrameError(f"not a rotation: quaternion {quat.tolist()}")
    return pose_from_rt(
        rotation_from_quat_xyzw(quat / norm),
        np.array([translation.x, translation.y, translation.z], dtype=np.float64),
    )


def camera_info_matrices(camera: Camera) -> dict[str, list[float]]:
    """K (3x3), R (3x3), P (3x4) row-major and D (plumb_bob, 5) of a pinhole camera."""
    fx, fy, cx, cy = camera.fx, camera.fy, camera.cx, camera.cy
    distortion = [float(getattr(camera, name, 0.0)) for name in ("k1", "k2", "p1", "p2", "k3")]
    return {
        "K": [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0],
        "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        "P": [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0],
        "D": distortion,
    }


__all__ = [
    "FrameTag",
    "camera_from_info",
    "camera_info_matrices",
    "fill_pose",
    "fill_pose_with_covariance",
    "fill_transform",
    "pose_of",
    "split_frame_id",
    "tagged_frame_id",
    "transform_of",
]
