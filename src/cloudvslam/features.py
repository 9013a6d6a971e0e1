"""ORB feature extraction, keypoint undistortion, and the 3D points of keypoints from depth.

Keypoints are undistorted right after ORB (``extract(..., camera=...)``), so that every later
step (matching, PnP, depth lookup, the pose) works with the pinhole ``fx, fy, cx, cy`` of the
camera: ORB runs on the raw image, whose pixels are where the lens put them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from cloudvslam.config import FeatureSettings
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.geometry import transform_points
from cloudvslam.types import DESCRIPTOR_BYTES, Camera, Features

_MAX_FEATURES = 1_000_000
_MIN_DOWNSCALE = 1e-3  # smaller leaves no image to extract from (and overflows sizes)


def empty_features() -> Features:
    return Features(
        keypoints_uv=np.zeros((0, 2), dtype=np.float32),
        descriptors=np.zeros((0, DESCRIPTOR_BYTES), dtype=np.uint8),
    )


class FeatureExtractor:
    """ORB with fixed settings; one instance per process (OpenCV's detector is reused).

    Args:
        n_features, scale_factor, n_levels, fast_threshold, edge_threshold: ORB parameters.
        downscale: Resize factor applied before extraction (<= 1); keypoints are returned in
            full-resolution pixel coordinates.

    Raises:
        ConfigError: If a setting is out of range (OpenCV would fail or allocate wildly).
    """

    def __init__(
        self,
        n_features: int = 2000,
        scale_factor: float = 1.2,
        n_levels: int = 8,
        fast_threshold: int = 20,
        edge_threshold: int = 31,
        downscale: float = 1.0,
    ) -> None:
        problems = [
            f"{name} {value!r}"
            for name, value, valid in (
                ("n_features", n_features, 0 < n_features <= _MAX_FEATURES),
                ("scale_factor", scale_factor, 1.0 < scale_factor <= 4.0),
                ("n_levels", n_levels, 0 < n_levels <= 32),
                ("fast_threshold", fast_threshold, 0 < fast_threshold < 255),
                ("edge_threshold", edge_threshold, 0 < edge_threshold <= 1000),
                ("downscale", downscale, _MIN_DOWNSCALE <= downscale <= 1.0),
            )
            if not valid
        ]
        if problems:
            raise ConfigError(f"ORB settings out of range: {', '.join(problems)}")
        self.downscale = float(downscale)
        self.scale_factor = float(scale_factor)
        self.n_levels = int(n_levels)
        self._orb = cv2.ORB.create(
            nfeatures=int(n_features),
            scaleFactor=self.scale_factor,
            nlevels=self.n_levels,
            edgeThreshold=int(edge_threshold),
            patchSize=31,
            fastThreshold=int(fast_threshold),
        )

    @classmethod
    def from_settings(cls, settings: FeatureSettings) -> FeatureExtractor:
        return cls(**settings.model_dump())

    def min_image_side(self) -> int:
        """The smallest image side (pixels, before ``downscale``) this ORB can take: every
        pyramid level must keep at least one pixel (OpenCV fails on empty levels)."""
        smallest_level = self.scale_factor ** (self.n_levels - 1)
        return math.ceil(smallest_level / self.downscale)

    def extract(
        self, image: np.ndarray, source: str = "image", camera: Camera | None = None
    ) -> Features:
        """ORB keypoints and descriptors of a BGR, BGRA or grey image.

        Args:
            image: (H, W, 3) uint8 BGR, (H, W, 4) BGRA, (H, W, 1) or (H, W) uint8 grey.
            source: Name used in error messages.
            camera: The image's camera; when it has distortion, keypoints are returned
                undistorted (``undistort_keypoints``).

        Returns:
            Features; empty (0 rows) when the image has no corners.

        Raises:
            FrameError: If the image is not a uint8 image, or is too small for the ORB
                pyramid (any image OpenCV's ORB cannot take); never ``cv2.error``.
        """
        if (
            not isinstance(image, np.ndarray)
            or image.dtype != np.uint8
            or image.ndim not in (2, 3)
            or (image.ndim == 3 and image.shape[2] not in (1, 3, 4))
            or image.size == 0
        ):
            shape = (image.dtype, image.shape) if isinstance(image, np.ndarray) else type(image)
            raise FrameError(f"{source}: not a uint8 grey, BGR or BGRA image ({shape})")
        height, width = image.shape[:2]
        smallest = self.min_image_side()
        if min(height, width) < smallest:
            raise FrameError(
                f"{source}: a {width}x{height} image is too small for ORB with "
                f"{self.n_levels} levels at scale {self.scale_factor:g}"
                + (f" after downscale {self.downscale:g}" if self.downscale != 1.0 else "")
                + f" (needs at least {smallest} pixels on each side)"
            )
        try:
            if image.ndim == 2:
                grey = image
            elif image.shape[2] == 1:
                grey = image[:, :, 0]
            else:
                code = cv2.COLOR_BGR2GRAY if image.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
                grey = cv2.cvtColor(image, code)
            grey = np.ascontiguousarray(grey)
            if self.downscale != 1.0:
                size = (
                    max(1, round(width * self.downscale)),
                    max(1, round(height * self.downscale)),
                )
                grey = cv2.resize(grey, size, interpolation=cv2.INTER_AREA)
            keypoints, descriptors = self._orb.detectAndCompute(grey, None)
        except cv2.error as error:
            message = str(error).strip().splitlines()[-1] if str(error).strip() else "cv2.error"
            raise FrameError(
                f"{source}: OpenCV's ORB cannot take this {width}x{height} image ({message})"
            ) from None
        if descriptors is None or len(keypoints) == 0:
            return empty_features()
        keypoints_uv = np.asarray(cv2.KeyPoint.convert(keypoints), dtype=np.float32).reshape(-1, 2)
        if self.downscale != 1.0:
            # Pixel centres: full-resolution u = (u_small + 0.5) / factor - 0.5.
            keypoints_uv = (keypoints_uv + 0.5) / np.float32(self.downscale) - np.float32(0.5)
        if camera is not None and camera.has_distortion:
            keypoints_uv = undistort_keypoints(keypoints_uv, camera)
        return Features(keypoints_uv=keypoints_uv, descriptors=np.ascontiguousarray(descriptors))


# Fixed-point iterations of OpenCV's undistortion: the default 5 leave ~0.1 px at the corners
# of a Kinect image (k1 ~ -0.13); 20 converge to well below 1e-3 px.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)


def _undistort_points(points: np.ndarray, matrix: np.ndarray, distortion: np.ndarray) -> np.ndarray:
    # OpenCV 4 names the variant with a termination criterion undistortPointsIter; OpenCV 5
    # gives undistortPoints the criterion instead (and drops the other name).
    if int(cv2.__version__.split(".")[0]) < 5:
        # The OpenCV 5 stubs (the installed ones) lack the OpenCV 4 name; unused on OpenCV 4.
        return cv2.undistortPointsIter(  # type: ignore[attr-defined,unused-ignore]
            points, matrix, distortion, None, matrix, _UNDISTORT_CRITERIA
        )
    return cv2.undistortPoints(points, matrix, distortion, None, None, matrix, _UNDISTORT_CRITERIA)


def undistort_keypoints(keypoints_uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Raw-image pixel coordinates to the pinhole image of the same ``fx, fy, cx, cy``.

    Inverts OpenCV's distortion model (``cv2.undistortPoints`` iterated to convergence, the new
    camera matrix being the camera's own), so that a point at normalised coordinates ``x`` lands at
    ``K x``.

    Args:
        keypoints_uv: (N, 2) pixel coordinates in the raw (distorted) image.
        camera: The camera with its distortion.

    Returns:
        (N, 2) float32 undistorted pixel coordinates.
    """
    if not camera.has_distortion or not len(keypoints_uv):
        return np.asarray(keypoints_uv, dtype=np.float32)
    matrix = camera.matrix()
    points = np.asarray(keypoints_uv, dtype=np.float64).reshape(-1, 1, 2)
    undistorted = _undistort_points(points, matrix, camera.distortion)
    return undistorted.reshape(-1, 2).astype(np.float32)


def distort_points(points_uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Pinhole pixel coordinates to where the lens puts them in the raw image (the forward
    model, the inverse of ``undistort_keypoints``): OpenCV's model (k1, k2, p1, p2, k3, as
    ``cv2.projectPoints``), written out in numpy, which takes a fifth of projectPoints' time
    for a frame's 2,000 keypoints (the viewer draws them so on every raw image).

    Args:
        points_uv: (N, 2) pixel coordinates in the undistorted image.

    Returns:
        (N, 2) float64 raw-image pixel coordinates.
    """
    points = np.asarray(points_uv, dtype=np.float64).reshape(-1, 2)
    if not camera.has_distortion or not len(points):
        return points.copy()
    x = (points[:, 0] - camera.cx) / camera.fx
    y = (points[:, 1] - camera.cy) / camera.fy
    xy, r2 = x * y, x * x + y * y
    radial = 1.0 + r2 * (camera.k1 + r2 * (camera.k2 + r2 * camera.k3))
    x_raw = x * radial + 2.0 * camera.p1 * xy + camera.p2 * (r2 + 2.0 * x * x)
    y_raw = y * radial + camera.p1 * (r2 + 2.0 * y * y) + 2.0 * camera.p2 * xy
    return np.column_stack([camera.fx * x_raw + camera.cx, camera.fy * y_raw + camera.cy])


def points_from_depth(
    keypoints_uv: np.ndarray,
    depth_m: np.ndarray,
    camera: Camera,
    world_from_cam: np.ndarray,
    min_depth_m: float = 0.1,
    max_depth_m: float = 10.0,
) -> np.ndarray:
    """World coordinates of keypoints, from the depth at their nearest pixel.

    Args:
        keypoints_uv: (N, 2) pixel coordinates in the colour image.
        depth_m: (H, W) depth in metres, NaN or 0 where invalid; if its size differs from the
            camera's, coordinates are scaled to it.
        camera: Colour camera.
        world_from_cam: (4, 4) pose of the camera.

    Returns:
        (N, 3) float32 world points, rows of NaN where the depth is invalid or out of range.
    """
    height, width = depth_m.shape
    scale_u, scale_v = width / camera.width, height / camera.height
    columns = np.clip(
        np.round((keypoints_uv[:, 0] + 0.5) * scale_u - 0.5).astype(int), 0, width - 1
    )
    rows = np.clip(np.round((keypoints_uv[:, 1] + 0.5) * scale_v - 0.5).astype(int), 0, height - 1)
    depth = depth_m[rows, columns].astype(np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth >= max(min_depth_m, 1e-6)) & (depth <= max_depth_m)
    points_cam = np.stack(
        [
            (keypoints_uv[:, 0] - camera.cx) / camera.fx * depth,
            (keypoints_uv[:, 1] - camera.cy) / camera.fy * depth,
            depth,
        ],
        axis=1,
    )
    points_world = transform_points(world_from_cam, points_cam).astype(np.float32)
    points_world[~valid] = np.nan
    return points_world
