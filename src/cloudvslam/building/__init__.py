"""Building and extending a landmark database from a sequence: keyframes, poses (ground truth
or the mapper's), landmarks, then the database's writer. Above ``database`` (the store) and
``mapping`` (the poses), so that neither depends on the other.
"""

from cloudvslam.building.build import (
    BuildSummary,
    DatabaseInfo,
    add_to_database,
    build_database,
    describe_database,
    landmark_from_frame,
)

__all__ = [
    "BuildSummary",
    "DatabaseInfo",
    "add_to_database",
    "build_database",
    "describe_database",
    "landmark_from_frame",
]
