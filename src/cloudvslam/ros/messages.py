"""cloudvslam records to and from ROS messages (poses, paths, TF, camera info, images).

Message definitions as in ROS 1 common_msgs: ``geometry_msgs/PoseStamped`` (header, pose with
position and orientation quaternion x y z w), ``nav_msgs/Path`` (header, PoseStamped[]),
``tf2_msgs/TFMessage`` (geometry_msgs/TransformStamped[]), ``sensor_msgs/CameraInfo`` (K is
the row-major 3x3 intrinsic matrix, P the 3x4 projection, D distortion with
``distortion_model``).
"""

from __future__ import annotations

import genpy
import numpy as np
from geometry_msgs.msg import PoseStamped, TransformStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from tf2_msgs.msg import TFMessage

from cloudvslam.geometry import pose_from_rt, quat_xyzw_from_rotation, rotation_from_quat_xyzw
from cloudvslam.ros.image import fill_compressed_message, fill_image_message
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
    x, y, z = (float(value) for value in world_from_cam[:3, 3])
    message.pose.position.x, message.pose.position.y, message.pose.position.z = x, y, z
    qx, qy, qz, qw = (float(value) for value in quat_xyzw_from_rotation(world_from_cam[:3, :3]))
    orientation = message.pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = qx, qy, qz, qw
    return message


def pose_of(message: PoseStamped) -> np.ndarray:
    """The (4, 4) pose of a PoseStamped."""
    position, orientation = message.pose.position, message.pose.orientation
    return pose_from_rt(
        rotation_from_quat_xyzw(
            np.array([orientation.x, orientation.y, orientation.z, orientation.w])
        ),
        np.array([position.x, position.y, position.z]),
    )


def transform_message(
    parent_from_child: np.ndarray, timestamp_ns: int, parent: str, child: str
) -> TFMessage:
    """One TF edge ``parent -> child`` as the TFMessage published on ``/tf``."""
    transform = TransformStamped()
    transform.header.stamp = ros_time(timestamp_ns)
    transform.header.frame_id = parent
    transform.child_frame_id = child
    t = transform.transform
    t.translation.x, t.translation.y, t.translation.z = (
        float(value) for value in parent_from_child[:3, 3]
    )
    quat = quat_xyzw_from_rotation(parent_from_child[:3, :3])
    t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w = (float(value) for value in quat)
    return TFMessage(transforms=[transform])


def camera_info_message(camera: Camera, timestamp_ns: int, frame_id: str) -> CameraInfo:
    """A pinhole CameraInfo without distortion."""
    message = CameraInfo()
    message.header.stamp = ros_time(timestamp_ns)
    message.header.frame_id = frame_id
    message.width, message.height = camera.width, camera.height
    message.distortion_model = "plumb_bob"
    message.D = [0.0] * 5
    message.K = [camera.fx, 0.0, camera.cx, 0.0, camera.fy, camera.cy, 0.0, 0.0, 1.0]
    message.R = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    message.P = [camera.fx, 0.0, camera.cx, 0.0, 0.0, camera.fy, camera.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return message


def camera_of(message: CameraInfo) -> Camera | None:
    """The camera of a CameraInfo's K, or None when K is unset (all zeros)."""
    k = [float(value) for value in message.K]
    if k[0] <= 0 or k[4] <= 0 or message.width <= 0 or message.height <= 0:
        return None
    return Camera(int(message.width), int(message.height), k[0], k[4], k[2], k[5])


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
