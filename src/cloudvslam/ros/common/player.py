"""The paper's playback node, shared by ROS 1 and ROS 2: a dataset published at its recorded
rate.

Per frame, in this order: camera info, depth, ground truth (PoseStamped, and TF if asked),
then colour (raw, compressed, or both), so that a localizer has the camera before the image.
Each frame is decoded before its release time; ``late`` counts frames published after it. The
colour image's ``frame_id`` carries the dataset's frame index and recorded stamp
(``ros.common.messages.tagged_frame_id``) unless ``frame_info`` is off.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import cv2
import numpy as np

from cloudvslam.datasets import Dataset, FrameSelection
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.ros import (
    CAMERA_INFO_TOPIC,
    COLOR_TOPIC,
    DEPTH_CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
    GROUND_TRUTH_TOPIC,
)
from cloudvslam.ros.common.messages import tagged_frame_id
from cloudvslam.types import Camera, Frame

logger = logging.getLogger(__name__)
DEPTH_GRACE_S = 2.0  # how long the player waits for the depth topics' subscribers

COLOR_ENCODINGS = ("rgb8", "bgr8", "mono8")


@dataclass
class PlayOptions:
    """What ``ros play`` / ``ros2 play`` publishes, and how fast.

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
        depth_registered: Publish depth registered to colour (in ``camera_frame``); False
            publishes the depth camera's own image (7-Scenes' Kinect: a camera of its own)
            in ``depth_frame``, its CameraInfo on ``depth_camera_info_topic`` and the rig's
            extrinsic ``camera_frame -> depth_frame`` on ``/tf_static``, as a driver without
            registration does.
        publish_tf: Also publish ground truth as TF ``world_frame -> camera_frame``.
        stamp: "dataset" stamps messages with the dataset's times, "now" with the time of
            publishing (as a live camera does; then latency is now - stamp).
        camera_frame, world_frame: Frame ids.
        frame_info: Put the dataset's frame index and stamp into the colour ``frame_id``.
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
    depth_registered: bool = True
    depth_camera_info_topic: str = DEPTH_CAMERA_INFO_TOPIC
    depth_frame: str = "openni_depth_optical_frame"
    publish_tf: bool = False
    stamp: str = "dataset"
    camera_frame: str = "openni_rgb_optical_frame"
    world_frame: str = "world"
    frame_info: bool = True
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


class PlayerLinks(Protocol):
    """What the player needs from its node layer."""

    def publish_camera_info(self, camera: Camera, stamp_ns: int) -> None: ...

    def publish_frame(
        self,
        frame: Frame,
        stamp_ns: int,
        color_frame_id: str,
        depth_camera: tuple[Camera, np.ndarray] | None = None,
    ) -> None:
        """Camera info, depth, ground truth (and TF), then colour, as the options say;
        ``depth_camera`` (its camera, its image) is published instead of ``frame.depth_m``
        when depth is not registered."""
        ...

    def publish_mount(self, color_from_depth: np.ndarray) -> None:
        """The depth camera's extrinsic, ``camera_frame -> depth_frame`` on /tf_static."""
        ...

    def image_subscribers(self) -> int:
        """Subscribers of the colour topic (raw, else compressed)."""
        ...

    def depth_subscribers(self) -> int | None:
        """The fewest subscribers of a depth topic (image, camera info); None if no depth
        is published."""
        ...

    def running(self) -> bool: ...


@dataclass(frozen=True)
class MessageMakers:
    """One ROS version's message constructors (``ros.messages``, ``ros2.messages``)."""

    camera_info: Callable[[Camera, int, str], object]
    image: Callable[[np.ndarray, str, int, str], object]
    compressed: Callable[[np.ndarray, str, int, str], object]
    pose: Callable[[np.ndarray, int, str], object]
    transform: Callable[[np.ndarray, int, str, str], object]


