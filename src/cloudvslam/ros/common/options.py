"""The localizer node's options, the image header fields it reads, and its status fields."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cloudvslam.errors import ConfigError
from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC
from cloudvslam.ros.common.map_transform import TfFrames, TfMode
from cloudvslam.types import Camera, CameraRig

STATUS_FIELDS = (
    "stamp_ns",  # header stamp of the image, integer nanoseconds
    "seq",  # header seq of the image (ROS 1, per publisher); null on ROS 2
    "frame",  # images received by this node so far, 0-based
    "index",  # the dataset's frame index when the player sent it, else ``frame``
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
    "dropped",  # frames dropped while busy since the previous status
    "dropped_total",  # ... since the start
    "lost",  # frames lost before this node (transport) since the previous status
    "lost_total",
    "malformed_total",
    "depth",  # paired (the frame had its depth), missing, malformed, or off
    "pose",  # rgbd, pnp or none: the pose the frame got
    "tf",  # published, kept, no_odometry, no_mount, none or off (map_transform.TfOutcome)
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
        camera: Fallback intrinsics: ``--intrinsics`` at the database's image size, else the
            database's camera.
        deadline_ms: Per-frame search deadline; None derives it from the backend and the
            observed frame period (``deadline_for``).
        pipeline: Extract the next frame's features on a thread of their own while this frame
            is searched and posed (``playback.pipeline``; the same poses either way).
        use_prior: False searches every frame as if the robot had just been switched on.
        tf: What to publish on ``/tf`` (``map_transform``): by default ``map -> odom`` once
            the robot's odometry (``odom -> base_link``) is heard on TF.
        tf_frames: The frame ids of the map, odometry, robot and camera (the image header's
            by default), and map -> odom's ``transform_tolerance``.
        path_length: Poses kept in the published path (the newest).
        path_period_s: The path is published at most this often (a pose is published for
            every localized frame; the whole path is not).
        image_qos: ROS 2 only: ``sensor`` (best effort, the sensor-data profile) or
            ``reliable`` subscription of the images.
        depth: Subscribe to ``depth_topic`` when the pose uses depth (the RGB-D pose of
            ``--pose auto``): each colour image is paired with the depth image of the nearest
            stamp within ``depth_slop_ms``, waiting at most ``depth_wait_ms`` after the colour
            image for it; a frame without one gets the RGB pose, and its status says why.
        depth_topic: Depth registered to the colour image (32FC1 metres or 16UC1 millimetres:
            RealSense's ``aligned_depth_to_color``, openni's ``depth_registered``), of the
            colour image's size; the colour camera info is its camera. With
            ``depth_camera_info_topic`` (or ``depth_rig``), the depth camera's own images,
            registered here (``depth_registrar``).
        depth_camera_info_topic: The depth camera's CameraInfo, for unregistered depth (its
            extrinsic from TF); empty: depth is registered to colour.
        depth_rig: A rig file's depth camera and extrinsic, for unregistered depth without
            camera info and TF.
    """

    image_topic: str = COLOR_TOPIC
    compressed: bool = False
    camera_info_topic: str = CAMERA_INFO_TOPIC
    camera: Camera | None = None
    deadline_ms: float | None = None
    pipeline: bool = True  # the next frame's features while this one is searched
    use_prior: bool = True
    tf: TfMode = TfMode.AUTO
    tf_frames: TfFrames = field(default_factory=TfFrames)
    path_length: int = 1000
    path_period_s: float = 1.0
    image_qos: str = "sensor"
    depth: bool = True
    depth_topic: str = DEPTH_TOPIC
    depth_slop_ms: float = 15.0
    depth_wait_ms: float = 20.0
    depth_camera_info_topic: str = ""
    depth_rig: CameraRig | None = None
    map_name: str = ""  # the database's file name, for diagnostics

    def __post_init__(self) -> None:
        if not 1 <= self.path_length <= 1_000_000:
            raise ConfigError(f"--path-length must be within 1..1000000, got {self.path_length}")
        if not (math.isfinite(self.path_period_s) and 0.0 <= self.path_period_s <= 3600.0):
            raise ConfigError(f"--path-period must be within 0..3600 s, got {self.path_period_s!r}")
        for name, limit in (("depth_slop_ms", 1000.0), ("depth_wait_ms", 1000.0)):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= limit):
                flag = "--" + name.replace("_", "-")
                raise ConfigError(f"{flag} must be within 0..{limit:g} ms, got {value!r}")

    @property
    def unregistered_depth(self) -> bool:
        """Whether depth images come from a depth camera of their own."""
        return self.depth and (bool(self.depth_camera_info_topic) or self.depth_rig is not None)

    @property
    def map_frame(self) -> str:
        return self.tf_frames.map_frame

    @property
    def subscribed_topic(self) -> str:
        return f"{self.image_topic}/compressed" if self.compressed else self.image_topic


@dataclass(frozen=True)
class ImageHeader:
    """The header fields of an image message, as the node layer reads them.

    Attributes:
        stamp_ns: ``header.stamp`` in integer nanoseconds.
        frame_id: ``header.frame_id`` (the player's frame info included, see ``messages``).
        seq: ``header.seq`` (ROS 1), None on ROS 2.
        publisher: Who published it (ROS 1 caller id), for ``seq`` gaps.
    """

    stamp_ns: int
    frame_id: str = ""
    seq: int | None = None
    publisher: str = ""
