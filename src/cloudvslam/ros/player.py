"""The ROS 1 playback node: ``cloudvslam.ros.common.player.Player`` (shared with ROS 2) over
rospy publishers."""

from __future__ import annotations

import time
from typing import Any

from cloudvslam.datasets import Dataset
from cloudvslam.ros.common.player import (
    MessageMakers,
    Player,
    PlayOptions,
    PlayStats,
    PublishingLinks,
)
from cloudvslam.ros.messages import (
    camera_info_message,
    compressed_message,
    image_message,
    pose_stamped,
    ros_time,
    transform_message,
)
from cloudvslam.ros.ros1 import CameraInfo, CompressedImage, Image, PoseStamped, TFMessage, rospy

__all__ = ["PlayOptions", "PlayStats", "Player", "Ros1PlayerLinks", "ros_time", "start_player"]


class Ros1PlayerLinks(PublishingLinks):
    makers = MessageMakers(
        camera_info_message, image_message, compressed_message, pose_stamped, transform_message
    )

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
        if self.depth is not None and not options.depth_registered:
            self.depth_info = rospy.Publisher(
                options.depth_camera_info_topic, CameraInfo, queue_size=queue, latch=True
            )
            self.tf_static = rospy.Publisher("/tf_static", TFMessage, queue_size=1, latch=True)

    def subscribers(self, publisher: Any) -> int:
        return int(publisher.get_num_connections())

    def running(self) -> bool:
        return not rospy.is_shutdown()

    def close(self) -> None:
        # Give the asynchronous publishers time to send the last messages before unregistering.
        time.sleep(0.3)
        for publisher in self.publishers():
            publisher.unregister()


def start_player(dataset: Dataset, options: PlayOptions) -> tuple[Player, Ros1PlayerLinks]:
    links = Ros1PlayerLinks(options, dataset.has_depth)
    return Player(dataset, options, links), links
