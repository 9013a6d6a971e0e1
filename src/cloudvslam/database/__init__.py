"""The landmark database: SQLite store, in-memory map for workers, and building from a sequence."""

from cloudvslam.database.build import BuildSummary, DatabaseInfo, build_database, describe_database
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.database.store import DatabaseWriter, LandmarkDatabase

__all__ = [
    "BuildSummary",
    "DatabaseInfo",
    "DatabaseWriter",
    "LandmarkDatabase",
    "LandmarkMap",
    "build_database",
    "describe_database",
]
