"""The ROS 2 monitor: ``cloudvslam.ros.common.monitor.Monitor`` (shared with ROS 1) over
rclpy subscriptions (images with the sensor-data QoS, statuses reliable)."""

from __future__ import annotations

from cloudvslam.ros.common.monitor import Monitor
from cloudvslam.ros2.node import RELIABLE_QOS, SENSOR_QOS, nanoseconds
from cloudvslam.ros2.rclpy_imports import CompressedImage, Image, Node, String


def start_monitor(node: Node, image_topic: str, status_topic: str) -> Monitor:
    monitor = Monitor()
    image_type = CompressedImage if image_topic.endswith("/compressed") else Image
    node.create_subscription(
        image_type,
        image_topic,
        lambda message: monitor.on_image(nanoseconds(message.header.stamp)),
        SENSOR_QOS,
    )
    node.create_subscription(
        String, status_topic, lambda message: monitor.on_status(message.data), RELIABLE_QOS
    )
    return monitor
