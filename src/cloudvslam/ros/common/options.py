"""The localizer node's options, the image header fields it reads, and its status fields."""

from __future__ import annotations

from dataclasses import dataclass

from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC
from cloudvslam.types import Camera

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
        camera: Fallback intrinsics: ``--intrinsics`` at the database's image size, else the
            database's camera.
        deadline_ms: Per-frame search deadline; None derives it from the backend and the
            observed frame period (``deadline_for``).
        use_prior: False searches every frame as if the robot had just been switched on.
        publish_tf: Also publish TF ``map_frame -> camera_frame``.
        max_path: Poses kept in the published path.
        image_qos: ROS 2 only: ``sensor`` (best effort, the sensor-data profile) or
            ``reliable`` subscription of the images.
    """

    image_topic: str = COLOR_TOPIC
    compressed: bool = False
    camera_info_topic: str = CAMERA_INFO_TOPIC
    camera: Camera | None = None
    deadline_ms: float | None = None
    use_prior: bool = True
    publish_tf: bool = False
    map_frame: str = "map"
    camera_frame: str = "camera"
    max_path: int = 100_000
    image_qos: str = "sensor"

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
