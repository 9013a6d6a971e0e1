"""cloudvslam records to and from ROS 2 messages (poses, TF, camera info, images).

The same message definitions as ROS 1 except the header (``stamp.sec``/``nanosec``, no
``seq``) and CameraInfo's lower-case ``k``, ``d``, ``r``, ``p``. rclpy checks every element of
a ``uint8[]`` field it is given as ``bytes``; an ``array.array('B')`` is taken as it is, so the
image data goes in as one.
"""

from __future__ import annotations

import array
import struct
from types import SimpleNamespace

import numpy as np

from cloudvslam.images import fill_compressed_message, fill_image_message
from cloudvslam.ros.common.messages import (
    camera_info_matrices,
    fill_pose,
    fill_pose_with_covariance,
    fill_transform,
)
from cloudvslam.ros2.node import ros_time
from cloudvslam.ros2.rclpy_imports import (
    CameraInfo,
    CompressedImage,
    Image,
    PoseStamped,
    PoseWithCovarianceStamped,
    TFMessage,
    TransformStamped,
)
from cloudvslam.types import Camera


def pose_stamped(world_from_cam: np.ndarray, timestamp_ns: int, frame_id: str) -> PoseStamped:
    message = PoseStamped()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    fill_pose(message.pose, world_from_cam)
    return message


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
) -> object:
    """One TF edge as a TFMessage (``TFMessage`` must be importable)."""
    transform = TransformStamped()
    transform.header.stamp = ros_time(timestamp_ns)
    transform.header.frame_id = parent
    transform.child_frame_id = child
    fill_transform(transform.transform, parent_from_child)
    return TFMessage(transforms=[transform])


def camera_info_message(camera: Camera, timestamp_ns: int, frame_id: str) -> CameraInfo:
    message = CameraInfo()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    message.width, message.height = camera.width, camera.height
    message.distortion_model = "plumb_bob"
    matrices = camera_info_matrices(camera)
    message.k, message.r, message.p = matrices["K"], matrices["R"], matrices["P"]
    message.d = matrices["D"]
    return message


def image_message(
    image: np.ndarray, encoding: str, timestamp_ns: int, frame_id: str, row_padding: int = 0
) -> Image:
    """An Image message; ``image`` is already in ``encoding``'s channel order."""
    filled = fill_image_message(SimpleNamespace(), image, encoding, row_padding)
    message = Image()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    message.height, message.width = filled.height, filled.width
    message.encoding, message.is_bigendian, message.step = (
        filled.encoding,
        filled.is_bigendian,
        filled.step,
    )
    message.data = array.array("B", filled.data)
    return message


def compressed_message(
    image: np.ndarray, kind: str, timestamp_ns: int, frame_id: str, quality: int = 90
) -> CompressedImage:
    filled = fill_compressed_message(SimpleNamespace(), image, kind, quality)
    message = CompressedImage()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    message.format = filled.format
    message.data = array.array("B", filled.data)
    return message


# CDR encapsulation identifiers (the 2 bytes that start a serialized message; OMG DDS-XTypes
# 1.3, 7.6.3.1.2): plain CDR and plain CDR2, big and little endian. For these the message's
# first field, a Header's ``stamp`` (int32 sec, uint32 nanosec), follows the 4-byte
# encapsulation header.
_PLAIN_CDR = {b"\x00\x00": ">", b"\x00\x01": "<", b"\x00\x06": ">", b"\x00\x07": "<"}


def header_stamp_ns(serialized: bytes) -> int | None:
    """The ``header.stamp`` of a serialized message whose first field is a std_msgs/Header
    (Image, CompressedImage, CameraInfo, ...), read without deserializing the message; None
    for an encapsulation this does not read, or fewer than 12 bytes."""
    order = _PLAIN_CDR.get(bytes(serialized[:2]))
    if order is None or len(serialized) < 12:
        return None
    seconds, nanoseconds = struct.unpack_from(f"{order}iI", serialized, 4)
    return seconds * 1_000_000_000 + nanoseconds
