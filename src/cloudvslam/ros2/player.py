"""The ROS 2 playback node: ``cloudvslam.ros.common.player.Player`` (shared with ROS 1) over
rclpy publishers (reliable; camera info transient local, as ROS 1's latched topic)."""

from __future__ import annotations

import time
from typing import Any

from rclpy.duration import Duration

from cloudvslam.datasets import Dataset
from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.player import MessageMakers, Player, PlayOptions, PublishingLinks
from cloudvslam.ros2.localizer_node import TF_MISSING
from cloudvslam.ros2.messages import (
    camera_info_message,
    compressed_message,
    image_message,
    pose_stamped,
    transform_message,
)
from cloudvslam.ros2.node import (
    IMAGE_PUBLISHER_QOS,
    LATCHED_QOS,
    RELIABLE_QOS,
    TF_STATIC_QOS,
    runtime,
)
from cloudvslam.ros2.rclpy_imports import (
    CameraInfo,
    CompressedImage,
    Image,
    Node,
    PoseStamped,
    TFMessage,
)


class Ros2PlayerLinks(PublishingLinks):
    makers = MessageMakers(
        camera_info_message, image_message, compressed_message, pose_stamped, transform_message
    )

    def __init__(self, node: Node, options: PlayOptions, has_depth: bool) -> None:
        if options.publish_tf and TFMessage is None:
            raise ConfigError(TF_MISSING.format(what="--tf"))
        self.node = node
        self.options = options
        self.color = node.create_publisher(Image, options.color_topic, IMAGE_PUBLISHER_QOS)
        self.compressed = (
            node.create_publisher(
                CompressedImage, f"{options.color_topic}/compressed", IMAGE_PUBLISHER_QOS
            )
            if options.compressed
            else None
        )
        self.depth = (
            node.create_publisher(Image, options.depth_topic, IMAGE_PUBLISHER_QOS)
            if options.depth and has_depth
            else None
        )
        self.info = node.create_publisher(CameraInfo, options.camera_info_topic, LATCHED_QOS)
        self.pose = node.create_publisher(PoseStamped, options.pose_topic, RELIABLE_QOS)
        self.tf = (
            node.create_publisher(TFMessage, "/tf", RELIABLE_QOS) if options.publish_tf else None
        )
        if self.depth is not None and not options.depth_registered:
            if TFMessage is None:
                raise ConfigError(TF_MISSING.format(what="--depth-unregistered"))
            self.depth_info = node.create_publisher(
                CameraInfo, options.depth_camera_info_topic, LATCHED_QOS
            )
            self.tf_static = node.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)

    def subscribers(self, publisher: Any) -> int:
        return int(publisher.get_subscription_count())

    def running(self) -> bool:
        return runtime().running()

    def close(self) -> None:
        # Reliable publishers: give the last messages time to reach every subscriber (a sample
        # a reader missed while discovery settled is repaired at the writer's next heartbeat,
        # every 3 s with Fast DDS's defaults).
        give_up = time.monotonic() + 5.0
        for publisher in self.publishers():
            while time.monotonic() < give_up and not publisher.wait_for_all_acked(
                Duration(seconds=0.1)
            ):
                pass


def start_player(
    node: Node, dataset: Dataset, options: PlayOptions
) -> tuple[Player, Ros2PlayerLinks]:
    links = Ros2PlayerLinks(node, options, dataset.has_depth)
    return Player(dataset, options, links), links
