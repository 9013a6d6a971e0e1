"""The ROS 2 playback node: ``cloudvslam.ros.common.player.Player`` (shared with ROS 1) over
rclpy publishers (reliable; camera info transient local, as ROS 1's latched topic)."""

from __future__ import annotations

import time

import numpy as np
from rclpy.duration import Duration

from cloudvslam.datasets import Dataset
from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.player import Player, PlayOptions, encode_color
from cloudvslam.ros2.localizer_node import TF_MISSING
from cloudvslam.ros2.messages import (
    camera_info_message,
    compressed_message,
    image_message,
    pose_stamped,
    transform_message,
)
from cloudvslam.ros2.node import IMAGE_PUBLISHER_QOS, LATCHED_QOS, RELIABLE_QOS, runtime
from cloudvslam.ros2.rclpy_imports import (
    CameraInfo,
    CompressedImage,
    Image,
    Node,
    PoseStamped,
    TFMessage,
)
from cloudvslam.types import Camera, Frame


class Ros2PlayerLinks:
    def __init__(self, node: Node, options: PlayOptions, has_depth: bool) -> None:
        if options.publish_tf and TFMessage is None:
            raise ConfigError(TF_MISSING)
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

    def publish_camera_info(self, camera: Camera, stamp_ns: int) -> None:
        self.info.publish(camera_info_message(camera, stamp_ns, self.options.camera_frame))

    def publish_frame(self, frame: Frame, stamp_ns: int, color_frame_id: str) -> None:
        options = self.options
        self.publish_camera_info(frame.camera, stamp_ns)
        if self.depth is not None and frame.depth_m is not None:
            depth = np.ascontiguousarray(frame.depth_m, dtype=np.float32)
            self.depth.publish(image_message(depth, "32FC1", stamp_ns, options.camera_frame))
        if frame.world_from_cam is not None:
            self.pose.publish(pose_stamped(frame.world_from_cam, stamp_ns, options.world_frame))
            if self.tf is not None:
                self.tf.publish(
                    transform_message(
                        frame.world_from_cam, stamp_ns, options.world_frame, options.camera_frame
                    )
                )
        if self.compressed is not None:
            if options.compressed is None:  # the publisher exists for --compressed only
                raise ConfigError("a compressed image topic without --compressed")
            self.compressed.publish(
                compressed_message(frame.color_bgr, options.compressed, stamp_ns, color_frame_id)
            )
        if options.raw:
            image = encode_color(frame.color_bgr, options.color_encoding)
            self.color.publish(
                image_message(image, options.color_encoding, stamp_ns, color_frame_id)
            )

    def image_subscribers(self) -> int:
        topic = self.color if self.options.raw else self.compressed
        if topic is None:  # PlayOptions refuses --no-raw without --compressed
            raise ConfigError("--no-raw needs --compressed: nothing is published")
        return topic.get_subscription_count()

    def running(self) -> bool:
        return runtime().running()

    def close(self) -> None:
        # Reliable publishers: give the last messages time to reach every subscriber (a sample
        # a reader missed while discovery settled is repaired at the writer's next heartbeat,
        # every 3 s with Fast DDS's defaults).
        give_up = time.monotonic() + 5.0
        for publisher in (self.color, self.compressed, self.depth, self.info, self.pose, self.tf):
            if publisher is not None:
                while time.monotonic() < give_up and not publisher.wait_for_all_acked(
                    Duration(seconds=0.1)
                ):
                    pass


def start_player(
    node: Node, dataset: Dataset, options: PlayOptions
) -> tuple[Player, Ros2PlayerLinks]:
    links = Ros2PlayerLinks(node, options, dataset.has_depth)
    return Player(dataset, options, links), links
