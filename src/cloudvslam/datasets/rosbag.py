"""ROS 1 bags as a dataset, read with the pure-Python ``rosbags`` package (no ROS needed).

The TUM RGB-D benchmark publishes its sequences as bags too
(https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats): colour on
``/camera/rgb/image_color`` (rgb8), depth on ``/camera/depth/image`` (32FC1, metres), the
camera on ``/camera/rgb/camera_info`` and the motion-capture poses in ``/tf``. Those are the
defaults here; a ``geometry_msgs/PoseStamped`` ground-truth topic is read when present.

Opening a bag reads every header stamp once (colour, depth, camera info, ground truth) and
keeps where each message is; images are decoded only in ``load_frame``. Frames are the
colour messages in header-stamp order; depth and ground truth are associated to them by
nearest stamp within 20 ms, as the TUM reader does.
"""

from __future__ import annotations

import logging
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from cloudvslam.datasets.base import check_frame_size
from cloudvslam.datasets.intrinsics import MAX_SIDE, Intrinsics, intrinsics_problem
from cloudvslam.datasets.tum import (
    MAX_ASSOCIATION_NS,
    MAX_POSE_VALUE,
    PUBLISHED_INTRINSICS,
    associate_nearest,
    associate_one_to_one,
)
from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.types import Camera, Frame

logger = logging.getLogger(__name__)

COLOR_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth/image"
CAMERA_INFO_TOPIC = "/camera/rgb/camera_info"
POSE_TOPIC = "/ground_truth/pose"
TF_PARENT = "world"
TF_CHILD = "openni_rgb_optical_frame"

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
_TF_TOPICS = ("/tf", "/tf_static")
# Every message with a std_msgs/Header starts with it: seq u32, stamp sec u32, nsec u32.
_HEADER_STAMP = struct.Struct("<4xII")
_FREIBURG = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


@dataclass(frozen=True)
class _Stored:
    """Where one message is: its connection, its bag time and its rank among equal times."""

    connection: object
    bag_time_ns: int
    rank: int


@dataclass
class _Edge:
    """Samples of one TF edge ``parent_from_child``, sorted by stamp."""

    stamps_ns: np.ndarray
    poses: np.ndarray
    static: bool


