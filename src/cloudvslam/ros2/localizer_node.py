"""The ROS 2 localizer node: ``cloudvslam.ros.common.localizer.LocalizerNode`` (shared with
ROS 1) over rclpy.

Subscribes to the images with the sensor-data QoS (best effort, newest only; ``--image-qos
reliable`` for a reliable subscription) and to the camera info (best effort). Publishes
``~/pose`` (PoseStamped, reliable), ``~/path`` (nav_msgs/Path, reliable, transient local),
``~/status`` (std_msgs/String JSON, reliable) and, with ``--tf`` and a ROS 2 ``tf2_msgs``,
``/tf``. Images the transport reports lost (DDS's message-lost event, where the middleware has
it) count as dropped.
"""

from __future__ import annotations

import logging

from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.localizer import (
    ImageHeader,
    LocalizerNode,
    LocalizerNodeOptions,
    PublishingLocalizerLinks,
)
from cloudvslam.ros2.messages import pose_stamped, transform_message
from cloudvslam.ros2.node import (
    LATCHED_QOS,
    RELIABLE_QOS,
    SENSOR_QOS,
    image_subscription_qos,
    nanoseconds,
)
from cloudvslam.ros2.rclpy_imports import (
    CameraInfo,
    CompressedImage,
    Image,
    Node,
    PathMessage,
    PoseStamped,
    String,
    TFMessage,
)

logger = logging.getLogger(__name__)

TF_MISSING = (
    "--tf needs a ROS 2 tf2_msgs, which has no wheel: install ROS 2's tf2_msgs (docs/ros2.md)"
)


class Ros2LocalizerLinks(PublishingLocalizerLinks):
    pose_message = staticmethod(pose_stamped)
    transform_message = staticmethod(transform_message)
    string_message = String

    """Publishers and subscriptions of the ROS 2 localizer node."""

    def __init__(self, node: Node, options: LocalizerNodeOptions) -> None:
        self.node = node
        self.options = options
        if options.publish_tf and TFMessage is None:
            raise ConfigError(TF_MISSING)
        self.path = PathMessage()
        self.path.header.frame_id = options.map_frame
        self.pose_publisher = node.create_publisher(PoseStamped, "~/pose", RELIABLE_QOS)
        path_qos = LATCHED_QOS
        self.path_publisher = node.create_publisher(PathMessage, "~/path", path_qos)
        self.status_publisher = node.create_publisher(String, "~/status", RELIABLE_QOS)
        self.tf_publisher = (
            node.create_publisher(TFMessage, "/tf", RELIABLE_QOS) if options.publish_tf else None
        )
        self.subscriptions: list = []

    @property
    def topics(self) -> dict[str, str]:
        return {
            "pose": self.pose_publisher.topic_name,
            "path": self.path_publisher.topic_name,
            "status": self.status_publisher.topic_name,
        }

    def subscribe(self, localizer: LocalizerNode) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks

        options = self.options

        def on_image(message: Image | CompressedImage) -> None:
            header = ImageHeader(nanoseconds(message.header.stamp), message.header.frame_id)
            localizer.on_image(message, header, options.compressed)

        def on_lost(info) -> None:
            localizer.on_lost(int(info.total_count_change))

        def on_camera_info(message: CameraInfo) -> None:
            localizer.on_camera_info(
                message.k, message.width, message.height, message.d, message.distortion_model
            )

        image_type = CompressedImage if options.compressed else Image
        image_qos = image_subscription_qos(options.image_qos)
        try:
            events = SubscriptionEventCallbacks(message_lost=on_lost)
            images = self.node.create_subscription(
                image_type, options.subscribed_topic, on_image, image_qos, event_callbacks=events
            )
        except Exception as error:  # a middleware without the message-lost event
            logger.info("no message-lost events (%s)", error)
            images = self.node.create_subscription(
                image_type, options.subscribed_topic, on_image, image_qos
            )
        self.subscriptions = [
            self.node.create_subscription(
                CameraInfo, options.camera_info_topic, on_camera_info, SENSOR_QOS
            ),
            images,
        ]

    def running(self) -> bool:
        import rclpy

        return rclpy.ok()

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)
        self.subscriptions = []
