"""The localizer node's logic, shared by ROS 1 and ROS 2: images in, poses out, any backend.

The node layer's image callback hands each message here (``on_image``), which only converts it
and puts the frame into the one-frame slot of ``playback.LatestFrameSlot``; the loop
(``spin``) always takes the newest frame, and a frame replaced in the slot before the loop took
it is dropped (counted, and reported on the status topic). With the RGB-D pose the loop pairs
the frame with its depth image (``depth_pairing``) first. Every per-frame problem (an image
that does not convert, a size that is not the camera's, an image too small for ORB, any error
while localizing) becomes that frame's status ``error``; the node keeps running.

Every image a publisher sent is counted once: localized, dropped while busy, malformed, or
lost before this node. Lost images are the gaps in the player's ``sent`` count (its frame id
tag, ROS 1 and ROS 2), else in a ROS 1 publisher's header ``seq``, else what DDS's
message-lost event reports (ROS 2). ``statistics`` adds them up.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, Protocol

import numpy as np

from cloudvslam.backends.base import SearchBackend, deadline_for
from cloudvslam.errors import FrameError
from cloudvslam.images import bgr_or_grey_from_message, image_from_compressed
from cloudvslam.localization import Localizer, PreparedQuery
from cloudvslam.playback import Delivery, LatestFrameSlot, Waker
from cloudvslam.ros.common.depth_pairing import DepthOutcome, DepthPairer, DepthPairing
from cloudvslam.ros.common.depth_registrar import DepthRegistrar
from cloudvslam.ros.common.map_transform import MapTransform, TfMode, TfOutcome
from cloudvslam.ros.common.messages import (
    FrameTag,
    camera_from_info,
    split_frame_id,
    transform_of,
)
from cloudvslam.ros.common.options import STATUS_FIELDS, ImageHeader, LocalizerNodeOptions
from cloudvslam.ros.common.transform_buffer import TransformBuffer
from cloudvslam.types import Camera, Frame, LocalizationResult, Status

logger = logging.getLogger(__name__)

__all__ = [
    "STATUS_FIELDS",
    "ImageHeader",
    "LocalizerLinks",
    "LocalizerNode",
    "LocalizerNodeOptions",
    "PublishingLocalizerLinks",
]

_PERIOD_WINDOW = 30
_LATENCY_WINDOW = 300


class LocalizerLinks(Protocol):
    """What the localizer needs from its node layer."""

    def publish_localized(
        self,
        world_from_cam: np.ndarray,
        world_covariance: np.ndarray | None,
        stamp_ns: int,
        camera_frame: str,
    ) -> TfOutcome:
        """Publish the pose (with its covariance, if it has one), the path so far and the TF
        of a localized frame (its image header's frame is ``camera_frame``); say what TF
        got."""
        ...

    def publish_unlocalized(self, stamp_ns: int) -> TfOutcome:
        """The TF of a frame that was not localized (the last correction, post-dated)."""
        ...

    def publish_status(self, text: str) -> None: ...

    def running(self) -> bool: ...

    @property
    def transforms(self) -> TransformBuffer | None:
        """The TF heard (None without TF)."""
        ...

    def covariance_wanted(self) -> bool:
        """Whether the pose's covariance has a subscriber (else it is not computed)."""
        ...


class PublishingLocalizerLinks:
    """``publish_localized`` and ``publish_status`` over one node layer's publishers, the same
    for ROS 1 and ROS 2: a subclass makes the publishers, the path message and the messages."""

    options: LocalizerNodeOptions
    path: Any  # nav_msgs/Path, its poses so far
    pose_publisher: Any
    path_publisher: Any
    tf_publisher: Any  # None without --tf
    status_publisher: Any
    pose_message: Callable[[np.ndarray, int, str], Any]
    pose_covariance_publisher: Any  # PoseWithCovarianceStamped, like amcl_pose
    pose_covariance_message: Callable[[np.ndarray, np.ndarray, int, str], Any]
    transform_message: Callable[[np.ndarray, int, str, str], object]
    string_message: Callable[..., object]
    path_published_at = -math.inf  # time.monotonic() of the last path published
    stamp_ns_of: Callable[[Any], int]  # a header stamp in integer nanoseconds
    has_tf_messages = True  # ROS 2: whether tf2_msgs is importable
    map_transform: MapTransform | None = None  # None: no TF (off, or no TF message type)
    transforms: TransformBuffer | None = None  # the TF heard
    _tf_problems: set[str]

    def start_transforms(self) -> bool:
        """The TF buffer the options need (the localizer's TF, or unregistered depth's
        extrinsic) and ``map_transform``, sending on ``tf_publisher`` (made before); False
        when nothing needs TF (nothing to subscribe)."""
        options = self.options
        publishes = options.tf is not TfMode.OFF and self.tf_publisher is not None
        moves_depth = options.unregistered_depth and options.depth_rig is None
        if not self.has_tf_messages or not (publishes or moves_depth):
            return False
        buffer = self.transforms = TransformBuffer()
        self._tf_problems = set()
        if not publishes:
            return True

        def send(parent_from_child: np.ndarray, stamp_ns: int, parent: str, child: str) -> None:
            self.tf_publisher.publish(
                self.transform_message(parent_from_child, stamp_ns, parent, child)
            )

        self.map_transform = MapTransform(self.options.tf, self.options.tf_frames, buffer, send)
        return True

    def hear_transforms(self, message: Any, static: bool) -> None:
        """A TFMessage from ``/tf`` or ``/tf_static`` into the buffer; a bad transform is
        skipped (logged once per kind of problem)."""
        if self.transforms is None:
            return
        for transform in message.transforms:
            try:
                self.transforms.add(
                    transform.header.frame_id,
                    transform.child_frame_id,
                    self.stamp_ns_of(transform.header.stamp),
                    transform_of(transform.transform),
                    static,
                )
            except FrameError as error:
                if str(error) not in self._tf_problems:
                    self._tf_problems.add(str(error))
                    logger.warning("skipping a TF transform: %s", error)

    def publish_localized(
        self,
        world_from_cam: np.ndarray,
        world_covariance: np.ndarray | None,
        stamp_ns: int,
        camera_frame: str,
    ) -> TfOutcome:
        """Publish the pose, the pose with its covariance (a landmark pose has none: not
        published there), the TF (``map_transform``), and the newest ``path_length`` poses at
        most every ``path_period_s``, of a localized frame."""
        options = self.options
        pose = self.pose_message(world_from_cam, stamp_ns, options.map_frame)
        self.pose_publisher.publish(pose)
        if world_covariance is not None:
            self.pose_covariance_publisher.publish(
                self.pose_covariance_message(
                    world_from_cam, world_covariance, stamp_ns, options.map_frame
                )
            )
        self.path.header.stamp = pose.header.stamp
        self.path.poses.append(pose)
        del self.path.poses[: -options.path_length]
        now = time.monotonic()
        if now - self.path_published_at >= options.path_period_s:
            self.path_publisher.publish(self.path)
            self.path_published_at = now
        if self.map_transform is None:
            return TfOutcome.OFF
        return self.map_transform.localized(world_from_cam, stamp_ns, camera_frame)

    def publish_unlocalized(self, stamp_ns: int) -> TfOutcome:
        if self.map_transform is None:
            return TfOutcome.OFF
        return self.map_transform.kept(stamp_ns)

    def publish_status(self, text: str) -> None:
        self.status_publisher.publish(self.string_message(data=text))

    def covariance_wanted(self) -> bool:
        return self.subscriber_count(self.pose_covariance_publisher) > 0

    def subscriber_count(self, publisher: Any) -> int:
        """How many subscribers ``publisher`` has (the node layer's call)."""
        raise NotImplementedError


class HealthLevel(IntEnum):
    """``diagnostic_msgs/DiagnosticStatus`` levels."""

    OK = 0
    WARN = 1
    ERROR = 2


@dataclass(frozen=True)
class NodeHealth:
    level: HealthLevel
    message: str
    values: dict[str, str]


@dataclass
class _Arrival:
    frame: Frame
    header: ImageHeader
    dataset_stamp_ns: int | None
    position: int  # images received before this one


@dataclass
class _Prepared:
    """A frame through the first stage: its depth paired and its features extracted."""

    delivery: Delivery
    taken: _Arrival
    frame: Frame  # with its depth, when one paired
    pairing: DepthPairing
    features: PreparedQuery | LocalizationResult  # a result: the frame failed already


def _get(handover: queue.Queue[_Prepared], timeout_s: float) -> _Prepared | None:
    try:
        return handover.get(timeout=timeout_s)
    except queue.Empty:
        return None


class LocalizerNode:
    """Localizes the newest image, publishes the results; ROS-version free.

    Args:
        localizer: The localizer (its backend is any of the registry's, or ros/ros2).
        backend: The localizer's backend (networked ones get a deadline by default).
        options: Topics and frames.
        links: Publishing, from the node layer.
    """

    def __init__(
        self,
        localizer: Localizer,
        backend: SearchBackend,
        options: LocalizerNodeOptions,
        links: LocalizerLinks,
    ) -> None:
        self.localizer = localizer
        self.backend = backend
        self.options = options
        self.links = links
        # The covariance (~1.5 ms a frame) only while someone listens to it.
        localizer.covariance_wanted = links.covariance_wanted
        self.image_topic = options.subscribed_topic
        self.frames_received = 0
        self.processed = 0
        self.dropped_total = 0  # while busy
        self.lost_total = 0  # before this node
        self.lost_reported = 0  # by DDS's message-lost event
        self.malformed_total = 0
        self.tagged_frames = 0  # images whose frame_id carried the player's frame info
        self.statuses: dict[str, int] = {}
        self.on_result: Callable[[LocalizationResult], None] | None = None
        # Each localized frame with its result (the viewer's logger, ``--viz``).
        self.on_frame: Callable[[LocalizationResult, Frame], None] | None = None
        self.results: list[LocalizationResult] = []
        self._dropped_since = 0
        self._lost_since = 0
        self._counted_by_sequence = False  # gaps in sent or seq, not DDS's events
        self.depth = (
            DepthPairer(
                options.depth_topic, options.depth_slop_ms / 1e3, options.depth_wait_ms / 1e3
            )
            if options.depth
            else None
        )
        self.registrar = (
            DepthRegistrar(
                options.depth_camera_info_topic or "--rig",
                options.depth_rig,
                lambda: self.links.transforms,
            )
            if options.unregistered_depth
            else None
        )
        self._started = time.monotonic()
        self._lock = threading.Lock()
        self._waker = Waker()
        self._slot = LatestFrameSlot(self._waker)
        self._pending: dict[int, _Arrival] = {}
        self._stamps: deque[int] = deque(maxlen=_PERIOD_WINDOW)
        self._latencies: deque[float] = deque(maxlen=_LATENCY_WINDOW)
        self._last_seq: dict[str, int] = {}
        self._last_sent: int | None = None
        self._info_camera: Camera | None = None
        self._info_problems: dict[str, str] = {}  # by topic: the last problem (or camera) said
        self._new_prior: np.ndarray | None = None  # from /initialpose, for the next frame
        self._relocalize = False  # the next frame searches the whole database

    # Callbacks of the node layer (its threads): convert and hand over, nothing slow.

    def on_camera_info(
        self, k: object, width: int, height: int, d: object = (), model: str = "plumb_bob"
    ) -> None:
        """A CameraInfo: an all-zero K (uncalibrated) and invalid ones are ignored, logged."""
        camera = self._camera_of_info(self.options.camera_info_topic, k, width, height, d, model)
        if camera is not None:
            self._info_camera = camera

    def on_depth_camera_info(
        self, k: object, width: int, height: int, d: object = (), model: str = "plumb_bob"
    ) -> None:
        """The depth camera's CameraInfo (unregistered depth), checked as ``on_camera_info``."""
        topic = self.options.depth_camera_info_topic
        camera = self._camera_of_info(topic, k, width, height, d, model)
        if camera is not None and self.registrar is not None:
            self.registrar.on_camera_info(camera)

    def _camera_of_info(
        self, topic: str, k: object, width: int, height: int, d: object, model: str
    ) -> Camera | None:
        source = f"{topic} CameraInfo"
        try:
            camera = camera_from_info(k, width, height, source, d, model)
        except FrameError as error:
            if str(error) != self._info_problems.get(topic):
                logger.error("ignoring an invalid camera: %s", error)
                self._info_problems[topic] = str(error)
            return None
        if camera is None:
            if self._info_problems.get(topic) != "uncalibrated":
                logger.warning("%s: K is all zero (uncalibrated); ignored", source)
                self._info_problems[topic] = "uncalibrated"
            return None
        if self._info_problems.get(topic) != str(camera):
            logger.info("camera from %s: %s", source, camera)
        self._info_problems[topic] = str(camera)
        return camera

    def on_image(self, message: object, header: ImageHeader, compressed: bool) -> None:
        arrival = time.perf_counter()
        tag = split_frame_id(header.frame_id)
        with self._lock:
            position = self.frames_received
            self.frames_received += 1
            self.tagged_frames += tag.dataset_index is not None
            self._count_gap(header, tag)
        index = tag.dataset_index if tag.dataset_index is not None else position
        seq_text = "" if header.seq is None else f" seq {header.seq}"
        source = f"{self.image_topic}{seq_text} stamp {header.stamp_ns}"
        try:
            if compressed:
                image = image_from_compressed(message, source)
                if image.dtype != np.uint8:
                    raise FrameError(f"{source}: a {image.dtype} image is not a colour image")
            else:
                image = bgr_or_grey_from_message(message, source)
            camera = self._camera_for(image, source)
        except FrameError as error:
            with self._lock:
                self.malformed_total += 1
            logger.warning("skipping a malformed image: %s", error)
            result = LocalizationResult(
                index, header.stamp_ns, Status.ERROR, message=str(error)[:500]
            )
            stub = _Arrival(_stub(index, header), header, tag.dataset_stamp_ns, position)
            self._finish(result, stub, None)
            return
        frame = Frame(index, header.stamp_ns, image, camera, source=source)
        with self._lock:
            self._pending[position] = _Arrival(frame, header, tag.dataset_stamp_ns, position)
        before = len(self._slot.dropped)
        self._slot.put(Delivery(position, frame, arrival))
        # Only this thread appends to ``dropped``: read the new entries and clear them.
        replaced = self._slot.dropped[before:]
        del self._slot.dropped[:]
        for old in replaced:
            with self._lock:
                gone = self._pending.pop(old, None)
                self.dropped_total += 1
                self._dropped_since += 1
            if gone is not None:
                result = LocalizationResult(
                    gone.frame.index, gone.frame.timestamp_ns, Status.DROPPED
                )
                self._finish(result, gone, None)

    def on_depth(self, message: object, stamp_ns: int) -> None:
        """A depth image (kept for pairing; converted only when a frame uses it)."""
        if self.depth is not None:
            self.depth.add(message, stamp_ns)

    def on_initial_pose(self, position_xyz: np.ndarray, frame_id: str) -> None:
        """``/initialpose``: the next frame searches around this position (of the map frame);
        a pose in another frame, or not finite, is ignored with a warning."""
        if frame_id and frame_id != self.options.map_frame:
            logger.warning(
                "ignoring an initial pose in frame %r: the map frame is %r",
                frame_id,
                self.options.map_frame,
            )
            return
        position = np.asarray(position_xyz, dtype=np.float64)
        if position.shape != (3,) or not np.isfinite(position).all():
            logger.warning("ignoring an initial pose at %s: not a finite position", position)
            return
        with self._lock:
            self._new_prior, self._relocalize = position, False
        logger.info("initial pose: the next frame searches around %s", np.round(position, 3))

    def request_relocalization(self) -> str:
        """``~/relocalize``: the next frame searches the whole database; says so."""
        with self._lock:
            self._relocalize, self._new_prior = True, None
        return "the next frame searches the whole database"

    def _search_prior(self) -> bool:
        """Apply a pending initial pose or relocalization; whether this frame uses the prior."""
        with self._lock:
            prior, relocalize = self._new_prior, self._relocalize
            self._new_prior, self._relocalize = None, False
        if prior is not None:
            self.localizer.prior_xyz = prior
        if prior is not None or relocalize:  # the robot is elsewhere: nothing to track from
            self.localizer.last_pose = None
        return self.options.use_prior and not relocalize

    def on_lost(self, count: int) -> None:
        """Images the transport lost before this node (ROS 2's message-lost event): counted
        as lost unless the images carry a sequence, whose gaps count them exactly."""
        with self._lock:
            self.lost_reported += count
            if not self._counted_by_sequence:
                self._add_lost(count)

    def _add_lost(self, count: int) -> None:
        self.lost_total += count
        self._lost_since += count

    def _count_gap(self, header: ImageHeader, tag: FrameTag) -> None:
        """Images lost before this one: a gap in the player's ``sent``, else in ``seq``."""
        if tag.sent is not None:
            if not self._counted_by_sequence:
                # DDS's events so far counted what the sequence counts from now on.
                self._add_lost(-self.lost_reported)
                self._counted_by_sequence = True
            if self._last_sent is None:
                self._add_lost(tag.sent)  # the first images the player sent
            elif tag.sent > self._last_sent + 1:
                self._add_lost(tag.sent - self._last_sent - 1)
            # A smaller count is a new player run: count from it.
            self._last_sent = tag.sent
            return
        if header.seq is None:
            return
        self._counted_by_sequence = True
        last = self._last_seq.get(header.publisher)
        if last is not None and header.seq > last + 1:
            self._add_lost(header.seq - last - 1)
        self._last_seq[header.publisher] = header.seq

    def _camera_for(self, image: np.ndarray, source: str) -> Camera:
        """The camera of the frame; a frame of another size than the camera is rejected."""
        if self._info_camera is not None:
            camera, where = self._info_camera, f"the camera of {self.options.camera_info_topic}"
        elif self.options.camera is not None:
            camera, where = self.options.camera, "the camera (--intrinsics or the database's)"
        else:
            camera, where = self.localizer.map.cameras[0], "the database's camera"
        height, width = image.shape[:2]
        if (width, height) != (camera.width, camera.height):
            raise FrameError(
                f"{source}: image is {width}x{height}, but {where} is "
                f"{camera.width}x{camera.height}; every frame must have the camera's size"
            )
        return camera

    # The loop (the caller's thread).

    def spin(
        self,
        stop: threading.Event | None = None,
        idle_exit_s: float | None = None,
        tick: Callable[[], None] | None = None,
        tick_period_s: float = 10.0,
    ) -> None:
        """Localize frames until the node shuts down, ``stop`` is set, or ``idle_exit_s``
        passes without a frame; call ``tick`` every ``tick_period_s`` (statistics).

        With ``options.pipeline`` a thread of its own pairs the next frame with its depth and
        extracts its features while this one is searched and posed (as offline:
        ``pipelining``); frames stay in order, so the poses are those of one at a time.
        """
        stopped = threading.Event()

        def running() -> bool:
            return self.links.running() and not (stop is not None and stop.is_set())

        take: Callable[[], _Prepared | None] = self._take_prepared
        features = None
        if self.options.pipeline:
            handover: queue.Queue[_Prepared] = queue.Queue(maxsize=1)
            features = threading.Thread(
                target=self._prepare_ahead,
                args=(handover, lambda: running() and not stopped.is_set()),
                name="cloudvslam-features",
                daemon=True,
            )
            features.start()
            take = lambda: _get(handover, 0.1)  # noqa: E731
        last_frame = next_tick = time.monotonic()
        next_tick += tick_period_s
        try:
            while running():
                if tick is not None and time.monotonic() >= next_tick:
                    next_tick = time.monotonic() + tick_period_s
                    tick()
                prepared = take()
                if prepared is None:
                    if idle_exit_s is not None and time.monotonic() - last_frame > idle_exit_s:
                        return
                    continue
                last_frame = time.monotonic()
                self._localize(prepared)
        finally:
            stopped.set()
            if features is not None:
                features.join(timeout=10)
                while (left := _get(handover, 0.0)) is not None:  # the node stopped first
                    self._drop(left)

    def _drop(self, prepared: _Prepared) -> None:
        with self._lock:
            self._pending.pop(prepared.delivery.position, None)
            self.dropped_total += 1
            self._dropped_since += 1
        frame = prepared.frame
        result = LocalizationResult(frame.index, frame.timestamp_ns, Status.DROPPED)
        self._finish(result, prepared.taken, None)

    def process(self, delivery: Delivery) -> LocalizationResult:
        """Localize one delivered frame, start to end (one frame at a time)."""
        return self._localize(self._prepare(delivery))

    def _take_prepared(self) -> _Prepared | None:
        delivery = self._slot.take()
        if delivery is None:
            self._waker.wait(0.1)
            return None
        return self._prepare(delivery)

    def _prepare_ahead(self, handover: queue.Queue[_Prepared], running: Callable[[], bool]):
        """The first stage: the newest frame, with its depth and features, handed over once
        the second stage is free (frames arriving meanwhile replace it in the slot: dropped)."""
        while running():
            prepared = self._take_prepared()
            while prepared is not None and running():
                try:
                    handover.put(prepared, timeout=0.1)
                    prepared = None
                except queue.Full:
                    continue

    def _prepare(self, delivery: Delivery) -> _Prepared:
        """The part of a frame that does not depend on the frames before it: its depth and
        its features. The frame stays pending (counted as waiting) until it is localized."""
        with self._lock:
            taken = self._pending[delivery.position]
        frame, pairing = self._with_depth(taken.frame, delivery.arrival, taken.header)
        try:
            features = self.localizer.prepare(frame)
        except Exception as error:  # a bug must not stop the node; the status says what
            logger.exception("frame %s failed", frame.source)
            features = LocalizationResult(frame.index, frame.timestamp_ns, Status.ERROR)
            features.message = f"{type(error).__name__}: {error}"[:500]
        return _Prepared(delivery, taken, frame, pairing, features)

    def _localize(self, prepared: _Prepared) -> LocalizationResult:
        """The second stage, in frame order: search, pose, publish."""
        with self._lock:
            self._pending.pop(prepared.delivery.position, None)
        frame, taken = prepared.frame, prepared.taken
        self._stamps.append(frame.timestamp_ns)
        use_prior = self._search_prior()
        try:
            result = self.localizer.localize_prepared(
                prepared.features, self._deadline_s(), use_prior
            )
        except FrameError as error:  # too small for ORB, and the like: this frame only
            result = LocalizationResult(frame.index, frame.timestamp_ns, Status.ERROR)
            result.message = str(error)[:500]
        except Exception as error:  # a bug must not stop the node; the status says what
            logger.exception("frame %s failed", frame.source)
            result = LocalizationResult(frame.index, frame.timestamp_ns, Status.ERROR)
            result.message = f"{type(error).__name__}: {error}"[:500]
        self.processed += 1
        pairing = prepared.pairing
        if pairing.note and not result.message:
            result.message = pairing.note
        if result.status is Status.OK and result.world_from_cam is not None:
            camera_frame = split_frame_id(taken.header.frame_id).frame
            tf = self.links.publish_localized(
                result.world_from_cam, result.world_covariance, frame.timestamp_ns, camera_frame
            )
        else:
            tf = self.links.publish_unlocalized(frame.timestamp_ns)
        self._finish(result, taken, prepared.delivery.arrival, pairing.outcome, tf)
        if self.on_frame is not None:
            self.on_frame(result, frame)
        return result

    def _with_depth(
        self, frame: Frame, arrival: float, header: ImageHeader
    ) -> tuple[Frame, DepthPairing]:
        """The frame with its depth image (registered into the colour image here, when it is
        the depth camera's own), when depth is subscribed and one pairs."""
        if self.depth is None:
            return frame, DepthPairing(DepthOutcome.OFF)
        registrar = self.registrar
        if registrar is None:
            pairing = self.depth.pair(frame.timestamp_ns, arrival, frame.color_bgr.shape[:2])
        else:
            shape = registrar.expected_shape()
            if shape is None:
                note = f"no depth camera yet (CameraInfo on {registrar.topic}); the RGB pose"
                return frame, DepthPairing(DepthOutcome.NO_EXTRINSIC, note=note)
            pairing = self.depth.pair(frame.timestamp_ns, arrival, shape, "its camera", "")
        if pairing.depth_m is None:
            return frame, pairing
        depth_m = pairing.depth_m
        if registrar is not None:
            color_frame = split_frame_id(header.frame_id).frame
            try:
                depth_m = registrar.register(
                    depth_m, frame.camera, color_frame, pairing.frame_id, frame.timestamp_ns
                )
            except FrameError as error:
                note = f"{error}; the RGB pose"
                return frame, DepthPairing(DepthOutcome.NO_EXTRINSIC, note=note)
        return dataclasses.replace(frame, depth_m=depth_m), pairing

    def _deadline_s(self) -> float | None:
        if self.options.deadline_ms is not None:
            return self.options.deadline_ms / 1e3
        period = None
        if len(self._stamps) >= 2:
            gaps_ns = np.diff(np.array(self._stamps, dtype=np.int64)).astype(np.float64)
            period = float(np.median(gaps_ns)) / 1e9
        # A live image stream is realtime by nature.
        return deadline_for(self.backend.networked, True, period)

    def _finish(
        self,
        result: LocalizationResult,
        taken: _Arrival,
        arrival: float | None,
        depth: DepthOutcome = DepthOutcome.OFF,
        tf: TfOutcome = TfOutcome.NONE,
    ) -> None:
        """Publish the status of a frame and keep its result for the results folder."""
        latency_ms = None if arrival is None else (time.perf_counter() - arrival) * 1e3
        if latency_ms is not None:
            result.timings_ms["end_to_end"] = latency_ms
        with self._lock:
            dropped = 0 if result.status is Status.DROPPED else self._dropped_since
            lost = 0 if result.status is Status.DROPPED else self._lost_since
            if result.status is not Status.DROPPED:
                self._dropped_since = self._lost_since = 0
            totals = (self.dropped_total, self.lost_total, self.malformed_total)
            self.statuses[result.status.value] = self.statuses.get(result.status.value, 0) + 1
            if latency_ms is not None:
                self._latencies.append(latency_ms)
        status = {
            "stamp_ns": result.timestamp_ns,
            "seq": taken.header.seq,
            "frame": taken.position,
            "index": result.frame_index,
            "status": result.status.value,
            "stage": result.stage.value,
            "rounds": result.rounds,
            "best_landmark": result.best_landmark_id,
            "inliers": result.inliers,
            "matches": result.matches,
            "features": result.num_features,
            "partial": result.partial,
            "retries": result.retries,
            "latency_ms": latency_ms,
            "processing_ms": result.timings_ms.get("total"),
            "age_ms": (time.time_ns() - result.timestamp_ns) / 1e6,
            "dropped": dropped,
            "dropped_total": totals[0],
            "lost": lost,
            "lost_total": totals[1],
            "malformed_total": totals[2],
            "depth": depth.value,
            "pose": result.pose_source.value,
            "tf": tf.value,
            "workers": result.workers,
            "message": result.message,
        }
        self.links.publish_status(json.dumps(status))
        # The results folder names the dataset's stamp when the player sent it, so that
        # `cloudvslam evaluate` compares it with the dataset even for `play --stamp now`.
        kept = result
        if taken.dataset_stamp_ns is not None:
            kept = dataclasses.replace(result, timestamp_ns=taken.dataset_stamp_ns)
        with self._lock:
            self.results.append(kept)
        if self.on_result is not None:
            self.on_result(kept)

    # Reports.

    def statistics(self) -> dict:
        """Counts so far and the node's latency over the last frames."""
        with self._lock:
            latencies = np.array(self._latencies) if self._latencies else None
            counts = dict(self.statuses)
            received, dropped, lost, malformed = (
                self.frames_received,
                self.dropped_total,
                self.lost_total,
                self.malformed_total,
            )
            waiting = len(self._pending)
        return {
            "received": received,
            "processed": self.processed,
            "statuses": counts,
            "dropped": dropped,
            "lost": lost,
            "malformed": malformed,
            "waiting": waiting,  # received, not yet localized nor dropped
            "sent": received + lost,  # as far as this node can tell
            "depth_received": None if self.depth is None else self.depth.received,
            "latency_p50_ms": None if latencies is None else float(np.median(latencies)),
            "latency_p95_ms": None if latencies is None else float(np.percentile(latencies, 95)),
        }

    def diagnostics(self, since: dict | None = None) -> tuple[NodeHealth, dict]:
        """The node's health for ``/diagnostics`` against ``since`` (the statistics of the
        previous report): its level, a message and the values; and these statistics, for the
        next report."""
        stats = self.statistics()
        stats["at"] = time.monotonic()
        previous = since or {"received": 0, "dropped": 0, "lost": 0, "at": self._started}
        seconds = max(stats["at"] - previous["at"], 1e-9)
        received = stats["received"] - previous["received"]
        missed = stats["dropped"] - previous["dropped"] + stats["lost"] - previous["lost"]
        level, message = HealthLevel.OK, "localizing"
        if self.backend.workers == 0:
            level, message = HealthLevel.ERROR, "no live search worker"
        elif received == 0:
            level, message = HealthLevel.WARN, f"no image for {seconds:.0f} s"
        elif missed > 0.5 * (received + stats["lost"] - previous["lost"]):
            level, message = HealthLevel.WARN, "more than half the frames not localized"
        latency = "" if stats["latency_p50_ms"] is None else f"{stats['latency_p50_ms']:.1f}"
        values = {
            "map": self.options.map_name,
            "image rate (Hz)": f"{received / seconds:.1f}",
            "images received": str(stats["received"]),
            "localized": str(stats["processed"]),
            "dropped while busy": str(stats["dropped"]),
            "lost before the node": str(stats["lost"]),
            "malformed": str(stats["malformed"]),
            "latency p50 (ms)": latency,
            "live workers": str(self.backend.workers),
        }
        return NodeHealth(level, message, values), stats

    def counts_line(self) -> str:
        """Where every image went: sent = received + lost; received = localized + dropped
        + malformed (+ the one waiting, while the node runs)."""
        stats = self.statistics()
        localized = dict(stats["statuses"])  # a malformed image's status is an error too
        localized.pop(Status.DROPPED.value, None)
        localized[Status.ERROR.value] = localized.get(Status.ERROR.value, 0) - stats["malformed"]
        statuses = ", ".join(
            f"{name} {count}" for name, count in sorted(localized.items()) if count > 0
        )
        waiting = f", {stats['waiting']} waiting" if stats["waiting"] else ""
        return (
            f"{stats['sent']} images sent: {stats['received']} received, {stats['lost']} lost "
            f"before this node; of those received {stats['processed']} localized "
            f"({statuses or 'none'}), {stats['dropped']} dropped while busy, "
            f"{stats['malformed']} malformed{waiting}"
        )

    def statistics_line(self) -> str:
        """``counts_line`` and the node's latency."""
        stats = self.statistics()
        latency = (
            "no frame yet"
            if stats["latency_p50_ms"] is None
            else f"latency p50 {stats['latency_p50_ms']:.1f} ms, p95 "
            f"{stats['latency_p95_ms']:.1f} ms (last {_LATENCY_WINDOW})"
        )
        return f"{self.counts_line()}; {latency}"


def _stub(index: int, header: ImageHeader) -> Frame:
    return Frame(index, header.stamp_ns, np.zeros((1, 1), np.uint8), Camera(1, 1, 1, 1, 0, 0))
