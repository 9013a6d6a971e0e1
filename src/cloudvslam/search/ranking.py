"""Ranking candidates: the one place that decides which landmark wins.

Workers rank their task's candidates with the same rule the master uses for a round and for a
frame, so a part's top-k is exactly the best k of what it verified, and the frame's winner does
not depend on which worker ran which part or in which order the answers came back.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from cloudvslam.geometry import pose_errors
from cloudvslam.types import Candidate


def rank(candidates: Iterable[Candidate]) -> list[Candidate]:
    """Candidates best first: most inliers, then most matches, then the lowest landmark id."""
    return sorted(candidates, key=Candidate.rank_key)


def accepted(ranked: Sequence[Candidate], min_inliers: int) -> Candidate | None:
    """The best of ``ranked`` (best first) if it has at least ``min_inliers`` inliers."""
    if ranked and ranked[0].inliers >= min_inliers:
        return ranked[0]
    return None


@dataclass(frozen=True)
class AmbiguityTest:
    """A ratio test between places (Lowe's idea applied to landmarks).

    When a candidate whose pose disagrees with the best one scores nearly as well (repeated
    posters, screens), the frame is ambiguous and reported lost rather than guessed.

    Attributes:
        ratio: A rival needs at least this share of the best candidate's inliers; 0 disables.
        distance_m: Poses further apart than this disagree.
        angle_deg: Poses turned more than this disagree.
    """

    ratio: float
    distance_m: float
    angle_deg: float

    def rival(
        self, ranked: Sequence[Candidate], pose_of: Callable[[Candidate], np.ndarray]
    ) -> Candidate | None:
        """The strongest candidate of ``ranked`` (best first) that scores at least ``ratio``
        of the best but puts the camera elsewhere, or None.

        Args:
            ranked: Candidates, best first; the first is the accepted one.
            pose_of: The ``world_from_cam`` a candidate implies.
        """
        if self.ratio <= 0 or len(ranked) < 2:
            return None
        best = ranked[0]
        best_pose = pose_of(best)
        for other in ranked[1:]:
            if other.inliers < self.ratio * best.inliers:
                break  # ranked by inliers: no later candidate scores enough either
            distance, angle = pose_errors(pose_of(other), best_pose)
            if distance > self.distance_m or angle > self.angle_deg:
                return other
        return None
