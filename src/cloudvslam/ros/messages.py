"""cloudvslam records to and from ROS 1 messages (poses, TF, camera info, images).

Message definitions as in ROS 1 common_msgs: ``geometry_msgs/PoseStamped`` (header, pose with
position and orientation quaternion x y z w), ``tf2_msgs/TFMessage``
(geometry_msgs/TransformStamped[]), ``sensor_msgs/CameraInfo`` (K is the row-major 3x3
intrinsic matrix, P the 3x4 projection, D distortion with ``distortion_model``). The fields
both ROS versions share are filled by ``cloudvslam.ros.common.messages``.
"""

from __future__ import annotations

import numpy as np

from cloudvslam.images import fill_compressed_message, fill_image_message
from cloudvslam.ros.common.messages import (
    camera_info_matrices,
    fill_pose,
    fill_pose_with_covariance,
    fill_transform,
)
from cloudvslam.ros.common.messages import pose_of as _pose_of
from cloudvslam.ros.ros1 import (
    CameraInfo,
    CompressedImage,
    Image,
    PoseStamped,
    PoseWithCovarianceStamped,
    TFMessage,
    TransformStamped,
    genpy,
)
from cloudvslam.types import Camera


def ros_time(timestamp_ns: int) -> genpy.Time:
    """Integer nanoseconds to a ROS time (which cannot be negative)."""
    timestamp_ns = max(0, int(timestamp_ns))
    return genpy.Time(timestamp_ns // 1_000_000_000, timestamp_ns % 1_000_000_000)


def nanoseconds(stamp: genpy.Time) -> int:
    return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)


def pose_stamped(world_from_cam: np.ndarray, timestamp_ns: int, frame_id: str) -> PoseStamped:
    """A ``world_from_cam`` (4, 4) pose as a PoseStamped in ``frame_id``."""
    message = PoseStamped()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    fill_pose(message.pose, world_from_cam)
    return message


def pose_of(message: PoseStamped) -> np.ndarray:
    """The (4, 4) pose of a PoseStamped."""
    return _pose_of(message.pose)


def pose_with_covariance(
    world_from_cam: np.ndarray, world_covariance: np.ndarray, timestamp_ns: int, frame_id: str
) -> PoseWithCovarianceStamped:
    """A pose and its (6, 6) covariance (``pose.EstimatedPose``'s convention, ROS's) as a
    PoseWithCovarianceStamped in ``frame_id``."""
    message = PoseWithCovarianceStamped()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    fill_pose_with_covariance(message.pose, world_from_cam, world_covariance)
    return message


def transform_message(
    parent_from_child: np.ndarray, timestamp_ns: int, parent: str, child: str
) -> TFMessage:
    """One TF edge ``parent -> child`` as the TFMessage published on ``/tf``."""
    transform = TransformStamped()
    transform.header.stamp = ros_time(timestamp_ns)
    transform.header.frame_id = parent
    transform.child_frame_id = child
    fill_transform(transform.transform, parent_from_child)
    return TFMessage(transforms=[transform])


def camera_info_message(camera: Camera, timestamp_ns: int, frame_id: str) -> CameraInfo:
    """A pinhole CameraInfo (plumb_bob distortion of the camera, if it has any)."""
    message = CameraInfo()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    message.width, message.height = camera.width, camera.height
    message.distortion_model = "plumb_bob"
    matrices = camera_info_matrices(camera)
    message.K, message.R, message.P, message.D = (matrices[name] for name in ("K", "R", "P", "D"))
    return message


def image_message(
    image: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str, row_padding: int = 0
) -> Image:
    """An Image message; ``image`` is already in ``encoding``'s channel order."""
    message = Image()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    return fill_image_message(message, image, encoding, row_padding)


def compressed_message(
    image: np.ndarray, kind: str, timestamp_ns: int, frame_id: str, quality: int = 90
) -> CompressedImage:
    message = CompressedImage()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    return fill_compressed_message(message, image, kind, quality)
