"""The ROS 2 localizer node: ``cloudvslam.ros.common.localizer.LocalizerNode`` (shared with
ROS 1) over rclpy.

Subscribes to the images with the sensor-data QoS (best effort, newest only; ``--image-qos
reliable`` for a reliable subscription), with the RGB-D pose to the depth images (the same
QoS), and to the camera info (best effort). Publishes
``~/pose`` (PoseStamped, reliable), ``~/pose_with_covariance`` (PoseWithCovarianceStamped,
reliable, transient local, depth 1, like Nav2's ``amcl_pose``), ``~/path`` (nav_msgs/Path,
reliable, transient local), ``~/status`` (std_msgs/String JSON, reliable) and ``/tf`` (map ->
odom once the robot's odometry is heard on ``/tf``: ``ros.common.map_transform``).
Subscribes to ``/initialpose`` (PoseWithCovarianceStamped in the map frame: the next frame
searches around its position) and offers ``~/relocalize`` (std_srvs/Trigger: the next
frame searches the whole database). Publishes ``/diagnostics`` (diagnostic_msgs, once a
second: image rate, drops, latency, live workers, the map's name). Images lost before the node
are counted as ``ros.common.localizer`` says (DDS's message-lost event, where the middleware
has it, for images from another publisher than cloudvslam's player).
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
from cloudvslam.ros.common.map_transform import TfMode
from cloudvslam.ros.common.messages import position_of
from cloudvslam.ros2.messages import pose_stamped, pose_with_covariance, transform_message
from cloudvslam.ros2.node import (
    LATCHED_QOS,
    RELIABLE_QOS,
    SENSOR_QOS,
    TF_STATIC_QOS,
    image_subscription_qos,
    nanoseconds,
)
from cloudvslam.ros2.rclpy_imports import (
    CameraInfo,
    CompressedImage,
    DiagnosticArray,
    DiagnosticStatus,
    Image,
    KeyValue,
    Node,
    PathMessage,
    PoseStamped,
    PoseWithCovarianceStamped,
    String,
    TFMessage,
    Trigger,
)

logger = logging.getLogger(__name__)

DIAGNOSTICS_PERIOD_S = 1.0

TF_MISSING = (
    "{what} needs a ROS 2 tf2_msgs: scripts/setup_ros2.sh builds it from its message "
    "definition (docs/ros2.md)"
)


class Ros2LocalizerLinks(PublishingLocalizerLinks):
    pose_message = staticmethod(pose_stamped)
    pose_covariance_message = staticmethod(pose_with_covariance)
    transform_message = staticmethod(transform_message)
    string_message = String
    stamp_ns_of = staticmethod(nanoseconds)
    has_tf_messages = TFMessage is not None

    """Publishers and subscriptions of the ROS 2 localizer node."""

    def __init__(self, node: Node, options: LocalizerNodeOptions) -> None:
        self.node = node
        self.options = options
        if TFMessage is None and options.tf not in (TfMode.OFF, TfMode.AUTO):
            raise ConfigError(TF_MISSING.format(what=f"--tf {options.tf.value}"))
        if TFMessage is None and options.unregistered_depth and options.depth_rig is None:
            raise ConfigError(TF_MISSING.format(what="--depth-camera-info-topic (its extrinsic)"))
        if TFMessage is None and options.tf is TfMode.AUTO:
            logger.info("no tf2_msgs: TF is neither heard nor published")
        self.path = PathMessage()
        self.path.header.frame_id = options.map_frame
        self.pose_publisher = node.create_publisher(PoseStamped, "~/pose", RELIABLE_QOS)
        self.pose_covariance_publisher = node.create_publisher(
            PoseWithCovarianceStamped, "~/pose_with_covariance", LATCHED_QOS
        )
        path_qos = LATCHED_QOS
        self.path_publisher = node.create_publisher(PathMessage, "~/path", path_qos)
        self.status_publisher = node.create_publisher(String, "~/status", RELIABLE_QOS)
        self.tf_publisher = (
            node.create_publisher(TFMessage, "/tf", RELIABLE_QOS)
            if TFMessage is not None and options.tf is not TfMode.OFF
            else None
        )
        self.subscriptions: list = []
        self.services: list = []
        self.timers: list = []

    @property
    def topics(self) -> dict[str, str]:
        return {
            "pose": self.pose_publisher.topic_name,
            "pose_with_covariance": self.pose_covariance_publisher.topic_name,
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
        self.subscriptions.append(
            self.node.create_subscription(
                PoseWithCovarianceStamped,
                "/initialpose",
                lambda message: localizer.on_initial_pose(
                    position_of(message.pose.pose), message.header.frame_id
                ),
                RELIABLE_QOS,
            )
        )
        self._offer_relocalize(localizer)
        self._hear_tf()
        self._report_diagnostics(localizer)
        if options.unregistered_depth and options.depth_camera_info_topic:
            self.subscriptions.append(
                self.node.create_subscription(
                    CameraInfo,
                    options.depth_camera_info_topic,
                    lambda message: localizer.on_depth_camera_info(
                        message.k,
                        message.width,
                        message.height,
                        message.d,
                        message.distortion_model,
                    ),
                    SENSOR_QOS,
                )
            )
        if options.depth:
            self.subscriptions.append(
                self.node.create_subscription(
                    Image,
                    options.depth_topic,
                    lambda message: localizer.on_depth(message, nanoseconds(message.header.stamp)),
                    image_qos,
                )
            )

    def _hear_tf(self) -> None:
        """``/tf`` and ``/tf_static`` into the TF buffer (odometry, the camera's mounting)."""
        if not self.start_transforms():
            return
        for topic, qos, static in (
            ("/tf", RELIABLE_QOS, False),
            ("/tf_static", TF_STATIC_QOS, True),
        ):
            self.subscriptions.append(
                self.node.create_subscription(
                    TFMessage,
                    topic,
                    lambda message, static=static: self.hear_transforms(message, static),
                    qos,
                )
            )

    def _report_diagnostics(self, localizer: LocalizerNode) -> None:
        """``/diagnostics`` every ``DIAGNOSTICS_PERIOD_S``: one status, the node's health."""
        if DiagnosticArray is None or DiagnosticStatus is None or KeyValue is None:
            logger.warning("no diagnostic_msgs: /diagnostics is not published")
            return
        publisher = self.node.create_publisher(DiagnosticArray, "/diagnostics", RELIABLE_QOS)
        name = f"{self.node.get_fully_qualified_name().lstrip('/')}: localization"
        previous: list[dict] = []

        def report() -> None:
            health, stats = localizer.diagnostics(previous[-1] if previous else None)
            previous[:] = [stats]
            message = DiagnosticArray()
            message.header.stamp = self.node.get_clock().now().to_msg()
            status = DiagnosticStatus(
                level=bytes([int(health.level)]), name=name, message=health.message
            )
            status.values = [KeyValue(key=key, value=value) for key, value in health.values.items()]
            message.status = [status]
            publisher.publish(message)

        self.timers.append(self.node.create_timer(DIAGNOSTICS_PERIOD_S, report))

    def _offer_relocalize(self, localizer: LocalizerNode) -> None:
        if Trigger is None:
            logger.warning("no std_srvs: ~/relocalize is not offered (scripts/setup_ros2.sh)")
            return

        def relocalize(request, response):
            response.success, response.message = True, localizer.request_relocalization()
            return response

        self.services.append(self.node.create_service(Trigger, "~/relocalize", relocalize))

    def subscriber_count(self, publisher) -> int:
        return int(publisher.get_subscription_count())

    def running(self) -> bool:
        import rclpy

        return rclpy.ok()

    def close(self) -> None:
        for subscription in self.subscriptions:
            self.node.destroy_subscription(subscription)
        for service in self.services:
            self.node.destroy_service(service)
        for timer in self.timers:
            self.node.destroy_timer(timer)
        self.subscriptions, self.services, self.timers = [], [], []
