"""The ROS 1 playback node: ``cloudvslam.ros.common.player.Player`` (shared with ROS 2) over
rospy publishers."""

from __future__ import annotations

import time

import numpy as np

from cloudvslam.datasets import Dataset
from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.player import Player, PlayOptions, PlayStats, encode_color
from cloudvslam.ros.messages import (
    camera_info_message,
    compressed_message,
    image_message,
    pose_stamped,
    ros_time,
    transform_message,
)
from cloudvslam.ros.ros1 import CameraInfo, CompressedImage, Image, PoseStamped, TFMessage, rospy
from cloudvslam.types import Camera, Frame

__all__ = ["PlayOptions", "PlayStats", "Player", "Ros1PlayerLinks", "ros_time", "start_player"]


class Ros1PlayerLinks:
    def __init__(self, options: PlayOptions, has_depth: bool) -> None:
        self.options = options
        queue = 10  # asynchronous publishing: a slow subscriber never stalls the schedule
        self.color = rospy.Publisher(options.color_topic, Image, queue_size=queue)
        self.compressed = (
            rospy.Publisher(f"{options.color_topic}/compressed", CompressedImage, queue_size=queue)
            if options.compressed
            else None
        )
        self.depth = (
            rospy.Publisher(options.depth_topic, Image, queue_size=queue)
            if options.depth and has_depth
            else None
        )
        self.info = rospy.Publisher(
            options.camera_info_topic, CameraInfo, queue_size=queue, latch=True
        )
        self.pose = rospy.Publisher(options.pose_topic, PoseStamped, queue_size=queue)
        self.tf = (
            rospy.Publisher("/tf", TFMessage, queue_size=queue) if options.publish_tf else None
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
        return topic.get_num_connections()

    def running(self) -> bool:
        return not rospy.is_shutdown()

    def close(self) -> None:
        # Give the asynchronous publishers time to send the last messages before unregistering.
        time.sleep(0.3)
        for publisher in (self.color, self.compressed, self.depth, self.info, self.pose, self.tf):
            if publisher is not None:
                publisher.unregister()


def start_player(dataset: Dataset, options: PlayOptions) -> tuple[Player, Ros1PlayerLinks]:
    links = Ros1PlayerLinks(options, dataset.has_depth)
    return Player(dataset, options, links), links
