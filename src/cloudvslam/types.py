"""The records that flow through the system, from a camera frame to a localization result.

Conventions: transforms name their direction (``world_from_cam`` maps camera coordinates to
world coordinates, OpenCV camera axes: x right, y down, z forward); timestamps are integer
nanoseconds; descriptors are ORB's 256 bits as ``uint8`` rows of 32 bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np

PhaseProgress = Callable[[str, int, int], None]
"""Progress of long work in phases (building, indexing): called with (phase, done, total)."""

DESCRIPTOR_BYTES = 32


@dataclass(frozen=True)
class Camera:
    """A pinhole camera, with the lens distortion of its raw images.

    Distortion follows OpenCV's model (Brown-Conrady: radial ``k1``, ``k2``, ``k3`` and
    tangential ``p1``, ``p2`` on normalised coordinates; the order of OpenCV's
    ``distCoeffs``), all 0 by default. It describes the raw images only: keypoints are
    undistorted right after ORB (``features.undistort_keypoints``) and depth is registered to
    the undistorted image, so everything downstream is the pinhole ``fx, fy, cx, cy``.

    Attributes:
        width: Image width in pixels.
        height: Image height in pixels.
        fx, fy: Focal lengths in pixels.
        cx, cy: Principal point in pixels.
        k1, k2, p1, p2, k3: Distortion coefficients (dimensionless).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def matrix(self) -> np.ndarray:
        """The 3x3 intrinsic matrix K as float64."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    @property
    def distortion(self) -> np.ndarray:
        """(5,) float64 ``k1, k2, p1, p2, k3``, OpenCV's ``distCoeffs``."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return any(value != 0.0 for value in (self.k1, self.k2, self.p1, self.p2, self.k3))

    def pinhole(self) -> Camera:
        """The same intrinsics without distortion (the camera of undistorted images)."""
        return Camera(self.width, self.height, self.fx, self.fy, self.cx, self.cy)

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor`` (pixel centres kept; distortion,
        a function of normalised coordinates, is unchanged)."""
        return Camera(
            width=round(self.width * factor),
            height=round(self.height * factor),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            k1=self.k1,
            k2=self.k2,
            p1=self.p1,
            p2=self.p2,
            k3=self.k3,
        )


POSES_OF = ("color", "depth")
RIG_TOLERANCE = 1e-9


def _cameras_agree(first: Camera, second: Camera, tolerance: float) -> bool:
    """The same image size, and every intrinsic and distortion coefficient within
    ``tolerance`` (relative, and absolute for coefficients near zero)."""
    names = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
    return (first.width, first.height) == (second.width, second.height) and all(
        np.isclose(getattr(first, name), getattr(second, name), rtol=tolerance, atol=tolerance)
        for name in names
    )


def _inverse_rigid(pose: np.ndarray) -> np.ndarray:
    rotation, translation = pose[:3, :3], pose[:3, 3]
    inverse = np.eye(4)
    inverse[:3, :3] = rotation.T
    inverse[:3, 3] = -rotation.T @ translation
    return inverse


@dataclass(frozen=True, eq=False)
class CameraRig:
    """The cameras of an RGB-D sensor, and which of them a dataset's poses describe.

    A registered sensor (TUM, a synthetic scene, a bag with registered depth) is one camera:
    ``depth`` None and ``color_from_depth`` None (identity). A Kinect v1 as recorded in
    7-Scenes has a depth camera of its own beside the colour camera, and its published poses
    are the depth camera's. Inside cloudvslam every pose is the colour camera's
    (``color_pose``); files take the dataset's own convention (``dataset_pose``).

    ``depth`` None means the depth images are already registered to the colour images;
    otherwise they are registered with ``depth`` and ``color_from_depth``
    (``registration.DepthRegistration``).

    Attributes:
        color: The colour camera (the images ORB runs on).
        depth: The depth camera, when the depth images are not registered to colour.
        color_from_depth: (4, 4) float64 transform from depth to colour camera coordinates,
            or None for identity.
        poses_of: ``color`` or ``depth``: which camera the dataset's poses describe.

    Raises:
        ValueError: If ``poses_of`` is unknown or ``color_from_depth`` is not a finite rigid
            (4, 4) transform.
    """

    color: Camera
    depth: Camera | None = None
    color_from_depth: np.ndarray | None = None
    poses_of: str = "color"

    def __post_init__(self) -> None:
        if self.poses_of not in POSES_OF:
            raise ValueError(f"poses_of {self.poses_of!r} is not one of {', '.join(POSES_OF)}")
        if self.color_from_depth is not None:
            transform = np.array(self.color_from_depth, dtype=np.float64)
            rotation = transform[:3, :3] if transform.shape == (4, 4) else None
            if (
                rotation is None
                or not np.all(np.isfinite(transform))
                or np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-6
                or abs(np.linalg.det(rotation) - 1.0) > 1e-6
                or not np.allclose(transform[3], [0.0, 0.0, 0.0, 1.0])
            ):
                raise ValueError(
                    f"color_from_depth must be a finite rigid (4, 4) transform, got {transform}"
                )
            transform.setflags(write=False)
            object.__setattr__(self, "color_from_depth", transform)

    @classmethod
    def registered(cls, camera: Camera) -> CameraRig:
        """One camera whose depth (if any) is registered to it, poses of that camera."""
        return cls(camera)

    @property
    def is_registered(self) -> bool:
        """Whether depth images are registered to colour as they are read (nothing to do)."""
        return self.depth is None

    @property
    def identity_convention(self) -> bool:
        """Whether the dataset's poses are the colour camera's (no conversion)."""
        return self.poses_of == "color" or self.color_from_depth is None

    def with_color(self, camera: Camera) -> CameraRig:
        """This rig with another colour camera (an ``--intrinsics`` override)."""
        return CameraRig(camera, self.depth, self.color_from_depth, self.poses_of)

    def _depth_from_color(self) -> np.ndarray:
        if self.color_from_depth is None:
            return np.eye(4)
        return _inverse_rigid(self.color_from_depth)

    def color_pose(self, world_from_dataset_camera: np.ndarray) -> np.ndarray:
        """``world_from_color`` of a pose (4, 4), or a stack (N, 4, 4), in the dataset's
        convention."""
        if self.identity_convention:
            return world_from_dataset_camera
        return world_from_dataset_camera @ self._depth_from_color()

    def dataset_pose(self, world_from_color: np.ndarray) -> np.ndarray:
        """A colour-camera pose (4, 4), or a stack (N, 4, 4), in the dataset's convention (what
        its ground truth describes)."""
        if self.identity_convention:
            return world_from_color
        return world_from_color @ self.color_from_depth

    def agrees_with(self, other: CameraRig, tolerance: float = RIG_TOLERANCE) -> bool:
        """Whether ``other`` is the same sensor up to ``tolerance`` (relative, on every
        intrinsic and transform entry): a rig read back from a file against the dataset's
        may differ in the last bits (``==`` is exact)."""
        return (
            self.poses_of == other.poses_of
            and _cameras_agree(self.color, other.color, tolerance)
            and (
                _cameras_agree(self.depth, other.depth, tolerance)
                if self.depth is not None and other.depth is not None
                else self.depth is other.depth
            )
            and np.allclose(
                self._color_from_depth_or_identity(),
                other._color_from_depth_or_identity(),
                rtol=tolerance,
                atol=tolerance,
            )
        )

    def _color_from_depth_or_identity(self) -> np.ndarray:
        return np.eye(4) if self.color_from_depth is None else self.color_from_depth

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, CameraRig):
            return NotImplemented
        transforms_equal = (self.color_from_depth is None and other.color_from_depth is None) or (
            self.color_from_depth is not None
            and other.color_from_depth is not None
            and np.array_equal(self.color_from_depth, other.color_from_depth)
        )
        return (
            self.color == other.color
            and self.depth == other.depth
            and self.poses_of == other.poses_of
            and transforms_equal
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass
class Frame:
    """One camera frame of a sequence.

    Attributes:
        index: Position of the frame in its sequence (0-based, before any selection).
        timestamp_ns: Capture time in integer nanoseconds.
        color_bgr: Colour image, (H, W, 3) uint8 in OpenCV's BGR order.
        camera: The colour camera (with the distortion of ``color_bgr``).
        depth_m: Depth registered to the undistorted colour image (the pinhole of
            ``camera``), (H, W) float32 metres; NaN where invalid. None when the sequence
            has no depth (or it was not requested).
        world_from_cam: Ground-truth pose (4, 4) float64 of the colour camera (converted
            from the dataset's convention through its ``CameraRig``), or None.
        source: Where the frame came from (file name), for error messages.
        color_jpeg: The colour image as the camera delivered it, when it delivers JPEG (a
            robot can send these bytes as they are), else None.
    """

    index: int
    timestamp_ns: int
    color_bgr: np.ndarray
    camera: Camera
    depth_m: np.ndarray | None = None
    world_from_cam: np.ndarray | None = None
    source: str = ""
    color_jpeg: bytes | None = field(default=None, repr=False)


@dataclass
class Features:
    """ORB features of one image.

    Attributes:
        keypoints_uv: (N, 2) float32 pixel coordinates in the full-resolution image.
        descriptors: (N, 32) uint8 ORB descriptors.
    """

    keypoints_uv: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


@dataclass
class Landmark:
    """A keyframe of the first pass: its pose, camera and features.

    Attributes:
        id: Landmark id in the database.
        timestamp_ns: Capture time of the keyframe.
        world_from_cam: (4, 4) float64 pose of the keyframe's colour camera.
        camera: Intrinsics of the keyframe.
        features: Keypoints and descriptors.
        points_world: (N, 3) float32 world coordinates of each keypoint from depth; rows of
            NaN where the depth was invalid. None when the sequence had no depth.
    """

    id: int
    timestamp_ns: int
    world_from_cam: np.ndarray
    camera: Camera
    features: Features
    points_world: np.ndarray | None = None

    @property
    def position_xyz(self) -> np.ndarray:
        return self.world_from_cam[:3, 3]


@dataclass
class QueryFeatures:
    """What the master sends to the workers for one frame: features, not the image.

    Attributes:
        frame_index: Index of the frame in its sequence.
        timestamp_ns: Capture time.
        camera: The colour camera; ``features`` are undistorted (its pinhole).
        features: ORB keypoints and descriptors.
        keypoint_depth_m: (N,) float64 depth of each keypoint from the frame's registered
            depth (metres, NaN where there is none), or None for a colour-only query. A robot
            can send these instead of its depth image.
    """

    frame_index: int
    timestamp_ns: int
    camera: Camera
    features: Features
    keypoint_depth_m: np.ndarray | None = field(default=None, repr=False)


@dataclass
class Candidate:
    """A verified match of the query against one landmark, as returned by a search task.

    Attributes:
        landmark_id: The landmark matched.
        inliers: Matches consistent with the geometric model (0 when verification failed).
        matches: Descriptor matches that passed the ratio test.
        query_indices: (K,) int32 query keypoint index of each inlier.
        landmark_indices: (K,) int32 landmark keypoint index of each inlier.
        cam_from_world: (4, 4) pose from PnP when verification used 3D points, else None.
    """

    landmark_id: int
    inliers: int
    matches: int
    query_indices: np.ndarray = field(repr=False)
    landmark_indices: np.ndarray = field(repr=False)
    cam_from_world: np.ndarray | None = field(default=None, repr=False)

    def rank_key(self) -> tuple[int, int, int]:
        """Sort key: most inliers first, then most matches, then the lowest id (deterministic)."""
        return (-self.inliers, -self.matches, self.landmark_id)


@dataclass(frozen=True)
class SearchTask:
    """One part of a search round: the landmarks one worker matches the query against."""

    part: int
    landmark_ids: tuple[int, ...]


@dataclass
class TaskResult:
    """What a worker returns for one task.

    Attributes:
        part: The task's part number.
        candidates: The task's top-k candidates, best first.
        worker: Label of the worker that ran it (e.g. ``process-3``).
        node: Host or node id of that worker.
        matching_ms, verification_ms: Time spent in each step on the worker.
        landmarks_searched: Landmarks actually matched.
        error: Why the task failed, or None.
        retries: How many times it was re-sent to another worker.
        pairs: Query-landmark descriptor pairs whose distance was computed (the matching
            work: every pair for brute force, those sharing a vocabulary node otherwise).
    """

    part: int
    candidates: list[Candidate]
    worker: str = ""
    node: str = ""
    matching_ms: float = 0.0
    verification_ms: float = 0.0
    landmarks_searched: int = 0
    error: str | None = None
    retries: int = 0
    pairs: int = 0


# Per-frame processing stages timed in ``LocalizationResult.timings_ms`` (milliseconds).
# ``matching`` and ``verification`` are summed over a frame's tasks (CPU time on the workers);
# ``search`` is the wall time of the search rounds at the master.
TIMING_STAGES = (
    "features",
    "planning",
    "retrieval",
    "search",
    "matching",
    "verification",
    "pose",
    "total",
)


class Stage(StrEnum):
    """How far the search went for a frame."""

    NEIGHBOURHOOD = "neighbourhood"
    EXPANDED = "expanded"
    FULL = "full"
    LOCAL_MAP = "local_map"  # no round placed it; tracked against the local map after them
    NONE = "none"


class Status(StrEnum):
    """The outcome of one frame."""

    OK = "ok"
    LOST = "lost"
    NO_FEATURES = "no_features"
    ERROR = "error"
    DROPPED = "dropped"


class PoseSource(StrEnum):
    """Where a frame's pose came from: PnP on the map's points, PnP and the query's own depth
    (``rgbd``), or the best landmark's pose (the paper's output)."""

    PNP = "pnp"
    RGBD = "rgbd"
    LANDMARK = "landmark"
    NONE = "none"


# The order of a ``world_covariance``: ROS's PoseWithCovariance (x, y, z, then the rotation
# about the fixed X, Y and Z axes).
COVARIANCE_AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclass
class LocalizationResult:
    """The outcome of one frame, as written to the per-frame log."""

    frame_index: int
    timestamp_ns: int
    status: Status
    stage: Stage = Stage.NONE
    rounds: int = 0
    landmarks_searched: int = 0
    best_landmark_id: int | None = None
    inliers: int = 0
    matches: int = 0
    num_features: int = 0
    world_from_cam: np.ndarray | None = field(default=None, repr=False)
    pose_source: PoseSource = PoseSource.NONE
    timings_ms: dict[str, float] = field(default_factory=dict)
    partial: bool = False
    retries: int = 0
    workers: str = ""
    message: str = ""
    descriptor_pairs: int = 0  # matching work, over the frame's tasks (TaskResult.pairs)
    # (6, 6) float64 covariance of world_from_cam in ROS's PoseWithCovariance convention:
    # (x, y, z, rx, ry, rz), metres and radians, world frame, R_true = Exp(d_theta) R
    # (pose.EstimatedPose); None without a 6-DoF pose.
    world_covariance: np.ndarray | None = field(default=None, repr=False)

    @property
    def localized(self) -> bool:
        return self.status is Status.OK
