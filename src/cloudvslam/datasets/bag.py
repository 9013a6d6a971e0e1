"""ROS bags (ROS 1 ``.bag`` and ROS 2 rosbag2 folders) as datasets, read with the pure-Python
``rosbags`` package (no ROS needed). What both formats share is here; ``rosbag`` and
``rosbag2`` only open the reader and decode the serialization (ROS 1's, or CDR).

The defaults are the TUM RGB-D bags' topics
(https://cvg.cit.tum.de/data/datasets/rgbd-dataset/file_formats): colour on
``/camera/rgb/image_color`` (rgb8), depth on ``/camera/depth/image`` (32FC1 metres), the
camera on ``/camera/rgb/camera_info`` and the motion-capture poses in ``/tf``; a
``geometry_msgs/PoseStamped`` ground-truth topic is read when present (``pose_source``
``auto``), or always (``topic``), or never (``tf``).

Opening a bag reads every header stamp once and keeps where each message is; images are
decoded only in ``load_frame``. Frames are the colour messages in header-stamp order; depth and
ground truth are associated to them by nearest stamp within 20 ms, as the TUM reader does.

The camera rig: depth registered to colour (one camera, ``CameraRig.registered``) unless the
bag has a depth CameraInfo (``depth_camera_info_topic``) whose frame differs from the colour
one and a TF between the two frames; then the rig has both cameras and ``color_from_depth``,
and ``load_frame`` registers the depth into the colour image.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, cast

import numpy as np

from cloudvslam.datasets.base import check_frame_size
from cloudvslam.datasets.camera_info import camera_from_info
from cloudvslam.datasets.intrinsics import MAX_SIDE, Intrinsics
from cloudvslam.datasets.tf_tree import (
    QuaternionFields,
    TfTree,
    XyzFields,
    chain_pose,
    frame_name,
    pose_of,
)
from cloudvslam.datasets.tum import (
    MAX_ASSOCIATION_NS,
    PUBLISHED_INTRINSICS,
    associate_nearest,
    associate_one_to_one,
)
from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.types import Camera, CameraRig, Frame

if TYPE_CHECKING:
    from rosbags.interfaces import Connection

logger = logging.getLogger(__name__)

COLOR_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth/image"
CAMERA_INFO_TOPIC = "/camera/rgb/camera_info"
DEPTH_CAMERA_INFO_TOPIC = "/camera/depth/camera_info"
POSE_TOPIC = "/ground_truth/pose"
TF_PARENT = "world"
TF_CHILD = "openni_rgb_optical_frame"
POSE_SOURCES = ("auto", "topic", "tf")

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_TYPE = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO_TYPE = "sensor_msgs/msg/CameraInfo"
POSE_TYPE = "geometry_msgs/msg/PoseStamped"
TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
_FREIBURG = re.compile(r"(?:freiburg|fr)([123])(?![0-9])")


class BagReader(Protocol):
    """What the readers of ``rosbags.rosbag1`` and ``rosbags.rosbag2`` share and this uses."""

    @property
    def connections(self) -> list[Connection]: ...

    def messages(
        self,
        connections: Collection[Connection] = (),
        start: int | None = None,
        stop: int | None = None,
    ) -> Iterator[tuple[Connection, int, bytes]]: ...

    def close(self) -> None: ...


# The fields read of the messages ``rosbags`` decodes (of types it names at runtime, so it
# returns them as ``object``): the same in its ROS 1 and ROS 2 types.


class _Stamp(Protocol):
    sec: int
    nanosec: int


class _Header(Protocol):
    stamp: _Stamp
    frame_id: str


class _Pose(Protocol):
    position: XyzFields
    orientation: QuaternionFields


class _PoseStamped(Protocol):
    header: _Header
    pose: _Pose


class _Transform(Protocol):
    translation: XyzFields
    rotation: QuaternionFields


class _TransformStamped(Protocol):
    header: _Header
    child_frame_id: str
    transform: _Transform


class _TfMessage(Protocol):
    transforms: list[_TransformStamped]


class _ImageSize(Protocol):
    height: int
    width: int


class _CameraInfo(Protocol):
    """``sensor_msgs/CameraInfo`` without K and D (``K``/``D`` in ROS 1, ``k``/``d`` in ROS 2)."""

    header: _Header
    height: int
    width: int
    distortion_model: str


@dataclass(frozen=True)
class _Stored:
    """Where one message is: its connection, its bag time and its rank among equal times."""

    connection: Connection
    bag_time_ns: int
    rank: int


class BagDataset:
    """The reader of both bag formats; subclasses open the bag and decode messages.

    Args:
        path: The bag.
        intrinsics: Overrides the colour camera; otherwise the first colour ``CameraInfo``
            (its K and plumb_bob D), or the published Kinect calibration when the file is named
            after a TUM freiburg camera.
        rig: Overrides the rig found in the bag (``intrinsics`` still replaces its colour
            camera).
        color_topic: ``sensor_msgs/Image`` (rgb8, bgr8, mono8) or ``CompressedImage``.
        depth_topic: ``sensor_msgs/Image`` 32FC1 metres or 16UC1 millimetres; optional.
        camera_info_topic: The colour ``sensor_msgs/CameraInfo``; optional.
        depth_camera_info_topic: The depth camera's CameraInfo, for unregistered depth.
        pose_topic: ``geometry_msgs/PoseStamped`` ground truth (``world_from_cam``).
        pose_source: ``auto`` (the pose topic if the bag has it, else the TF chain),
            ``topic`` or ``tf``.
        tf_parent, tf_child: The TF chain from ``tf_parent`` to ``tf_child`` (TUM: ``world``
            to ``openni_rgb_optical_frame``) is the ground truth without a pose topic.

    Raises:
        DatasetError: If the bag cannot be read, has no colour topic, or a pose source that
            is not there.
    """

    format_name: ClassVar[str] = ""
    layout_hint: ClassVar[str] = ""
    format_title: ClassVar[str] = "bag"

    def __init__(
        self,
        path: Path,
        intrinsics: Intrinsics | None = None,
        *,
        rig: CameraRig | None = None,
        color_topic: str = COLOR_TOPIC,
        depth_topic: str = DEPTH_TOPIC,
        camera_info_topic: str = CAMERA_INFO_TOPIC,
        depth_camera_info_topic: str = DEPTH_CAMERA_INFO_TOPIC,
        pose_topic: str = POSE_TOPIC,
        pose_source: str = "auto",
        tf_parent: str = TF_PARENT,
        tf_child: str = TF_CHILD,
    ) -> None:
        if pose_source not in POSE_SOURCES:
            raise DatasetError(f"pose source {pose_source!r} is not one of {POSE_SOURCES}")
        self.path = Path(path)
        self.tf_parent, self.tf_child = tf_parent, tf_child
        self._options: dict[str, Any] = {
            "intrinsics": intrinsics,
            "rig": rig,
            "color_topic": color_topic,
            "depth_topic": depth_topic,
            "camera_info_topic": camera_info_topic,
            "depth_camera_info_topic": depth_camera_info_topic,
            "pose_topic": pose_topic,
            "tf_parent": tf_parent,
            "tf_child": tf_child,
        }
        self._reader = self._open()
        try:
            self._index(
                color_topic,
                depth_topic,
                camera_info_topic,
                depth_camera_info_topic,
                pose_topic,
                pose_source,
            )
            self._edges = self._read_tf()
            if self._pose_topic is None:
                self._truth_from_tf(tf_parent, tf_child, required=pose_source == "tf")
            self.rig = self._find_rig(intrinsics, rig)
            self.camera = self.rig.color
        except BaseException:
            self._reader.close()
            raise

    # What a format provides.

    @classmethod
    def detect(cls, path: Path) -> bool:
        """Whether ``path`` looks like this format; each format says."""
        raise NotImplementedError

    def _open(self) -> BagReader:
        """The opened ``rosbags`` reader (``connections``, ``messages``, ``close``)."""
        raise NotImplementedError

    def _header_stamp(self, raw: bytes) -> int:
        """The header stamp of a serialized message that starts with a std_msgs/Header."""
        raise NotImplementedError

    def _decode(self, raw: bytes, msgtype: str) -> object:
        raise NotImplementedError

    # The dataset protocol.

    def __len__(self) -> int:
        return len(self._color_stamps)

    def timestamp_ns(self, index: int) -> int:
        return int(self._color_stamps[index])

    def ground_truth(self, index: int) -> np.ndarray | None:
        truth = self._truth_of[index]
        return None if truth is None else truth.copy()

    def load_frame(self, index: int, *, with_depth: bool = True) -> Frame:
        from cloudvslam.images import (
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
            depth = self._register(depth, depth_source)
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

    def with_pose_source(self, pose_source: str) -> BagDataset:
        """The same bag, opened again with the same options but ground truth from
        ``pose_source`` (``tf``: the /tf chain only, even where the bag has a pose topic).

        Raises:
            DatasetError: As the constructor, e.g. ``tf`` when the bag has no such chain.
        """
        return type(self)(self.path, pose_source=pose_source, **self._options)

    # Opening.

    def _index(
        self,
        color_topic: str,
        depth_topic: str,
        camera_info_topic: str,
        depth_camera_info_topic: str,
        pose_topic: str,
        pose_source: str,
    ) -> None:
        topics: dict[str, list[Connection]] = {}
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
        self._depth_camera_info_topic = depth_camera_info_topic
        wanted = {color_topic: "color"}
        for topic, role in (
            (depth_topic, "depth"),
            (camera_info_topic, "info"),
            (depth_camera_info_topic, "depth_info"),
        ):
            if topic in topics:
                wanted[topic] = role
        self._pose_topic = pose_topic if pose_topic in topics and pose_source != "tf" else None
        if pose_source == "topic" and self._pose_topic is None:
            raise DatasetError(f"{self.path}: no pose topic {pose_topic} (pose source topic)")
        if self._pose_topic:
            wanted[pose_topic] = "pose"
        self._tf_connections = [c for name in TF_TOPICS for c in topics.get(name, [])]

        stamps: dict[str, list[int]] = {role: [] for role in wanted.values()}
        stored: dict[str, list[_Stored]] = {role: [] for role in wanted.values()}
        poses: list[np.ndarray] = []
        self._first_info: dict[str, _CameraInfo] = {}
        seen: dict[tuple[int, int], int] = {}
        connections = [c for name in wanted for c in topics[name]]
        for connection, bag_time, raw in self._reader.messages(connections=connections):
            role = wanted[connection.topic]
            key = (id(connection), bag_time)
            seen[key] = seen.get(key, -1) + 1
            where = f"{self.path}: {connection.topic} message at {bag_time} ns"
            stamps[role].append(self._stamp_of(raw, where))
            stored[role].append(_Stored(connection, bag_time, seen[key]))
            if role in ("info", "depth_info") and role not in self._first_info:
                info = self._deserialize(raw, CAMERA_INFO_TYPE, connection.topic)
                self._first_info[role] = cast(_CameraInfo, info)
            elif role == "pose":
                message = cast(_PoseStamped, self._deserialize(raw, POSE_TYPE, connection.topic))
                poses.append(pose_of(message.pose.position, message.pose.orientation, where))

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
        if self._pose_topic and not poses:
            if pose_source == "topic":
                raise DatasetError(f"{self.path}: the pose topic {pose_topic} has no messages")
            self._pose_topic = None  # auto: an empty pose topic is no pose source
        if poses:
            truth_of = associate_nearest(
                self._color_stamps, np.array(stamps["pose"], dtype=np.int64), MAX_ASSOCIATION_NS
            )
            self._truth_of = [poses[j] if j >= 0 else None for j in truth_of]

    def _stamp_of(self, raw: bytes, where: str) -> int:
        try:
            return self._header_stamp(raw)
        except (ValueError, IndexError) as error:
            raise DatasetError(f"{where} has no readable header ({error})") from None

    def _read_tf(self) -> TfTree:
        """Every TF edge of ``/tf`` and ``/tf_static``."""
        tree = TfTree()
        if not self._tf_connections:
            return tree  # (no connections would read every message)
        for connection, _, raw in self._reader.messages(connections=self._tf_connections):
            message = cast(_TfMessage, self._deserialize(raw, TF_TYPE, connection.topic))
            for transform in message.transforms:
                parent, child = transform.header.frame_id, transform.child_frame_id
                stamp = transform.header.stamp.sec * 1_000_000_000 + transform.header.stamp.nanosec
                where = (
                    f"{self.path}: {connection.topic} transform {parent} -> {child} at {stamp} ns"
                )
                pose = pose_of(transform.transform.translation, transform.transform.rotation, where)
                tree.add(parent, child, stamp, pose, static=connection.topic == "/tf_static")
        return tree

    def _truth_from_tf(self, parent: str, child: str, required: bool) -> None:
        if not self._tf_connections and not required:
            return
        chain = self._edges.chain(parent, child)
        if chain is None:
            if required:
                raise DatasetError(f"{self.path}: no /tf chain from {parent} to {child}")
            logger.warning(
                "%s: no /tf chain from %s to %s; frames have no ground truth",
                self.path,
                parent,
                child,
            )
            return
        for index, stamp in enumerate(self._color_stamps):
            self._truth_of[index] = chain_pose(chain, int(stamp), MAX_ASSOCIATION_NS)

    def _find_rig(self, intrinsics: Intrinsics | None, rig: CameraRig | None) -> CameraRig:
        first = self._read(self._colors[0], self._color_type, f"{self.path}: first colour image")
        if self._color_type == COMPRESSED_TYPE:
            from cloudvslam.images import image_from_compressed

            height, width = image_from_compressed(first, str(self.path)).shape[:2]
        else:
            image = cast(_ImageSize, first)
            height, width = int(image.height), int(image.width)
        if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
            raise DatasetError(f"{self.path}: first colour image is {width}x{height} pixels")
        if rig is None:
            rig = self._rig_of_bag(width, height, intrinsics)
        if intrinsics is not None:
            rig = CameraRig(
                intrinsics.camera(width, height), rig.depth, rig.color_from_depth, rig.poses_of
            )
        self._registration = None
        if rig.depth is not None:
            from cloudvslam.registration import DepthRegistration

            color_from_depth = np.eye(4) if rig.color_from_depth is None else rig.color_from_depth
            self._registration = DepthRegistration(rig.depth, rig.color, color_from_depth)
        return rig

    def _rig_of_bag(self, width: int, height: int, intrinsics: Intrinsics | None) -> CameraRig:
        info = self._first_info.get("info")
        if intrinsics is not None:
            color = intrinsics.camera(width, height)
        elif (
            info is not None
            and (info_camera := self._camera_of(info, self._camera_info_topic)) is not None
        ):
            color = info_camera
            if (color.width, color.height) != (width, height):
                raise DatasetError(
                    f"{self.path}: {self._camera_info_topic} is {color.width}x{color.height}, "
                    f"the colour images {width}x{height}"
                )
        else:
            match = _FREIBURG.search(self.path.name.lower())
            if not match:
                raise DatasetError(
                    f"{self.path}: unknown camera (no CameraInfo on {self._camera_info_topic}); "
                    "pass --intrinsics fx,fy,cx,cy"
                )
            color = PUBLISHED_INTRINSICS[f"freiburg{match.group(1)}"].camera(width, height)
        depth_info = self._first_info.get("depth_info")
        if depth_info is None or info is None:
            return CameraRig.registered(color)
        color_frame = frame_name(info.header.frame_id)
        depth_frame = frame_name(depth_info.header.frame_id)
        depth = self._camera_of(depth_info, self._depth_camera_info_topic)
        if depth is None or depth_frame == color_frame:
            return CameraRig.registered(color)
        chain = self._edges.chain(color_frame, depth_frame)
        if chain is None:
            raise DatasetError(
                f"{self.path}: the depth camera ({depth_frame}) and the colour camera "
                f"({color_frame}) have no TF between them; without it depth cannot be "
                "registered to colour"
            )
        color_from_depth = np.eye(4)
        for edge in chain:
            color_from_depth = color_from_depth @ edge.poses[0]
        return CameraRig(color, depth, color_from_depth)

    def _camera_of(self, info: _CameraInfo, topic: str) -> Camera | None:
        """A CameraInfo's camera (ROS 1's ``K``/``D`` or ROS 2's ``k``/``d``); None for an
        all-zero K (uncalibrated)."""
        k = getattr(info, "k", None)
        k = getattr(info, "K", None) if k is None else k
        d = getattr(info, "d", None)
        d = getattr(info, "D", ()) if d is None else d
        where = f"{self.path}: {topic} CameraInfo"
        try:
            return camera_from_info(
                k, int(info.width), int(info.height), where, d, info.distortion_model or "plumb_bob"
            )
        except FrameError as error:
            raise DatasetError(f"{error}; pass --intrinsics fx,fy,cx,cy") from None

    def _register(self, depth: np.ndarray, source: str) -> np.ndarray:
        if self._registration is None:
            return depth
        try:
            return self._registration.register(depth)
        except ValueError as error:
            raise FrameError(f"{source}: {error}") from None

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
            return self._decode(raw, msgtype)
        except Exception as failure:  # rosbags raises several kinds for malformed data
            raise error(f"{self.path}: {source}: cannot decode {msgtype} ({failure})") from None
