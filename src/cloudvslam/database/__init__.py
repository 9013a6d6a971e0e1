"""The landmark database: SQLite store, in-memory map for workers, and building from a sequence.

``files`` opens and publishes the SQLite file, ``store`` reads it, ``writer`` writes it,
``rows`` checks every row read back. The writer depends on ``cloudvslam.retrieval``
(indexing), never the other way round.
"""

from cloudvslam.database.build import (
    BuildSummary,
    DatabaseInfo,
    add_to_database,
    build_database,
    describe_database,
    landmark_from_frame,
)
from cloudvslam.database.interrupts import terminate_as_interrupt
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.database.writer import DatabaseAppender, DatabaseWriter, reindex_database

__all__ = [
    "BuildSummary",
    "DatabaseAppender",
    "DatabaseInfo",
    "DatabaseWriter",
    "LandmarkDatabase",
    "LandmarkMap",
    "add_to_database",
    "build_database",
    "describe_database",
    "landmark_from_frame",
    "reindex_database",
    "terminate_as_interrupt",
]
