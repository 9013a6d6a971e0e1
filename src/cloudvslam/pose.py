"""From the ranked candidates of a frame to its pose: the 6-DoF PnP pose refined by guided
matching, or the best landmark's own pose (the paper's output)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cloudvslam.config import PoseSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import invert_pose
from cloudvslam.matching import refine_pose
from cloudvslam.types import Candidate, PoseSource, QueryFeatures


def resolve_pose_mode(mode: str, landmark_map: LandmarkMap) -> PoseSource:
    """``auto`` is PnP where the landmarks have 3D points, else the landmark pose.

    Raises:
        ConfigError: If PnP is asked for but no landmark has 3D points.
    """
    has_points = bool(np.any(landmark_map.has_points))
    if mode == "auto":
        return PoseSource.PNP if has_points else PoseSource.LANDMARK
    if mode == "pnp" and not has_points:
        raise ConfigError("--pose pnp needs landmarks with 3D points; this database has no depth")
    return PoseSource(mode)


class PoseEstimator:
    """Turns a frame's ranked candidates into ``world_from_cam``.

    Args:
        landmark_map: The map (poses and 3D points of the landmarks).
        mode: ``pnp`` or ``landmark`` (see ``resolve_pose_mode``).
        settings: Guided-matching refinement.
        reprojection_px: Inlier threshold of the refinement (the verification's).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        mode: PoseSource,
        settings: PoseSettings,
        reprojection_px: float,
    ) -> None:
        self.map = landmark_map
        self.mode = mode
        self.settings = settings
        self.reprojection_px = reprojection_px

    def candidate_pose(self, candidate: Candidate) -> np.ndarray:
        """``world_from_cam`` a candidate implies: its PnP pose, else its landmark's pose."""
        if candidate.cam_from_world is not None:
            return invert_pose(candidate.cam_from_world)
        return self.map.landmark(candidate.landmark_id).world_from_cam

    def estimate(
        self, query: QueryFeatures, ranked: Sequence[Candidate]
    ) -> tuple[np.ndarray, PoseSource]:
        """The pose of the query from its accepted candidates (best first)."""
        best = ranked[0]
        landmark = self.map.landmark(best.landmark_id)
        if (
            self.mode is PoseSource.LANDMARK
            or best.cam_from_world is None
            or landmark.points_world is None
        ):
            return landmark.world_from_cam.copy(), PoseSource.LANDMARK
        helpers = [
            self.map.landmark(candidate.landmark_id)
            for candidate in ranked[: self.settings.refine_landmarks]
        ]
        estimate = refine_pose(
            query.features,
            query.camera,
            best.cam_from_world,
            landmark.points_world[best.landmark_indices].astype(np.float64),
            query.features.keypoints_uv[best.query_indices].astype(np.float64),
            [helper for helper in helpers if helper.points_world is not None],
            self.reprojection_px,
            self.settings.guided_radius_px,
            self.settings.guided_max_distance,
            self.settings.refine_iterations,
        )
        return estimate.world_from_cam, PoseSource.PNP