class RosbagDataset:
    """A ROS 1 ``.bag`` file.

    Args:
        path: The bag.
        intrinsics: Overrides the camera; otherwise the first ``CameraInfo`` (its K), or the
            published Kinect calibration when the file is named after a TUM freiburg camera.
        color_topic: ``sensor_msgs/Image`` (rgb8, bgr8, mono8) or ``CompressedImage``.
        depth_topic: ``sensor_msgs/Image`` 32FC1 metres or 16UC1 millimetres; optional.
        camera_info_topic: ``sensor_msgs/CameraInfo``; optional.
        pose_topic: ``geometry_msgs/PoseStamped`` ground truth (``world_from_cam``); optional.
        tf_parent, tf_child: Without a pose topic, ground truth is the ``/tf`` chain from
            ``tf_parent`` to ``tf_child`` (TUM: ``world`` to ``openni_rgb_optical_frame``).

    Raises:
        DatasetError: If the bag cannot be read or has no colour topic.
    """

    format_name: ClassVar[str] = "rosbag"
    layout_hint: ClassVar[str] = (
        f"a ROS 1 .bag file ({COLOR_TOPIC}, {DEPTH_TOPIC}, {CAMERA_INFO_TOPIC}, /tf)"
    )

    def __init__(
        self,
        path: Path,
        intrinsics: Intrinsics | None = None,
        *,
        color_topic: str = COLOR_TOPIC,
        depth_topic: str = DEPTH_TOPIC,
        camera_info_topic: str = CAMERA_INFO_TOPIC,
        pose_topic: str = POSE_TOPIC,
        tf_parent: str = TF_PARENT,
        tf_child: str = TF_CHILD,
    ) -> None:
        from rosbags.rosbag1 import Reader, ReaderError

        self.path = Path(path)
        self._typestore = make_typestore()
        self._reader = Reader(self.path)
        try:
            self._reader.open()
        except (ReaderError, OSError, ValueError) as error:
            raise DatasetError(f"{self.path}: not a readable ROS 1 bag ({error})") from None
        try:
            self._index(color_topic, depth_topic, camera_info_topic, pose_topic)
            self._truth_from_tf(tf_parent, tf_child)
            self.camera = self._find_camera(intrinsics)
        except BaseException:
            self._reader.close()
            raise

    @classmethod
    def detect(cls, path: Path) -> bool:
        path = Path(path)
        return path.is_file() and path.suffix == ".bag"

    def __len__(self) -> int:
        return len(self._color_stamps)

    def timestamp_ns(self, index: int) -> int:
        return int(self._color_stamps[index])

    def ground_truth(self, index: int) -> np.ndarray | None:
        truth = self._truth_of[index]
        return None if truth is None else truth.copy()

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        from cloudvslam.ros.image import (
            bgr_or_grey_from_message,
            depth_from_message,
            image_from_compressed,
        )

        stamp = self.timestamp_ns(index)
        source = f"{self.path}: {self.color_topic} message at {stamp} ns"
        message = self._read(self._colors[index], self._color_type, source)
        if self._color_type == COMPRESSED_TYPE:
            color = image_from_compressed(message, source)
        else:
            color = bgr_or_grey_from_message(message, source)
        check_frame_size(color, self.camera, source)
        depth = None
        if with_depth and self._depth_of[index] >= 0:
            stored = self._depths[self._depth_of[index]]
            depth_source = f"{self.path}: {self.depth_topic} message at {stored.bag_time_ns} ns"
            depth = depth_from_message(self._read(stored, IMAGE_TYPE, depth_source), depth_source)
        return Frame(
            index=index,
            timestamp_ns=stamp,
            color_bgr=color,
            camera=self.camera,
            depth_m=depth,
            world_from_cam=self.ground_truth(index),
            source=source,
        )

    def close(self) -> None:
        self._reader.close()

    # Opening.

    def _index(
        self, color_topic: str, depth_topic: str, camera_info_topic: str, pose_topic: str
    ) -> None:
        topics = {}
        for connection in self._reader.connections:
            topics.setdefault(connection.topic, []).append(connection)
        if color_topic not in topics:
            found = ", ".join(f"{name} ({c[0].msgtype})" for name, c in sorted(topics.items()))
            raise DatasetError(
                f"{self.path}: no colour topic {color_topic}; the bag has: {found or 'no topics'}"
            )
        self.color_topic, self.depth_topic = color_topic, depth_topic
        self._color_type = topics[color_topic][0].msgtype
        if self._color_type not in (IMAGE_TYPE, COMPRESSED_TYPE):
            raise DatasetError(
                f"{self.path}: {color_topic} is {self._color_type}, expected an Image or "
                "CompressedImage"
            )
        self._camera_info_topic = camera_info_topic
        wanted = {color_topic: "color"}
        if depth_topic in topics:
            wanted[depth_topic] = "depth"
        if camera_info_topic in topics:
            wanted[camera_info_topic] = "info"
        self._pose_topic = pose_topic if pose_topic in topics else None
        if self._pose_topic:
            wanted[pose_topic] = "pose"
        self._tf_connections = [c for name in _TF_TOPICS for c in topics.get(name, [])]

        stamps: dict[str, list[int]] = {role: [] for role in wanted.values()}
        stored: dict[str, list[_Stored]] = {role: [] for role in wanted.values()}
        poses: list[np.ndarray] = []
        self._first_info = None
        seen: dict[tuple[int, int], int] = {}
        connections = [c for name in wanted for c in topics[name]]
        for connection, bag_time, raw in self._reader.messages(connections=connections):
            role = wanted[connection.topic]
            key = (connection.id, bag_time)
            seen[key] = seen.get(key, -1) + 1
            try:
                seconds, nanoseconds = _HEADER_STAMP.unpack_from(raw)
            except struct.error:
                raise DatasetError(
                    f"{self.path}: {connection.topic} message at {bag_time} ns is too short "
                    "for a header"
                ) from None
            stamps[role].append(seconds * 1_000_000_000 + nanoseconds)
            stored[role].append(_Stored(connection, bag_time, seen[key]))
            if role == "info" and self._first_info is None:
                self._first_info = self._deserialize(raw, CAMERA_INFO_TYPE, connection.topic)
            elif role == "pose":
                message = self._deserialize(raw, POSE_TYPE, connection.topic)
                where = f"{self.path}: {connection.topic} message at {bag_time} ns"
                poses.append(_pose_of(message.pose.position, message.pose.orientation, where))

        order = np.argsort(np.array(stamps["color"], dtype=np.int64), kind="stable")
        if len(order) == 0:
            raise DatasetError(f"{self.path}: {color_topic} has no messages")
        self._color_stamps = np.array(stamps["color"], dtype=np.int64)[order]
        self._colors = [stored["color"][i] for i in order]
        self._depths = stored.get("depth", [])
        depth_stamps = np.array(stamps.get("depth", []), dtype=np.int64)
        self._depth_of = associate_one_to_one(self._color_stamps, depth_stamps, MAX_ASSOCIATION_NS)
        self.has_depth = bool(np.any(self._depth_of >= 0))
        self._truth_of: list[np.ndarray | None] = [None] * len(self._colors)
        if poses:
            truth_of = associate_nearest(
                self._color_stamps, np.array(stamps["pose"], dtype=np.int64), MAX_ASSOCIATION_NS
            )
            self._truth_of = [poses[j] if j >= 0 else None for j in truth_of]

    def _truth_from_tf(self, parent: str, child: str) -> None:
        if self._pose_topic or not self._tf_connections:
            return
        edges: dict[tuple[str, str], list[tuple[int, np.ndarray]]] = {}
        static: set[tuple[str, str]] = set()
        for connection, _, raw in self._reader.messages(connections=self._tf_connections):
            message = self._deserialize(raw, TF_TYPE, connection.topic)
            for transform in message.transforms:
                key = (_frame(transform.header.frame_id), _frame(transform.child_frame_id))
                stamp = transform.header.stamp.sec * 1_000_000_000 + transform.header.stamp.nanosec
                where = (
                    f"{self.path}: {connection.topic} transform {key[0]} -> {key[1]} at {stamp} ns"
                )
                pose = _pose_of(
                    transform.transform.translation, transform.transform.rotation, where
                )
                edges.setdefault(key, []).append((stamp, pose))
                if connection.topic == "/tf_static":
                    static.add(key)
        parent_of = {edge_child: edge_parent for edge_parent, edge_child in edges}
        chain, frame = [], _frame(child)
        while frame != _frame(parent):
            if frame not in parent_of or len(chain) > len(parent_of):
                logger.warning(
                    "%s: no /tf chain from %s to %s; frames have no ground truth",
                    self.path,
                    parent,
                    child,
                )
                return
            chain.append((parent_of[frame], frame))
            frame = parent_of[frame]
        samples = []
        for key in reversed(chain):  # parent first: world_from_a @ a_from_b @ ...
            entries = sorted(edges[key], key=lambda entry: entry[0])
            poses = np.array([pose for _, pose in entries])
            constant = np.allclose(poses, poses[0], atol=1e-9)
            samples.append(
                _Edge(
                    np.array([stamp for stamp, _ in entries], dtype=np.int64),
                    poses,
                    key in static or constant,
                )
            )
        for index, stamp in enumerate(self._color_stamps):
            pose = np.eye(4)
            for edge in samples:
                if edge.static:
                    position = int(np.argmin(np.abs(edge.stamps_ns - stamp)))
                else:
                    position = int(
                        associate_nearest(np.array([stamp]), edge.stamps_ns, MAX_ASSOCIATION_NS)[0]
                    )
                    if position < 0:
                        pose = None
                        break
                pose = pose @ edge.poses[position]
            self._truth_of[index] = pose

    def _find_camera(self, intrinsics: Intrinsics | None) -> Camera:
        first = self._read(self._colors[0], self._color_type, f"{self.path}: first colour image")
        if self._color_type == COMPRESSED_TYPE:
            from cloudvslam.ros.image import image_from_compressed

            height, width = image_from_compressed(first, str(self.path)).shape[:2]
        else:
            height, width = int(first.height), int(first.width)
        if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
            raise DatasetError(f"{self.path}: first colour image is {width}x{height} pixels")
        if intrinsics is not None:
            return intrinsics.camera(width, height)
        info = self._first_info
        # An all-zero K is ROS's "uncalibrated"; any other K must be a usable camera.
        if info is not None and any(float(value) != 0.0 for value in info.K):
            fx, fy, cx, cy = (float(info.K[i]) for i in (0, 4, 2, 5))
            problem = intrinsics_problem(fx, fy, cx, cy)
            if problem:
                raise DatasetError(
                    f"{self.path}: {self._camera_info_topic} CameraInfo K gives fx, fy, cx, cy = "
                    f"{fx}, {fy}, {cx}, {cy}: {problem}; pass --intrinsics fx,fy,cx,cy"
                )
            return Camera(width, height, fx, fy, cx, cy)
        match = _FREIBURG.search(self.path.name.lower())
        if match:
            return PUBLISHED_INTRINSICS[f"freiburg{match.group(1)}"].camera(width, height)
        raise DatasetError(
            f"{self.path}: unknown camera (no CameraInfo on the camera info topic); pass "
            "--intrinsics fx,fy,cx,cy"
        )

    # Reading.

    def _read(self, stored: _Stored, msgtype: str, source: str) -> object:
        found = -1
        for _, _, raw in self._reader.messages(
            connections=[stored.connection], start=stored.bag_time_ns, stop=stored.bag_time_ns + 1
        ):
            found += 1
            if found == stored.rank:
                return self._deserialize(raw, msgtype, source, error=FrameError)
        raise FrameError(f"{source}: message no longer found in the bag")

    def _deserialize(
        self, raw: bytes, msgtype: str, source: str, error: type[Exception] = DatasetError
    ) -> object:
        try:
            return self._typestore.deserialize_ros1(raw, msgtype)
        except Exception as failure:  # rosbags raises several kinds for malformed data
            raise error(f"{self.path}: {source}: cannot decode {msgtype} ({failure})") from None


def make_typestore() -> object:
    """rosbags' ROS 1 Noetic message types, plus ``tf2_msgs/TFMessage`` (not built in)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    if TF_TYPE not in store.types:
        # tf2_msgs/msg/TFMessage.msg (ROS 1 geometry2): one field.
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_TYPE))
    return store


def _frame(name: str) -> str:
    """TF frame names without the leading slash of older bags (``/world`` is ``world``)."""
    return name.lstrip("/")


def _pose_of(translation: object, rotation: object, where: str) -> np.ndarray:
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