class PublishingLinks:
    """``PlayerLinks`` over one node layer's publishers, the same for ROS 1 and ROS 2: a
    subclass creates the publishers (``None`` where the options want none) and says how many
    subscribers one has and whether the node runs."""

    makers: MessageMakers
    options: PlayOptions
    color: Any
    compressed: Any
    depth: Any
    info: Any
    pose: Any
    tf: Any
    depth_info: Any = None  # the depth camera's CameraInfo (unregistered depth only)
    tf_static: Any = None  # ... and its extrinsic

    def publish_camera_info(self, camera: Camera, stamp_ns: int) -> None:
        self.info.publish(self.makers.camera_info(camera, stamp_ns, self.options.camera_frame))

    def publish_frame(
        self,
        frame: Frame,
        stamp_ns: int,
        color_frame_id: str,
        depth_camera: tuple[Camera, np.ndarray] | None = None,
    ) -> None:
        """Camera info, depth, ground truth (and TF), then colour, as the options say."""
        options, makers = self.options, self.makers
        self.publish_camera_info(frame.camera, stamp_ns)
        if self.depth is not None and depth_camera is not None and self.depth_info is not None:
            camera, raw = depth_camera
            self.depth_info.publish(makers.camera_info(camera, stamp_ns, options.depth_frame))
            depth = np.ascontiguousarray(raw, dtype=np.float32)
            self.depth.publish(makers.image(depth, "32FC1", stamp_ns, options.depth_frame))
        elif self.depth is not None and frame.depth_m is not None:
            depth = np.ascontiguousarray(frame.depth_m, dtype=np.float32)
            self.depth.publish(makers.image(depth, "32FC1", stamp_ns, options.camera_frame))
        if frame.world_from_cam is not None:
            self.pose.publish(makers.pose(frame.world_from_cam, stamp_ns, options.world_frame))
            if self.tf is not None:
                self.tf.publish(
                    makers.transform(
                        frame.world_from_cam, stamp_ns, options.world_frame, options.camera_frame
                    )
                )
        if self.compressed is not None:
            if options.compressed is None:  # the publisher exists for --compressed only
                raise ConfigError("a compressed image topic without --compressed")
            self.compressed.publish(
                makers.compressed(frame.color_bgr, options.compressed, stamp_ns, color_frame_id)
            )
        if options.raw:
            image = encode_color(frame.color_bgr, options.color_encoding)
            self.color.publish(
                makers.image(image, options.color_encoding, stamp_ns, color_frame_id)
            )

    def publish_mount(self, color_from_depth: np.ndarray) -> None:
        if self.tf_static is None:
            raise ConfigError("the depth camera's extrinsic needs a /tf_static publisher")
        options = self.options
        self.tf_static.publish(
            self.makers.transform(color_from_depth, 0, options.camera_frame, options.depth_frame)
        )

    def image_subscribers(self) -> int:
        """Subscribers of the colour topic (raw, else compressed)."""
        topic = self.color if self.options.raw else self.compressed
        if topic is None:  # PlayOptions refuses --no-raw without --compressed
            raise ConfigError("--no-raw needs --compressed: nothing is published")
        return self.subscribers(topic)

    def depth_subscribers(self) -> int | None:
        """The fewest subscribers of any depth topic: the images, their CameraInfo and, for
        the depth camera's own images, the extrinsic on /tf_static (a frame that comes before
        it has no depth: ``no_extrinsic``); None without depth."""
        topics = [
            topic for topic in (self.depth, self.depth_info, self.tf_static) if topic is not None
        ]
        return min((self.subscribers(topic) for topic in topics), default=None)

    def publishers(self) -> list[Any]:
        """Every publisher the links made."""
        candidates = (
            *(self.color, self.compressed, self.depth, self.info, self.pose, self.tf),
            *(self.depth_info, self.tf_static),
        )
        return [publisher for publisher in candidates if publisher is not None]

    def subscribers(self, publisher: Any) -> int:
        raise NotImplementedError

    def running(self) -> bool:
        raise NotImplementedError


def encode_color(color_bgr: np.ndarray, encoding: str) -> np.ndarray:
    """A BGR frame in the channel order of ``encoding`` (rgb8, bgr8, mono8)."""
    if encoding == "rgb8":
        return cv2.cvtColor(color_bgr, cv2.COLOR_BGR2RGB)
    if encoding == "mono8":
        return cv2.cvtColor(color_bgr, cv2.COLOR_BGR2GRAY)
    return color_bgr


