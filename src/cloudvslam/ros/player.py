"""The paper's playback node: a dataset published on ROS topics at its recorded rate.

Per frame, in this order: camera info, depth, ground truth (PoseStamped, and TF if asked),
then colour (raw, compressed, or both), so that a localizer has the camera before the image.
Each frame is decoded before its release time; ``late`` counts frames published after it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
import rospy
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from tf2_msgs.msg import TFMessage

from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, GROUND_TRUTH_TOPIC
from cloudvslam.ros.messages import (
    camera_info_message,
    compressed_message,
    image_message,
    pose_stamped,
    ros_time,
    transform_message,
)

logger = logging.getLogger(__name__)

COLOR_ENCODINGS = ("rgb8", "bgr8", "mono8")


@dataclass
class PlayOptions:
    """What ``cloudvslam ros play`` publishes, and how fast.

    Attributes:
        rate: Speed factor of the recorded times (2.0 plays twice as fast).
        loop: Start again after the last frame (stamps keep increasing).
        selection: Frames to play.
        color_topic, depth_topic, camera_info_topic, pose_topic: Topic names; the compressed
            image goes to ``color_topic + "/compressed"`` (image_transport's convention).
        raw: Publish the raw colour image.
        color_encoding: rgb8 (as the TUM bags), bgr8 or mono8.
        compressed: Also publish a CompressedImage, "jpeg" or "png"; None for none.
        depth: Publish depth (32FC1 metres) when the dataset has it.
        publish_tf: Also publish ground truth as TF ``world_frame -> camera_frame``.
        stamp: "dataset" stamps messages with the dataset's times, "now" with the time of
            publishing (as a live camera does; then latency is now - stamp).
        camera_frame, world_frame: Frame ids.
        wait_subscribers: Wait until the colour topic has this many subscribers.
        wait_timeout_s: ... for at most this long.
    """

    rate: float = 1.0
    loop: bool = False
    selection: FrameSelection | None = None
    color_topic: str = COLOR_TOPIC
    depth_topic: str = DEPTH_TOPIC
    camera_info_topic: str = CAMERA_INFO_TOPIC
    pose_topic: str = GROUND_TRUTH_TOPIC
    raw: bool = True
    color_encoding: str = "rgb8"
    compressed: str | None = None
    depth: bool = True
    publish_tf: bool = False
    stamp: str = "dataset"
    camera_frame: str = "openni_rgb_optical_frame"
    world_frame: str = "world"
    wait_subscribers: int = 0
    wait_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.rate > 0:
            raise ConfigError(f"--rate must be positive, got {self.rate}")
        if self.color_encoding not in COLOR_ENCODINGS:
            raise ConfigError(f"--encoding must be one of {', '.join(COLOR_ENCODINGS)}")
        if self.compressed not in (None, "jpeg", "png"):
            raise ConfigError(f"--compressed must be jpeg or png, got {self.compressed!r}")
        if self.stamp not in ("dataset", "now"):
            raise ConfigError(f"--stamp must be dataset or now, got {self.stamp!r}")
        if not self.raw and self.compressed is None:
            raise ConfigError("--no-raw needs --compressed: nothing would be published")


@dataclass
class PlayStats:
    published: int = 0
    late: int = 0
    unreadable: int = 0
    loops: int = 0
    seconds: float = 0.0


class Player:
    """Publishers for one dataset; ``play`` runs the schedule.

    Args:
        dataset: The sequence.
        options: Topics, rate and what to publish.
    """

    def __init__(self, dataset: Dataset, options: PlayOptions) -> None:
        self.dataset = dataset
        self.options = options
        queue = 10  # asynchronous publishing: a slow subscriber never stalls the schedule
        self._color = rospy.Publisher(options.color_topic, Image, queue_size=queue)
        self._compressed = (
            rospy.Publisher(f"{options.color_topic}/compressed", CompressedImage, queue_size=queue)
            if options.compressed
            else None
        )
        self._depth = (
            rospy.Publisher(options.depth_topic, Image, queue_size=queue)
            if options.depth and dataset.has_depth
            else None
        )
        self._info = rospy.Publisher(
            options.camera_info_topic, CameraInfo, queue_size=queue, latch=True
        )
        self._pose = rospy.Publisher(options.pose_topic, PoseStamped, queue_size=queue)
        self._tf = (
            rospy.Publisher("/tf", TFMessage, queue_size=queue) if options.publish_tf else None
        )

    def wait_for_subscribers(self) -> int:
        """Wait for ``wait_subscribers`` subscribers of the colour topic; return how many came."""
        wanted = self.options.wait_subscribers
        topic = self._color if self.options.raw else self._compressed
        give_up = time.monotonic() + self.options.wait_timeout_s
        while topic.get_num_connections() < wanted and time.monotonic() < give_up:
            if rospy.is_shutdown():
                break
            time.sleep(0.02)
        count = topic.get_num_connections()
        if count < wanted:
            logger.warning(
                "only %d of %d subscribers after %.0f s", count, wanted, self.options.wait_timeout_s
            )
        return count

    def play(self, progress: Callable[[int, int], None] | None = None) -> PlayStats:
        """Publish the selected frames at their recorded times (divided by ``rate``)."""
        options, dataset = self.options, self.dataset
        indices = list((options.selection or FrameSelection()).indices(len(dataset)))
        stats = PlayStats()
        if not indices:
            return stats
        self._info.publish(camera_info_message(dataset.camera, 0, options.camera_frame))
        stamps = np.array([dataset.timestamp_ns(index) for index in indices], dtype=np.int64)
        period_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 33_333_333
        lap_ns = int(stamps[-1] - stamps[0]) + period_ns
        started = time.perf_counter()
        lap = 0
        while not rospy.is_shutdown():
            for position, index in enumerate(indices):
                if rospy.is_shutdown():
                    break
                offset_ns = int(stamps[position] - stamps[0]) + lap * lap_ns
                release = started + offset_ns / 1e9 / options.rate
                try:
                    frame = dataset.load_frame(index, with_depth=self._depth is not None)
                except FrameError as error:
                    logger.warning("skipping frame %d: %s", index, error)
                    stats.unreadable += 1
                    continue
                delay = release - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.005:
                    stats.late += 1
                stamp_ns = (
                    time.time_ns()
                    if options.stamp == "now"
                    else int(stamps[position]) + lap * lap_ns
                )
                self._publish(frame, stamp_ns)
                stats.published += 1
                if progress:
                    progress(position + 1, len(indices))
            stats.loops = lap + 1
            if not options.loop:
                break
            lap += 1
        stats.seconds = time.perf_counter() - started
        return stats

    def _publish(self, frame, stamp_ns: int) -> None:
        options = self.options
        self._info.publish(camera_info_message(frame.camera, stamp_ns, options.camera_frame))
        if self._depth is not None and frame.depth_m is not None:
            depth = np.ascontiguousarray(frame.depth_m, dtype=np.float32)
            self._depth.publish(image_message(depth, "32FC1", stamp_ns, options.camera_frame))
        if frame.world_from_cam is not None:
            self._pose.publish(pose_stamped(frame.world_from_cam, stamp_ns, options.world_frame))
            if self._tf is not None:
                self._tf.publish(
                    transform_message(
                        frame.world_from_cam, stamp_ns, options.world_frame, options.camera_frame
                    )
                )
        if self._compressed is not None:
            self._compressed.publish(
                compressed_message(
                    frame.color_bgr, options.compressed, stamp_ns, options.camera_frame
                )
            )
        if options.raw:
            self._color.publish(
                image_message(
                    _encode_color(frame.color_bgr, options.color_encoding),
                    options.color_encoding,
                    stamp_ns,
                    options.camera_frame,
                )
            )

    def close(self) -> None:
        # Give the asynchronous publishers time to send the last messages before unregistering.
        time.sleep(0.3)
        for publisher in (
            self._color,
            self._compressed,
            self._depth,
            self._info,
            self._pose,
            self._tf,
        ):
            if publisher is not None:
                publisher.unregister()


def _encode_color(color_bgr: np.ndarray, encoding: str) -> np.ndarray:
    if encoding == "rgb8":
        return cv2.cvtColor(color_bgr, cv2.COLOR_BGR2RGB)
    if encoding == "mono8":
        return cv2.cvtColor(color_bgr, cv2.COLOR_BGR2GRAY)
    return color_bgr


__all__ = ["PlayOptions", "PlayStats", "Player", "ros_time"]
