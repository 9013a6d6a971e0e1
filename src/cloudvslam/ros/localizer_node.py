"""The localizer node: images in, poses out, with any search backend.

The image callback only converts the message and puts the frame into a one-frame slot; the
node's loop always takes the newest frame, and a frame replaced in the slot before the loop
took it is dropped (counted, and reported on the status topic). Gaps in the publisher's
header ``seq`` (frames lost before this node) are counted as drops too. The subscription has
queue size 1 and a large ``buff_size``, so rospy never hands over a stale frame.

Published (``~`` is the node's private namespace):
    ``~pose`` geometry_msgs/PoseStamped (frame ``map_frame``, the image's stamp) per localized
    frame; ``~path`` nav_msgs/Path of them; ``~status`` std_msgs/String, one JSON object per
    frame (``STATUS_FIELDS``); ``/tf`` ``map_frame -> camera_frame`` if asked.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import rospy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path as PathMessage
from sensor_msgs.msg import CameraInfo, CompressedImage, Image
from std_msgs.msg import String
from tf2_msgs.msg import TFMessage

from cloudvslam.backends.base import SearchBackend, deadline_for
from cloudvslam.errors import FrameError
from cloudvslam.localization import Localizer
from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC
from cloudvslam.ros.image import bgr_or_grey_from_message, image_from_compressed
from cloudvslam.ros.messages import camera_of, nanoseconds, pose_stamped, transform_message
from cloudvslam.types import Camera, Frame, LocalizationResult, Status

logger = logging.getLogger(__name__)

IMAGE_BUFFER_BYTES = 1 << 26
_PERIOD_WINDOW = 30

STATUS_FIELDS = (
    "stamp_ns",  # header stamp of the image, integer nanoseconds
    "seq",  # header seq of the image (per publisher)
    "frame",  # images received by this node so far, 0-based
    "status",  # ok, lost, no_features, error, dropped
    "stage",  # neighbourhood, expanded, full, none
    "rounds",
    "best_landmark",
    "inliers",
    "matches",
    "features",
    "partial",
    "retries",
    "latency_ms",  # image arrival at this node -> pose published
    "processing_ms",  # feature extraction + search + pose
    "age_ms",  # now - image stamp at publishing (end-to-end when the camera stamps live)
    "dropped",  # frames dropped since the previous status
    "dropped_total",
    "malformed_total",
    "workers",
    "message",
)


@dataclass
class LocalizerNodeOptions:
    """Topics and frames of the localizer node.

    Attributes:
        image_topic: Colour images (``sensor_msgs/Image``).
        compressed: Subscribe to ``image_topic + "/compressed"`` (CompressedImage) instead.
        camera_info_topic: The camera (K); without it ``camera`` is used.
        camera: Fallback intrinsics: a parameter, else the database's camera.
        deadline_ms: Per-frame search deadline; None derives it from the backend and the
            observed frame period (``deadline_for``).
        publish_tf: Also publish TF ``map_frame -> camera_frame``.
        max_path: Poses kept in the published path.
    """

    image_topic: str = COLOR_TOPIC
    compressed: bool = False
    camera_info_topic: str = CAMERA_INFO_TOPIC
    camera: Camera | None = None
    deadline_ms: float | None = None
    publish_tf: bool = False
    map_frame: str = "map"
    camera_frame: str = "camera"
    max_path: int = 100_000


@dataclass
class _Arrival:
    frame: Frame
    seq: int
    arrival: float


class _NewestSlot:
    """A one-frame mailbox: a new frame replaces (drops) one not yet taken."""

    def __init__(self) -> None:
        self._condition = threading.Condition()
        self._item: _Arrival | None = None

    def put(self, item: _Arrival) -> _Arrival | None:
        with self._condition:
            replaced, self._item = self._item, item
            self._condition.notify()
            return replaced

    def take(self, timeout_s: float) -> _Arrival | None:
        with self._condition:
            if self._item is None:
                self._condition.wait(timeout_s)
            item, self._item = self._item, None
            return item


class LocalizerNode:
    """Subscribes to images, localizes the newest one, publishes the results.

    Args:
        localizer: The localizer (its backend is any of the registry's).
        backend: The localizer's backend (networked ones get a deadline by default).
        options: Topics and frames.
    """

    def __init__(
        self, localizer: Localizer, backend: SearchBackend, options: LocalizerNodeOptions
    ) -> None:
        self.localizer = localizer
        self.backend = backend
        self.options = options
        self.frames_received = 0
        self.processed = 0
        self.dropped_total = 0
        self.malformed_total = 0
        self._dropped_since = 0
        self._lock = threading.Lock()
        self._slot = _NewestSlot()
        self._stamps: deque[int] = deque(maxlen=_PERIOD_WINDOW)
        self._last_seq: dict[str, int] = {}
        self._info_camera: Camera | None = None
        self.on_result: Callable[[LocalizationResult], None] | None = None
        self._path = PathMessage()
        self._path.header.frame_id = options.map_frame
        self.pose_publisher = rospy.Publisher("~pose", PoseStamped, queue_size=10)
        self.path_publisher = rospy.Publisher("~path", PathMessage, queue_size=2)
        self.status_publisher = rospy.Publisher("~status", String, queue_size=100)
        self.tf_publisher = (
            rospy.Publisher("/tf", TFMessage, queue_size=10) if options.publish_tf else None
        )
        self._info_subscriber = rospy.Subscriber(
            options.camera_info_topic, CameraInfo, self._on_camera_info, queue_size=1
        )
        if options.compressed:
            topic, message_type = f"{options.image_topic}/compressed", CompressedImage
        else:
            topic, message_type = options.image_topic, Image
        self.image_topic = topic
        self._image_subscriber = rospy.Subscriber(
            topic,
            message_type,
            self._on_image,
            queue_size=1,
            buff_size=IMAGE_BUFFER_BYTES,
            tcp_nodelay=True,
        )

    # Callbacks (rospy threads): convert and hand over, nothing slow.

    def _on_camera_info(self, message: CameraInfo) -> None:
        camera = camera_of(message)
        if camera is None:
            logger.warning("%s: CameraInfo without K; ignored", self.options.camera_info_topic)
        self._info_camera = camera or self._info_camera

    def _on_image(self, message: Image | CompressedImage) -> None:
        arrival = time.perf_counter()
        stamp_ns = nanoseconds(message.header.stamp)
        seq = int(message.header.seq)
        with self._lock:
            index = self.frames_received
            self.frames_received += 1
            self._count_seq_gap(message, seq)
        source = f"{self.image_topic} seq {seq} stamp {stamp_ns}"
        try:
            if isinstance(message, CompressedImage):
                image = image_from_compressed(message, source)
                if image.dtype != np.uint8:
                    raise FrameError(f"{source}: a {image.dtype} image is not a colour image")
            else:
                image = bgr_or_grey_from_message(message, source)
        except FrameError as error:
            with self._lock:
                self.malformed_total += 1
            logger.warning("skipping a malformed image: %s", error)
            self._publish_status(
                LocalizationResult(index, stamp_ns, Status.ERROR, message=str(error)), seq, None
            )
            return
        height, width = image.shape[:2]
        frame = Frame(index, stamp_ns, image, self._camera(width, height), source=source)
        replaced = self._slot.put(_Arrival(frame, seq, arrival))
        if replaced is not None:
            with self._lock:
                self.dropped_total += 1
                self._dropped_since += 1
            self._publish_status(
                LocalizationResult(
                    replaced.frame.index, replaced.frame.timestamp_ns, Status.DROPPED
                ),
                replaced.seq,
                None,
            )

    def _count_seq_gap(self, message: object, seq: int) -> None:
        header = getattr(message, "_connection_header", None) or {}
        publisher = header.get("callerid", "")
        last = self._last_seq.get(publisher)
        if last is not None and seq > last + 1:
            self.dropped_total += seq - last - 1
            self._dropped_since += seq - last - 1
        self._last_seq[publisher] = seq

    def _camera(self, width: int, height: int) -> Camera:
        camera = self._info_camera or self.options.camera or self.localizer.map.cameras[0]
        if (camera.width, camera.height) != (width, height):
            camera = Camera(width, height, camera.fx, camera.fy, camera.cx, camera.cy)
        return camera

    # The loop (main thread).

    def spin(self, idle_exit_s: float | None = None) -> None:
        """Localize frames until shutdown (or ``idle_exit_s`` without a frame)."""
        last_frame = time.monotonic()
        while not rospy.is_shutdown():
            taken = self._slot.take(timeout_s=0.1)
            if taken is None:
                if idle_exit_s is not None and time.monotonic() - last_frame > idle_exit_s:
                    return
                continue
            last_frame = time.monotonic()
            self.process(taken)

    def process(self, taken: _Arrival) -> LocalizationResult:
        frame = taken.frame
        self._stamps.append(frame.timestamp_ns)
        result = self.localizer.localize(frame, self._deadline_s())
        self.processed += 1
        if result.status is Status.OK and result.world_from_cam is not None:
            pose = pose_stamped(result.world_from_cam, frame.timestamp_ns, self.options.map_frame)
            self.pose_publisher.publish(pose)
            self._path.header.stamp = pose.header.stamp
            self._path.poses.append(pose)
            del self._path.poses[: -self.options.max_path]
            self.path_publisher.publish(self._path)
            if self.tf_publisher is not None:
                self.tf_publisher.publish(
                    transform_message(
                        result.world_from_cam,
                        frame.timestamp_ns,
                        self.options.map_frame,
                        self.options.camera_frame,
                    )
                )
        self._publish_status(result, taken.seq, taken.arrival)
        return result

    def _deadline_s(self) -> float | None:
        if self.options.deadline_ms is not None:
            return self.options.deadline_ms / 1e3
        period = None
        if len(self._stamps) >= 2:
            period = float(np.median(np.diff(np.array(self._stamps, dtype=np.int64)))) / 1e9
        # A live image stream is realtime by nature.
        return deadline_for(self.backend.networked, True, period)

    def _publish_status(self, result: LocalizationResult, seq: int, arrival: float | None) -> None:
        with self._lock:
            dropped = 0 if result.status is Status.DROPPED else self._dropped_since
            if result.status is not Status.DROPPED:
                self._dropped_since = 0
            totals = (self.dropped_total, self.malformed_total)
        status = {
            "stamp_ns": result.timestamp_ns,
            "seq": seq,
            "frame": result.frame_index,
            "status": result.status.value,
            "stage": result.stage.value,
            "rounds": result.rounds,
            "best_landmark": result.best_landmark_id,
            "inliers": result.inliers,
            "matches": result.matches,
            "features": result.num_features,
            "partial": result.partial,
            "retries": result.retries,
            "latency_ms": None if arrival is None else (time.perf_counter() - arrival) * 1e3,
            "processing_ms": result.timings_ms.get("total"),
            "age_ms": (time.time_ns() - result.timestamp_ns) / 1e6,
            "dropped": dropped,
            "dropped_total": totals[0],
            "malformed_total": totals[1],
            "workers": result.workers,
            "message": result.message,
        }
        self.status_publisher.publish(String(data=json.dumps(status)))
        if self.on_result is not None:
            self.on_result(result)

    def close(self) -> None:
        self._image_subscriber.unregister()
        self._info_subscriber.unregister()
