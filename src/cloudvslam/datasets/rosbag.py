"""ROS 1 bags (``.bag``) as a dataset, read with ``rosbags`` (no ROS needed).

Everything but opening and ROS 1's serialization is ``datasets.bag.BagDataset``, shared with
ROS 2 bags (``datasets.rosbag2``): topics, stamps, depth, ground truth (a PoseStamped topic or
the ``/tf`` chain), the camera rig.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, ClassVar

from cloudvslam.datasets.bag import (
    CAMERA_INFO_TOPIC,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    POSE_TOPIC,
    TF_CHILD,
    TF_PARENT,
    TF_TYPE,
    BagDataset,
    BagReader,
)
from cloudvslam.errors import DatasetError

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "CAMERA_INFO_TOPIC",
    "COLOR_TOPIC",
    "DEPTH_TOPIC",
    "POSE_TOPIC",
    "TF_CHILD",
    "TF_PARENT",
    "RosbagDataset",
    "make_typestore",
]

# Every ROS 1 message with a std_msgs/Header starts with it: seq u32, stamp sec u32, nsec u32.
_HEADER_STAMP = struct.Struct("<4xII")


class RosbagDataset(BagDataset):
    """A ROS 1 ``.bag`` file (arguments: ``datasets.bag.BagDataset``)."""

    format_name: ClassVar[str] = "rosbag"
    layout_hint: ClassVar[str] = (
        f"a ROS 1 .bag file ({COLOR_TOPIC}, {DEPTH_TOPIC}, {CAMERA_INFO_TOPIC}, /tf)"
    )

    @classmethod
    def detect(cls, path) -> bool:
        from pathlib import Path

        path = Path(path)
        return path.is_file() and path.suffix == ".bag"

    def _open(self) -> BagReader:
        from rosbags.rosbag1 import Reader, ReaderError

        self._typestore = make_typestore()
        reader = Reader(self.path)
        try:
            reader.open()
        except (ReaderError, OSError, ValueError) as error:
            raise DatasetError(f"{self.path}: not a readable ROS 1 bag ({error})") from None
        return reader

    def _header_stamp(self, raw: bytes) -> int:
        try:
            seconds, nanoseconds = _HEADER_STAMP.unpack_from(raw)
        except struct.error:
            raise ValueError("too short for a header") from None
        return seconds * 1_000_000_000 + nanoseconds

    def _decode(self, raw: bytes, msgtype: str) -> object:
        return self._typestore.deserialize_ros1(raw, msgtype)


def make_typestore() -> Typestore:
    """rosbags' ROS 1 Noetic message types, plus ``tf2_msgs/TFMessage`` (not built in)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    if TF_TYPE not in store.types:
        # tf2_msgs/msg/TFMessage.msg (ROS 1 geometry2): one field.
        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF_TYPE))
    return store
