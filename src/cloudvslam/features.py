"""ORB feature extraction, and the 3D points of keypoints from a depth map."""

from __future__ import annotations

import cv2
import numpy as np

from cloudvslam.config import FeatureSettings
from cloudvslam.errors import FrameError
from cloudvslam.geometry import transform_points
from cloudvslam.types import DESCRIPTOR_BYTES, Camera, Features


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
        self.downscale = downscale
        self._orb = cv2.ORB_create(
            nfeatures=n_features,
            scaleFactor=scale_factor,
            nlevels=n_levels,
            edgeThreshold=edge_threshold,
            patchSize=31,
            fastThreshold=fast_threshold,
        )

    @classmethod
    def from_settings(cls, settings: FeatureSettings) -> FeatureExtractor:
        return cls(**settings.model_dump())

    def extract(self, image: np.ndarray, source: str = "image") -> Features:
        """ORB keypoints and descriptors of a BGR or grey image.

        Args:
            image: (H, W, 3) uint8 BGR or (H, W) uint8 grey.
            source: Name used in error messages.

        Returns:
            Features; empty (0 rows) when the image has no corners.

        Raises:
            FrameError: If the image is not a uint8 image of a usable size.
        """
        if image is None or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
            shape = None if image is None else (image.dtype, image.shape)
            raise FrameError(f"{source}: not a uint8 grey or BGR image ({shape})")
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.ndim == 3 else image
        if self.downscale != 1.0:
            grey = cv2.resize(
                grey, None, fx=self.downscale, fy=self.downscale, interpolation=cv2.INTER_AREA
            )
        keypoints, descriptors = self._orb.detectAndCompute(grey, None)
        if descriptors is None or len(keypoints) == 0:
            return empty_features()
        keypoints_uv = np.array([keypoint.pt for keypoint in keypoints], dtype=np.float32)
        if self.downscale != 1.0:
            # Pixel centres: full-resolution u = (u_small + 0.5) / factor - 0.5.
            keypoints_uv = (keypoints_uv + 0.5) / np.float32(self.downscale) - 0.5
        return Features(keypoints_uv=keypoints_uv, descriptors=np.ascontiguousarray(descriptors))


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
