"""The ROS 2 monitor: ``cloudvslam.ros.common.monitor.Monitor`` (shared with ROS 1) over
rclpy subscriptions (images with the sensor-data QoS, statuses reliable).

The image subscription is raw: the monitor reads an image's stamp from the first bytes of the
serialized message (``messages.header_stamp_ns``) instead of letting rclpy build a Python
message of every 900 kB image, which cost the CPU the localizer beside it needed.

The status subscription comes first, and the image subscription only once it has matched the
localizer's status publisher (or after ``MATCH_WAIT_S``): a player that waits for the monitor
(``play --wait-subscribers 2``) then starts when the monitor gets every frame's status, not
before (statuses are not re-sent to a late subscriber).
"""

from __future__ import annotations

import logging
import time

from rclpy.serialization import deserialize_message

from cloudvslam.ros.common.monitor import Monitor
from cloudvslam.ros2.messages import header_stamp_ns
from cloudvslam.ros2.node import RELIABLE_QOS, SENSOR_QOS, nanoseconds
from cloudvslam.ros2.rclpy_imports import CompressedImage, Image, Node, String

logger = logging.getLogger(__name__)

MATCH_WAIT_S = 10.0


def start_monitor(node: Node, image_topic: str, status_topic: str) -> Monitor:
    monitor = Monitor()
    image_type = CompressedImage if image_topic.endswith("/compressed") else Image

    def on_image(serialized: bytes) -> None:
        stamp_ns = header_stamp_ns(serialized)
        if stamp_ns is None:  # an encapsulation the fast path does not read
            stamp_ns = nanoseconds(deserialize_message(serialized, image_type).header.stamp)
        monitor.on_image(stamp_ns)

    statuses = node.create_subscription(
        String, status_topic, lambda message: monitor.on_status(message.data), RELIABLE_QOS
    )
    give_up = time.monotonic() + MATCH_WAIT_S
    while statuses.get_publisher_count() == 0 and time.monotonic() < give_up:
        time.sleep(0.02)
    if statuses.get_publisher_count() == 0:
        logger.warning("no localizer publishes %s yet; watching anyway", status_topic)
    node.create_subscription(image_type, image_topic, on_image, SENSOR_QOS, raw=True)
    return monitor
