"""ROS 2 bags (a rosbag2 folder with ``metadata.yaml``, sqlite3 or mcap storage) as a dataset,
read with ``rosbags`` (no ROS needed).

Everything but opening and CDR decoding is ``datasets.bag.BagDataset``, shared with ROS 1 bags:
the same topics by default, depth, ground truth (a PoseStamped topic or the ``/tf`` chain), the
camera rig. Message types come from the bag's own definitions when it has them (rosbag2 stores
them since Iron), else from rosbags' Kilted types.
"""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal

from cloudvslam.datasets.bag import (
    CAMERA_INFO_TOPIC,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    BagDataset,
    BagReader,
)
from cloudvslam.errors import DatasetError

METADATA_FILE = "metadata.yaml"


class Rosbag2Dataset(BagDataset):
    """A ROS 2 bag folder (arguments: ``datasets.bag.BagDataset``)."""

    format_name: ClassVar[str] = "rosbag2"
    layout_hint: ClassVar[str] = (
        f"a ROS 2 bag folder: {METADATA_FILE} and .db3 or .mcap files ({COLOR_TOPIC}, "
        f"{DEPTH_TOPIC}, {CAMERA_INFO_TOPIC}, /tf)"
    )

    @classmethod
    def detect(cls, path: Path) -> bool:
        return (Path(path) / METADATA_FILE).is_file()

    def _open(self) -> BagReader:
        from rosbags.rosbag2 import Reader
        from rosbags.typesys import Stores, get_typestore

        reader = Reader(self.path)
        try:
            reader.open()
        except Exception as error:  # rosbags raises several kinds for a broken folder
            raise DatasetError(f"{self.path}: not a readable ROS 2 bag ({error})") from None
        store = get_typestore(Stores.ROS2_KILTED)
        try:
            from rosbags.typesys import get_types_from_msg

            for connection in reader.connections:
                definition = getattr(connection, "msgdef", None)
                if definition and definition.data and connection.msgtype not in store.types:
                    store.register(get_types_from_msg(definition.data, connection.msgtype))
        except Exception as error:  # a definition rosbags cannot parse: the built-in types
            reader.close()
            raise DatasetError(f"{self.path}: unreadable message definitions ({error})") from None
        self._typestore = store
        return reader

    def _header_stamp(self, raw: bytes) -> int:
        # CDR: a 4-byte encapsulation header (byte 1: 0 big endian, 1 little endian), then the
        # std_msgs/Header: stamp sec i32, nanosec u32.
        if len(raw) < 12:
            raise ValueError("too short for a header")
        order: Literal["little", "big"] = "little" if raw[1] & 1 else "big"
        seconds = int.from_bytes(raw[4:8], order, signed=True)
        nanoseconds = int.from_bytes(raw[8:12], order)
        return seconds * 1_000_000_000 + nanoseconds

    def _decode(self, raw: bytes, msgtype: str) -> object:
        return self._typestore.deserialize_cdr(raw, msgtype)
