"""Tracking against the local map: a frame the search could not place is matched against the
3D points of the keyframes around its last pose at once (ORB-SLAM's localization mode, which
tracks the local map rather than one keyframe).

The search places a frame only when one keyframe alone gives it ``search.min_inliers``
inliers; off the mapped path no keyframe may, while together the keyframes around it see most
of the view. When the search finds no candidate, and the frame's last pose is recent
(``tracking.max_gap_s``), the tracker:

1. takes the ``tracking.keyframes`` landmarks nearest the last pose's position (those with 3D
   points), and pools their points;
2. projects them into the view from the last pose and matches each to the closest-descriptor
   query keypoint within ``tracking.radius_px`` of its projection (``GuidedMatcher``; a query
   keypoint is used once);
3. runs RANSAC PnP on all those correspondences at once (the verification's solver and
   threshold).

The pooled answer is accepted with ``tracking.min_inliers`` inliers that cover
``verify.min_inlier_cells`` cells of the image. Matches by projection have no ratio test, so
they need more support than a keyframe's ratio-tested ones (``search.min_inliers``). The
inliers become one candidate per contributing keyframe (those with at least 6, most inliers
first), all with the pooled PnP pose, and the pose stage refines them as it refines the
search's candidates (guided matching over their points, then the query's depth). The
candidates share one pose, so the ambiguity test, which compares candidates' poses, does not
apply to them.

Tracking runs at the master after the search's rounds, on the map it holds, so every backend
gives the same answer.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloudvslam.config import TrackingSettings, VerifySettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.geometry import invert_pose
from cloudvslam.matching import GuidedMatcher, Matches, covered_cells, verify_pnp
from cloudvslam.search.ranking import rank
from cloudvslam.types import Candidate, QueryFeatures

MIN_KEYFRAME_INLIERS = 6
"""A keyframe joins the tracked candidates with at least this many of the pooled inliers."""


@dataclass(frozen=True)
class LocalMap:
    """The pooled 3D points of some landmarks.

    Attributes:
        rows: (L,) landmark rows of the map, nearest first.
        points_world: (P, 3) float64 points with depth, of those landmarks.
        words: (P, 4) uint64 their descriptors.
        owners: (P,) int64 the map row of each point's landmark.
        indices: (P,) int64 each point's keypoint index within its landmark.
    """

    rows: np.ndarray
    points_world: np.ndarray
    words: np.ndarray
    owners: np.ndarray
    indices: np.ndarray

    @classmethod
    def around(cls, landmark_map: LandmarkMap, position_xyz: np.ndarray, count: int) -> LocalMap:
        """The points of the ``count`` landmarks with 3D points nearest ``position_xyz``."""
        with_points = np.flatnonzero(landmark_map.has_points)
        distances = np.linalg.norm(landmark_map.positions_xyz[with_points] - position_xyz, axis=1)
        rows = with_points[np.argsort(distances, kind="stable")[:count]]
        offsets = landmark_map.offsets
        global_rows = np.concatenate(
            [np.arange(offsets[row], offsets[row + 1]) for row in rows] or [np.zeros(0, int)]
        ).astype(np.int64)
        owners = np.repeat(rows, offsets[rows + 1] - offsets[rows]).astype(np.int64)
        points = landmark_map.points_world[global_rows]
        valid = np.isfinite(points[:, 0])
        global_rows, owners = global_rows[valid], owners[valid]
        descriptors = np.ascontiguousarray(landmark_map.descriptors[global_rows])
        return cls(
            rows=rows,
            points_world=points[valid].astype(np.float64),
            words=descriptors.view(np.uint64).reshape(len(global_rows), -1),
            owners=owners,
            indices=global_rows - offsets[owners],
        )


class LocalMapTracker:
    """Places a frame the search could not, from its last pose (see the module docstring).

    Args:
        landmark_map: The map.
        settings: How many keyframes, the search radius, the inliers needed.
        verify: The verification's RANSAC settings and image coverage rule.
        max_distance: Largest Hamming distance of a match (``match.max_distance``).
    """

    def __init__(
        self,
        landmark_map: LandmarkMap,
        settings: TrackingSettings,
        verify: VerifySettings,
        max_distance: int,
    ) -> None:
        self.map = landmark_map
        self.settings = settings
        self.verify = verify
        self.max_distance = max_distance

    def track(self, query: QueryFeatures, world_from_cam: np.ndarray) -> list[Candidate]:
        """The frame's candidates from the local map around ``world_from_cam`` (its last
        pose), best first; empty when the pooled pose is not accepted."""
        local = LocalMap.around(self.map, world_from_cam[:3, 3], self.settings.keyframes)
        if not len(local.points_world):
            return []
        matcher = GuidedMatcher(query.features, query.camera, local.points_world, local.words)
        point_rows, query_rows = matcher.match(
            invert_pose(world_from_cam), self.settings.radius_px, self.max_distance
        )
        if len(point_rows) < self.settings.min_inliers:
            return []
        verify = self.verify
        matches = Matches(
            query_indices=query_rows.astype(np.int32),
            landmark_indices=point_rows.astype(np.int32),
            distances=np.zeros(len(point_rows), dtype=np.int32),
        )
        verification = verify_pnp(
            query.features.keypoints_uv,
            local.points_world,
            matches,
            query.camera,
            verify.reprojection_px,
            verify.iterations,
            verify.confidence,
            self.settings.min_inliers,
            verify.pnp_solver,
        )
        inliers = verification.inliers
        if verification.cam_from_world is None or inliers.sum() < self.settings.min_inliers:
            return []
        inlier_uv = query.features.keypoints_uv[query_rows[inliers]]
        if covered_cells(inlier_uv, query.camera) < verify.min_inlier_cells:
            return []
        return self._candidates(
            local, point_rows[inliers], query_rows[inliers], verification.cam_from_world
        )

    def _candidates(
        self,
        local: LocalMap,
        point_rows: np.ndarray,
        query_rows: np.ndarray,
        cam_from_world: np.ndarray,
    ) -> list[Candidate]:
        """One candidate per keyframe with at least ``MIN_KEYFRAME_INLIERS`` of the pooled
        inliers, most inliers first (then the lowest id)."""
        owners = local.owners[point_rows]
        candidates = []
        for row in local.rows:
            mine = owners == row
            count = int(mine.sum())
            if count < MIN_KEYFRAME_INLIERS:
                continue
            candidates.append(
                Candidate(
                    landmark_id=int(self.map.ids[row]),
                    inliers=count,
                    matches=count,
                    query_indices=query_rows[mine].astype(np.int32),
                    landmark_indices=local.indices[point_rows[mine]].astype(np.int32),
                    cam_from_world=cam_from_world,
                )
            )
        return rank(candidates)