class Player:
    """The schedule of one dataset; the node layer publishes.

    Args:
        dataset: The sequence.
        options: Topics, rate and what to publish.
        links: Publishing, from the node layer.
    """

    def __init__(self, dataset: Dataset, options: PlayOptions, links: PlayerLinks) -> None:
        self.dataset = dataset
        self.options = options
        self.links = links

    def wait_for_subscribers(self) -> int:
        """Wait for ``wait_subscribers`` subscribers of the colour topic; return how many came."""
        wanted = self.options.wait_subscribers
        give_up = time.monotonic() + self.options.wait_timeout_s
        while self.links.image_subscribers() < wanted and time.monotonic() < give_up:
            if not self.links.running():
                break
            time.sleep(0.02)
        count = self.links.image_subscribers()
        if count < wanted:
            logger.warning(
                "only %d of %d subscribers after %.0f s", count, wanted, self.options.wait_timeout_s
            )
        elif count:
            self._wait_for_depth_subscribers(min(give_up, time.monotonic() + DEPTH_GRACE_S))
        return count

    def _wait_for_depth_subscribers(self, give_up: float) -> None:
        """A node that takes colour and depth connects to each topic on its own (ROS 1 makes
        one connection a topic): depth published before its connection is lost, and the
        first frames would have no depth. Wait a little for the depth topics' subscribers;
        a colour-only subscriber costs this wait once."""
        while time.monotonic() < give_up and self.links.running():
            count = self.links.depth_subscribers()
            if count is None or count > 0:
                return
            time.sleep(0.02)

    def _depth_camera(self) -> Camera | None:
        """The depth camera whose own images are published (``depth_registered`` False), its
        extrinsic on /tf_static; None for registered depth.

        Raises:
            ConfigError: For a dataset whose depth is registered already.
        """
        options, dataset = self.options, self.dataset
        if options.depth_registered or not options.depth:
            return None
        rig = dataset.rig
        if rig.depth is None or not hasattr(dataset, "raw_depth"):
            raise ConfigError(
                f"--depth-unregistered: {dataset.path} has its depth registered to colour "
                "already (a depth camera of its own: 7-Scenes, or a rig.json with one)"
            )
        self.links.publish_mount(
            np.eye(4) if rig.color_from_depth is None else rig.color_from_depth
        )
        return rig.depth

    def _raw_depth(self, index: int, camera: Camera | None) -> tuple[Camera, np.ndarray] | None:
        if camera is None:
            return None
        raw = self.dataset.raw_depth(index)  # type: ignore[attr-defined]
        return None if raw is None else (camera, raw)

    def play(self, progress: Callable[[int, int], None] | None = None) -> PlayStats:
        """Publish the selected frames at their recorded times (divided by ``rate``)."""
        options, dataset = self.options, self.dataset
        indices = list((options.selection or FrameSelection()).indices(len(dataset)))
        stats = PlayStats()
        if not indices:
            return stats
        self.links.publish_camera_info(dataset.camera, 0)
        depth_camera = self._depth_camera()
        stamps = np.array([dataset.timestamp_ns(index) for index in indices], dtype=np.int64)
        period_ns = int(np.median(np.diff(stamps))) if len(stamps) > 1 else 33_333_333
        lap_ns = int(stamps[-1] - stamps[0]) + period_ns
        started = time.perf_counter()
        lap = 0
        with_depth = options.depth and dataset.has_depth and depth_camera is None
        while self.links.running():
            for position, index in enumerate(indices):
                if not self.links.running():
                    break
                offset_ns = int(stamps[position] - stamps[0]) + lap * lap_ns
                release = started + offset_ns / 1e9 / options.rate
                try:
                    frame = dataset.load_frame(index, with_depth=with_depth)
                    raw_depth = self._raw_depth(index, depth_camera)
                except FrameError as error:
                    logger.warning("skipping frame %d: %s", index, error)
                    stats.unreadable += 1
                    continue
                delay = release - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                elif delay < -0.005:
                    stats.late += 1
                recorded_ns = int(stamps[position]) + lap * lap_ns
                stamp_ns = time.time_ns() if options.stamp == "now" else recorded_ns
                frame_id = options.camera_frame
                if options.frame_info:
                    frame_id = tagged_frame_id(
                        options.camera_frame, index, recorded_ns, stats.published
                    )
                self.links.publish_frame(frame, stamp_ns, frame_id, raw_depth)
                stats.published += 1
                if progress:
                    progress(position + 1, len(indices))
            stats.loops = lap + 1
            if not options.loop:
                break
            lap += 1
        stats.seconds = time.perf_counter() - started
        return stats
