"""The ROS 1 monitor: ``cloudvslam.ros.common.monitor.Monitor`` (shared with ROS 2) over
rospy subscribers."""

from __future__ import annotations

from cloudvslam.ros.common.monitor import Monitor, MonitorSummary
from cloudvslam.ros.messages import nanoseconds
from cloudvslam.ros.ros1 import CompressedImage, Image, String, rospy

__all__ = ["MonitorSummary", "start_monitor"]


def start_monitor(image_topic: str, status_topic: str) -> tuple[Monitor, list]:
    """A monitor of ``image_topic`` (``.../compressed`` too) and a node's ``~status`` topic;
    unregister the returned subscribers when done."""
    monitor = Monitor()
    image_type = CompressedImage if image_topic.endswith("/compressed") else Image
    subscribers = [
        rospy.Subscriber(
            image_topic,
            image_type,
            lambda message: monitor.on_image(nanoseconds(message.header.stamp)),
            queue_size=100,
            buff_size=1 << 26,
        ),
        rospy.Subscriber(
            status_topic, String, lambda message: monitor.on_status(message.data), queue_size=1000
        ),
    ]
    return monitor, subscribers
