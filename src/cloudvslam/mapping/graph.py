"""The records of a map under construction: keyframes and the relative-pose edges between them."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from cloudvslam.mapping.relative import Observation, RelativePose
from cloudvslam.mapping.settings import PoseGraphSettings


class EdgeKind(StrEnum):
    """Where an edge of the pose graph came from."""

    ODOMETRY = "odometry"  # tracking: the new keyframe against its reference keyframe
    LOCAL = "local"  # the new keyframe against a few earlier keyframes
    LOOP = "loop"  # bag-of-words candidate older than the loop window, verified
    RELOCALIZATION = "relocalization"  # a lost frame found again against an earlier keyframe
    GAP = "gap"  # tracking lost for long: a weak guess, for loops to correct


@dataclass
class Keyframe:
    """One keyframe of the map.

    Attributes:
        id: Position in the map's keyframe list.
        observation: Its features and camera-frame points.
        world_from_cam: (4, 4) current estimate (odometry, then optimized).
        session: 0 for keyframes of an existing database, 1 for the run being mapped.
        fixed: Whether the pose is held constant in the optimization (an existing map).
    """

    id: int
    observation: Observation
    world_from_cam: np.ndarray
    session: int = 1
    fixed: bool = False

    @property
    def timestamp_ns(self) -> int:
        return self.observation.timestamp_ns


@dataclass
class Edge:
    """A measured relative pose ``source_from_target`` between two keyframes.

    Attributes:
        kind: Its origin.
        source, target: Keyframe ids.
        source_from_target: (4, 4) measured transform.
        information: (6, 6) inverse covariance for a right perturbation (rotation, translation).
        inliers: PnP inliers behind it (0 for a gap edge).
        depth_pairs: Point pairs of the depth alignment that refined it (0: the PnP fit).
    """

    kind: EdgeKind
    source: int
    target: int
    source_from_target: np.ndarray
    information: np.ndarray
    inliers: int = 0
    depth_pairs: int = 0


def edge_from_pose(
    kind: EdgeKind, source: int, target: int, pose: RelativePose, settings: PoseGraphSettings
) -> Edge:
    """The edge of a verified relative pose of keyframe ``target`` in keyframe ``source``.

    A PnP fit's information is scaled down to ``settings.effective_points`` when that cap is
    set; a depth alignment's is taken as it is (capped by its own settings).
    """
    information = pose.information
    if not pose.depth_pairs and settings.effective_points:
        information = information * min(1.0, settings.effective_points / pose.inliers)
    return Edge(
        kind,
        source,
        target,
        pose.reference_from_query,
        information,
        pose.inliers,
        pose.depth_pairs,
    )
