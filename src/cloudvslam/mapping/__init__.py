"""Poses without ground truth: visual odometry, loop closure and pose-graph optimization."""

from cloudvslam.mapping.mapper import (
    MappingProgress,
    MappingSummary,
    MapResult,
    PriorMap,
    landmarks_of,
    map_sequence,
    prior_map_of,
)
from cloudvslam.mapping.settings import MappingSettings

__all__ = [
    "MapResult",
    "MappingProgress",
    "MappingSettings",
    "MappingSummary",
    "PriorMap",
    "landmarks_of",
    "map_sequence",
    "prior_map_of",
]
