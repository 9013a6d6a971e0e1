"""The landmark database: SQLite store and in-memory map for workers (building one from a
sequence: ``cloudvslam.building``).

``files`` opens and publishes the SQLite file, ``store`` reads it, ``writer`` writes it,
``rows`` checks every row read back. The writer depends on ``cloudvslam.retrieval``
(indexing), never the other way round.
"""

from cloudvslam.database.interrupts import terminate_as_interrupt
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.database.writer import DatabaseAppender, DatabaseWriter, reindex_database

__all__ = [
    "DatabaseAppender",
    "DatabaseWriter",
    "LandmarkDatabase",
    "LandmarkMap",
    "reindex_database",
    "terminate_as_interrupt",
]
