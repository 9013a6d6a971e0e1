"""``cloudvslam ros2 record``: a ROS 2 bag of a run without ``ros2 bag`` (not a wheel).

Raw subscriptions give each message's CDR bytes, which is what a rosbag2 stores; ``rosbags``
writes them (mcap or sqlite3) with the message definitions of its Kilted types, so that
``cloudvslam`` (as a dataset), Foxglove and ``ros2 bag`` read the bag back. Topics are found in
the ROS graph by name and subscribed reliable when every publisher is (as ``ros2 bag`` does),
else with the sensor-data profile; a topic of a type the wheels do not have is skipped with a
warning.
"""

from __future__ import annotations

import importlib
import logging
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

from cloudvslam.errors import ConfigError
from cloudvslam.ros2.node import RELIABLE_QOS, SENSOR_QOS
from cloudvslam.ros2.rclpy_imports import Node

if TYPE_CHECKING:
    from rosbags.interfaces import Connection

logger = logging.getLogger(__name__)

DEFAULT_TOPICS = (
    "/camera/rgb/image_color",
    "/camera/rgb/camera_info",
    "/ground_truth/pose",
    "/cloudvslam_localizer/pose",
    "/cloudvslam_localizer/status",
)


def _message_class(msgtype: str):
    package, _, name = msgtype.partition("/msg/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


class Recorder:
    """Records ``topics`` from ``node`` into a new bag folder ``path``.

    Raises:
        ConfigError: If the folder exists or the storage is unknown.
    """

    def __init__(self, node: Node, path: Path, topics: list[str], storage: str = "mcap") -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore

        if Path(path).exists():
            raise ConfigError(f"{path} exists; record into a new folder")
        plugins = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
        if storage not in plugins:
            raise ConfigError(f"--storage must be mcap or sqlite3, got {storage!r}")
        self.node = node
        self.topics = list(topics)
        self.counts: dict[str, int] = {}
        self._store = get_typestore(Stores.ROS2_KILTED)
        self._writer = Writer(Path(path), version=9, storage_plugin=plugins[storage])
        self._writer.open()
        self._connections: dict[str, Connection | None] = {}
        self._lock = threading.Lock()

    def subscribe_found(self) -> list[str]:
        """Subscribe to the topics that appeared in the graph since; return the new ones."""
        found = dict(self.node.get_topic_names_and_types())
        new = []
        for topic in self.topics:
            if topic in self._connections or topic not in found:
                continue
            msgtype = found[topic][0]
            try:
                message_class = _message_class(msgtype)
            except (ImportError, AttributeError):
                logger.warning("%s: type %s has no wheel here; not recorded", topic, msgtype)
                self._connections[topic] = None
                continue
            with self._lock:
                self._connections[topic] = self._writer.add_connection(
                    topic, msgtype, typestore=self._store
                )
            qos = self._qos_of(topic)
            self.node.create_subscription(
                message_class, topic, lambda data, t=topic: self._write(t, data), qos, raw=True
            )
            new.append(topic)
        return new

    def _qos_of(self, topic: str):
        """Reliable when every publisher is (ros2 bag's rule), else the sensor-data profile."""
        from rclpy.qos import ReliabilityPolicy

        publishers = self.node.get_publishers_info_by_topic(topic)
        reliable = publishers and all(
            info.qos_profile.reliability == ReliabilityPolicy.RELIABLE for info in publishers
        )
        return RELIABLE_QOS if reliable else SENSOR_QOS

    def _write(self, topic: str, data: bytes) -> None:
        with self._lock:
            connection = self._connections.get(topic)
            if connection is not None:
                self._writer.write(connection, time.time_ns(), bytes(data))
                self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self) -> None:
        with self._lock:
            self._writer.close()
