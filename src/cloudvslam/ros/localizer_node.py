"""The ROS 1 localizer node: ``cloudvslam.ros.common.localizer.LocalizerNode`` (shared with
ROS 2) over rospy.

The image subscription has queue size 1 and a large ``buff_size``, so rospy never hands over a
stale frame. Published (``~`` is the node's private namespace): ``~pose``
geometry_msgs/PoseStamped (frame ``map_frame``, the image's stamp) per localized frame;
``~pose_with_covariance`` (PoseWithCovarianceStamped, latched, like amcl_pose); ``~path``
nav_msgs/Path of them; ``~status`` std_msgs/String, one JSON object per frame
(``STATUS_FIELDS``); ``/tf`` as ``ros.common.map_transform`` says (map -> odom, with the
robot's odometry heard on ``/tf``). With the RGB-D pose it also subscribes to the depth topic
(queue size 2); ``/initialpose`` (PoseWithCovarianceStamped in the map frame) sets the next
frame's search prior.
"""

from __future__ import annotations

from cloudvslam.backends.base import SearchBackend
from cloudvslam.localization import Localizer
from cloudvslam.ros.common.localizer import (
    STATUS_FIELDS,
    ImageHeader,
    LocalizerNode,
    LocalizerNodeOptions,
    PublishingLocalizerLinks,
)
from cloudvslam.ros.common.map_transform import TfMode
from cloudvslam.ros.common.messages import position_of
from cloudvslam.ros.messages import (
    nanoseconds,
    pose_stamped,
    pose_with_covariance,
    transform_message,
)
from cloudvslam.ros.ros1 import (
    CameraInfo,
    CompressedImage,
    Image,
    PathMessage,
    PoseStamped,
    PoseWithCovarianceStamped,
    String,
    TFMessage,
    rospy,
)

IMAGE_BUFFER_BYTES = 1 << 26

__all__ = ["STATUS_FIELDS", "LocalizerNodeOptions", "Ros1LocalizerLinks", "start_localizer"]


class Ros1LocalizerLinks(PublishingLocalizerLinks):
    pose_message = staticmethod(pose_stamped)
    pose_covariance_message = staticmethod(pose_with_covariance)
    transform_message = staticmethod(transform_message)
    string_message = String
    stamp_ns_of = staticmethod(nanoseconds)

    """Publishers and subscriptions of the ROS 1 localizer node."""

    def __init__(self, options: LocalizerNodeOptions) -> None:
        self.options = options
        self.path = PathMessage()
        self.path.header.frame_id = options.map_frame
        self.pose_publisher = rospy.Publisher("~pose", PoseStamped, queue_size=10)
        self.pose_covariance_publisher = rospy.Publisher(
            "~pose_with_covariance", PoseWithCovarianceStamped, queue_size=1, latch=True
        )
        self.path_publisher = rospy.Publisher("~path", PathMessage, queue_size=2)
        self.status_publisher = rospy.Publisher("~status", String, queue_size=100)
        self.tf_publisher = (
            None if options.tf is TfMode.OFF else rospy.Publisher("/tf", TFMessage, queue_size=10)
        )
        self.subscribers: list = []

    @property
    def topics(self) -> dict[str, str]:
        return {
            "pose": self.pose_publisher.resolved_name,
            "pose_with_covariance": self.pose_covariance_publisher.resolved_name,
            "path": self.path_publisher.resolved_name,
            "status": self.status_publisher.resolved_name,
        }

    def subscribe(self, node: LocalizerNode) -> None:
        options = self.options

        def on_image(message: Image | CompressedImage) -> None:
            connection = getattr(message, "_connection_header", None) or {}
            header = ImageHeader(
                nanoseconds(message.header.stamp),
                message.header.frame_id,
                int(message.header.seq),
                connection.get("callerid", ""),
            )
            node.on_image(message, header, options.compressed)

        self.subscribers = [
            rospy.Subscriber(
                options.camera_info_topic,
                CameraInfo,
                lambda message: node.on_camera_info(
                    message.K, message.width, message.height, message.D, message.distortion_model
                ),
                queue_size=1,
            ),
            rospy.Subscriber(
                options.subscribed_topic,
                CompressedImage if options.compressed else Image,
                on_image,
                queue_size=1,
                buff_size=IMAGE_BUFFER_BYTES,
                tcp_nodelay=True,
            ),
        ]
        self.subscribers.append(
            rospy.Subscriber(
                "/initialpose",
                PoseWithCovarianceStamped,
                lambda message: node.on_initial_pose(
                    position_of(message.pose.pose), message.header.frame_id
                ),
                queue_size=1,
            )
        )
        if self.start_transforms():
            # tf2's topics: /tf, and /tf_static latched (a late subscriber hears the mounting).
            for topic, static in (("/tf", False), ("/tf_static", True)):
                self.subscribers.append(
                    rospy.Subscriber(
                        topic,
                        TFMessage,
                        lambda message, static=static: self.hear_transforms(message, static),
                        queue_size=100,
                    )
                )
        if options.unregistered_depth and options.depth_camera_info_topic:
            self.subscribers.append(
                rospy.Subscriber(
                    options.depth_camera_info_topic,
                    CameraInfo,
                    lambda message: node.on_depth_camera_info(
                        message.K,
                        message.width,
                        message.height,
                        message.D,
                        message.distortion_model,
                    ),
                    queue_size=1,
                )
            )
        if options.depth:
            self.subscribers.append(
                rospy.Subscriber(
                    options.depth_topic,
                    Image,
                    lambda message: node.on_depth(message, nanoseconds(message.header.stamp)),
                    queue_size=2,
                    buff_size=IMAGE_BUFFER_BYTES,
                    tcp_nodelay=True,
                )
            )

    def subscriber_count(self, publisher) -> int:
        return int(publisher.get_num_connections())

    def running(self) -> bool:
        return not rospy.is_shutdown()

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.unregister()
        self.subscribers = []


def start_localizer(
    localizer: Localizer, backend: SearchBackend, options: LocalizerNodeOptions
) -> tuple[LocalizerNode, Ros1LocalizerLinks]:
    """The localizer on this process's rospy node, subscribed; ``spin()`` it."""
    links = Ros1LocalizerLinks(options)
    node = LocalizerNode(localizer, backend, options, links)
    links.subscribe(node)
    return node, links
