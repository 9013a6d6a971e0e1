"""The landmark store: one SQLite file with a schema version and the feature settings.

A database is written to a temporary file next to its destination inside one transaction and
published when complete: without ``overwrite`` by a hard link, which fails if the destination
exists (so of two builds racing to one path exactly one wins), with it by an atomic rename.
An interrupted build leaves no half database behind, and the temporary files of builds that
were killed (their names carry the writer's host and pid) are swept by the next build.

Everything read back is checked before use: ids, sizes, shapes, finite values, the rig, the
vocabulary tree. A corrupt file gives a ``DatabaseError`` naming the file, the table and the
row; it never allocates more than the file holds.

Landmark poses are stored in the convention of the map's rig (``rig.poses_of``: the camera the
dataset's ground truth describes) and handed out as the colour camera's: ``add`` converts
with ``CameraRig.dataset_pose``, reading with ``CameraRig.color_pose``.

The store only stores rows; training a vocabulary and computing histograms is
``cloudvslam.retrieval.indexing``, which the writer and the appender call.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import math
import operator
import os
import secrets
import socket
import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
from cloudvslam.database.interrupts import TerminateAsInterrupt
from cloudvslam.database.schema import (
    APPLICATION_ID,
    CREATE_STATEMENTS,
    DESCRIPTOR_DTYPE,
    KEYPOINT_DTYPE,
    MAX_BRANCHING,
    MAX_COORDINATE,
    MAX_DEPTH,
    MAX_DISTORTION,
    MAX_IMAGE_SIDE,
    MAX_KEYPOINTS,
    MAX_LANDMARK_ID,
    MAX_VALUE_BYTES,
    POINT_DTYPE,
    SCHEMA_VERSION,
    WORD_DTYPE,
)
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import pose_from_tum, tum_from_pose
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.indexing import histogram_of, index_landmarks
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import DESCRIPTOR_BYTES, POSES_OF, Camera, CameraRig, Features, Landmark

logger = logging.getLogger(__name__)

_LANDMARK_COLUMNS = (
    "id, timestamp_ns, camera_id, tx, ty, tz, qx, qy, qz, qw, "
    "num_keypoints, keypoints, descriptors, points, source"
)
_CAMERA_COLUMNS = "id, width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3"
_RIG_COLUMNS = "color_camera_id, depth_camera_id, tx, ty, tz, qx, qy, qz, qw, poses_of"
_PARTIAL_SUFFIX = ".partial"
# sqlite3 raises UnicodeDecodeError itself when an error message holds bytes of a corrupt file.
_SQLITE_ERRORS = (sqlite3.Error, UnicodeDecodeError)
ProgressCallback = Callable[[str, int, int], None]


def sqlite_uri(path: Path, mode: str) -> str:
    """A ``file:`` URI of ``path`` for ``sqlite3.connect(..., uri=True)``.

    Every character that means something in a URI (``%``, ``#``, ``?``, spaces, non-ASCII)
    is percent-encoded, so the name opens exactly that file and no other.

    Args:
        mode: ``ro``, ``rw`` or ``rwc``.
    """
    return f"{Path(path).resolve().as_uri()}?mode={mode}"


def connect(path: Path, mode: str, **options: Any) -> sqlite3.Connection:
    """Open ``path`` through an escaped URI (``sqlite_uri``) with the given mode.

    Values longer than ``MAX_VALUE_BYTES`` are refused by SQLite itself: a corrupt record
    header can claim a gigabyte-long BLOB, which SQLite would otherwise allocate and fill by
    following a (possibly looping) overflow chain.
    """
    connection = sqlite3.connect(sqlite_uri(path, mode), uri=True, **options)
    connection.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, MAX_VALUE_BYTES)
    return connection


def journal_path(path: Path) -> Path:
    """The rollback journal SQLite keeps beside a database during a write transaction."""
    return Path(path).with_name(Path(path).name + "-journal")


def recover_hot_journal(path: Path) -> None:
    """Roll back the write a killed process left unfinished (its hot journal), if any.

    A SIGKILL, a crash or a full disk in the middle of a transaction leaves
    ``NAME-journal`` holding the pages as they were; until one connection with write access
    rolls them back, read-only opens fail. This is that connection.

    Raises:
        DatabaseError: If the file or its folder is not writable here (with what to do).
    """
    path = Path(path)
    journal = journal_path(path)
    if not journal.exists():
        return
    if not (os.access(path, os.W_OK) and os.access(path.parent, os.W_OK)):
        raise DatabaseError(
            f"{path}: an interrupted write left {journal.name} beside it, and this location is "
            "read-only, so it cannot be rolled back here. Do not delete either file: open the "
            "database once where it is writable (e.g. `cloudvslam db info` as its owner), or "
            f"copy {path.name} and {journal.name} together into a writable folder and use the "
            "copy"
        )
    logger.warning(
        "%s: rolling back a write that was interrupted (hot journal %s)", path, journal.name
    )
    try:
        connection = connect(path, "rw")
        try:
            connection.execute("SELECT COUNT(*) FROM sqlite_master").fetchone()
        finally:
            connection.close()
    except _SQLITE_ERRORS as error:
        raise DatabaseError(f"{path}: cannot roll back the interrupted write ({error})") from None


class LandmarkDatabase:
    """Read access to a landmark database file.

    Opening checks the file is a cloudvslam database of the version this code reads, with
    valid metadata and cameras; the landmarks and the vocabulary are checked as they are read.
    A write that a killed process left unfinished is rolled back first (``recover_hot_journal``).

    Args:
        path: The ``.db`` file.

    Raises:
        DatabaseError: If the file is missing, not SQLite, not ours, of another version, or
            its metadata or cameras are corrupt.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatabaseError(f"{self.path}: no such database file")
        self._vocabulary: Vocabulary | bool | None = False  # False: not read yet
        rows, application_id = self._open()
        try:
            self._check(rows, application_id)
        except BaseException:
            self.close()
            raise

    def _check(self, rows: list[tuple], application_id: object) -> None:
        """Metadata, version, settings and cameras, checked at opening."""
        self.metadata: dict[str, str] = {}
        for key, value in rows:
            if not isinstance(key, str) or not isinstance(value, str):
                raise DatabaseError(
                    f"{self.path}: table metadata: entry {key!r} is not text (corrupt file)"
                )
            self.metadata[key] = value
        if application_id != APPLICATION_ID or "schema_version" not in self.metadata:
            raise DatabaseError(f"{self.path}: SQLite file, but not a cloudvslam database")
        version = self.metadata["schema_version"]
        if version != str(SCHEMA_VERSION):
            raise DatabaseError(
                f"{self.path}: database schema version {version[:40]}, this cloudvslam reads "
                f"version {SCHEMA_VERSION}; rebuild it with `cloudvslam build-db`"
            )
        try:
            self.feature_settings = FeatureSettings.model_validate_json(
                self.metadata.get("features", "")
            )
            self.keyframe_settings = KeyframeSettings.model_validate_json(
                self.metadata.get("keyframes", "{}")
            )
        except (ValueError, RecursionError) as error:
            first_line = str(error).splitlines()[0] if str(error) else type(error).__name__
            raise DatabaseError(
                f"{self.path}: table metadata: corrupt features/keyframes settings ({first_line})"
            ) from None
        read_metadata_json(self, "source")  # JSON object or absent; `db info` shows it
        self.cameras = {
            row[0]: _camera(row, f"{self.path}: table cameras, row {row[0]!r}")
            for row in self._scan(
                f"SELECT {_CAMERA_COLUMNS} FROM cameras ORDER BY id", (), "cameras"
            )
        }
        self.rig: CameraRig | None = _read_rig(
            self._query(f"SELECT {_RIG_COLUMNS} FROM rig LIMIT 2"),
            self.cameras,
            f"{self.path}: table rig",
        )
        if self.rig is None and self._query("SELECT id FROM landmarks LIMIT 1"):
            raise DatabaseError(
                f"{self.path}: table rig is empty but there are landmarks (corrupt file)"
            )

    def _open(self) -> tuple[list[tuple], object]:
        """Connect read-only (rolling back a hot journal once if needed); the metadata rows."""
        for attempt in range(2):
            try:
                # Read-only: opening never creates or modifies the file.
                self._connection = connect(self.path, "ro", check_same_thread=False)
            except _SQLITE_ERRORS as error:
                raise DatabaseError(f"{self.path}: cannot open ({error})") from None
            try:
                numbered: list[tuple] = []
                for rowid, key, value in self._connection.execute(
                    "SELECT rowid, key, value FROM metadata ORDER BY rowid"
                ):
                    if numbered and rowid <= numbered[-1][0]:
                        raise DatabaseError(
                            f"{self.path}: table metadata: rows repeated (corrupt file)"
                        )
                    numbered.append((rowid, key, value))
                rows = [(key, value) for _, key, value in numbered]
                application_id = self._connection.execute("PRAGMA application_id").fetchone()[0]
                return rows, application_id
            except DatabaseError:
                self._connection.close()
                raise
            except _SQLITE_ERRORS as error:
                self._connection.close()
                hot = getattr(error, "sqlite_errorname", "").startswith("SQLITE_READONLY") or (
                    "readonly" in str(error)
                )
                if attempt == 0 and hot and journal_path(self.path).exists():
                    recover_hot_journal(self.path)
                    continue
                name = getattr(error, "sqlite_errorname", "")
                if name.startswith("SQLITE_CORRUPT"):
                    problem = "corrupt or truncated database file"
                elif name.startswith(("SQLITE_BUSY", "SQLITE_LOCKED")):
                    problem = "locked by another process that is writing it; try again"
                elif "decode" in str(error):
                    problem = "table metadata: text that is not UTF-8 (corrupt file)"
                else:
                    problem = "not a cloudvslam database"
                raise DatabaseError(f"{self.path}: {problem} ({error})") from None
        raise AssertionError("unreachable")

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> LandmarkDatabase:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __len__(self) -> int:
        return len(self._scan("SELECT id FROM landmarks ORDER BY id", (), "landmarks"))

    def landmark_ids(self) -> np.ndarray:
        """(L,) int64 ids in ascending order.

        Raises:
            DatabaseError: If an id is out of range.
        """
        rows = self._scan("SELECT id FROM landmarks ORDER BY id", (), "landmarks")
        for (landmark_id,) in rows:
            _landmark_id(landmark_id, f"{self.path}: table landmarks")
        return np.array([row[0] for row in rows], dtype=np.int64)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Ids (L,) int64 and colour-camera ``world_from_cam`` (L, 4, 4) of all landmarks, by
        ascending id.

        Raises:
            DatabaseError: If an id or a pose is corrupt.
        """
        rows = self._scan(
            "SELECT id, tx, ty, tz, qx, qy, qz, qw FROM landmarks ORDER BY id", (), "landmarks"
        )
        ids, poses = [], []
        for row in rows:
            where = f"{self.path}: table landmarks, landmark {row[0]!r}"
            ids.append(_landmark_id(row[0], where))
            poses.append(self._color_pose(_pose(row[1:], where)))
        return np.array(ids, dtype=np.int64), np.array(poses).reshape(-1, 4, 4)

    def _color_pose(self, stored: np.ndarray) -> np.ndarray:
        # A landmark row implies a rig row (checked at opening).
        assert self.rig is not None
        return self.rig.color_pose(stored)

    def read_landmark(self, landmark_id: int) -> Landmark:
        """One landmark with its features and points.

        Raises:
            DatabaseError: If there is no such landmark or its row is corrupt.
        """
        rows = self._query(
            f"SELECT {_LANDMARK_COLUMNS} FROM landmarks WHERE id = ?", (int(landmark_id),)
        )
        if not rows:
            raise DatabaseError(f"{self.path}: no landmark with id {landmark_id}")
        return self._decode(rows[0])

    def iter_landmarks(self, batch: int = 256) -> Iterator[Landmark]:
        """All landmarks by ascending id, decoded (and checked) in batches."""
        last = -(2**63)
        while True:
            rows = self._scan(
                f"SELECT {_LANDMARK_COLUMNS} FROM landmarks WHERE id > ? ORDER BY id LIMIT ?",
                (last, batch),
                "landmarks",
            )
            if not rows:
                return
            if rows[0][0] <= last:  # a corrupt b-tree can answer "id > last" with old rows
                raise DatabaseError(
                    f"{self.path}: table landmarks: row {rows[0][0]!r} returned again after "
                    f"{last} (corrupt file)"
                )
            for row in rows:
                yield self._decode(row)
            last = rows[-1][0]

    def vocabulary(self) -> Vocabulary | None:
        """The stored vocabulary tree, or None if the database has none.

        Raises:
            DatabaseError: If its row or arrays are corrupt (sizes, a tree, word ids).
        """
        if self._vocabulary is False:
            rows = self._query(
                "SELECT branching, depth, node_count, centroids, children, words, trained_on "
                "FROM vocabulary LIMIT 2"
            )
            if len(rows) > 1:
                raise DatabaseError(f"{self.path}: table vocabulary has more than one row")
            self._vocabulary = (
                _vocabulary(rows[0], f"{self.path}: table vocabulary") if rows else None
            )
        return self._vocabulary  # type: ignore[return-value]

    def word_histograms(self) -> tuple[np.ndarray, list[WordHistogram]]:
        """Ids (ascending) and word histograms of the indexed landmarks.

        Raises:
            DatabaseError: If a row is corrupt: sizes, words not ascending or not in the
                vocabulary, a landmark that does not exist, histograms without a vocabulary.
        """
        rows = self._scan(
            "SELECT landmark_id, word_count, words, counts FROM landmark_words "
            "ORDER BY landmark_id",
            (),
            "landmark_words",
        )
        if not rows:
            return np.zeros(0, dtype=np.int64), []
        vocabulary = self.vocabulary()
        if vocabulary is None:
            raise DatabaseError(
                f"{self.path}: table landmark_words has {len(rows)} rows but there is no "
                "vocabulary (corrupt file; run `cloudvslam db index`)"
            )
        known = set(self.landmark_ids().tolist())
        ids, histograms = [], []
        for landmark_id, count, words, counts in rows:
            where = f"{self.path}: table landmark_words, landmark {landmark_id!r}"
            if landmark_id not in known:
                raise DatabaseError(f"{where}: no such landmark in table landmarks")
            histograms.append(_histogram(count, words, counts, vocabulary.num_words, where))
            ids.append(landmark_id)
        return np.array(ids, dtype=np.int64), histograms

    def integrity_problems(self) -> list[str]:
        """SQLite's own integrity check; an empty list when the file is sound."""
        rows = self._query("PRAGMA integrity_check")
        return [] if rows == [("ok",)] else [str(row[0]) for row in rows]

    def _query(self, sql: str, parameters: tuple = ()) -> list[tuple]:
        try:
            return self._connection.execute(sql, parameters).fetchall()
        except _SQLITE_ERRORS as error:
            raise DatabaseError(f"{self.path}: cannot read ({error})") from None

    def _scan(self, sql: str, parameters: tuple = (), table: str = "") -> list[tuple]:
        """Rows of a query ordered by the table's integer key (first column), checked to
        increase strictly while they are read.

        A corrupt b-tree can list one page many times over; SQLite then returns the same
        rows again and again (exponentially many from a small file). The first repeat stops
        the read, instead of filling memory.
        """
        rows: list[tuple] = []
        try:
            for row in self._connection.execute(sql, parameters):
                if rows and not (_is_integer(row[0]) and row[0] > rows[-1][0]):
                    raise DatabaseError(
                        f"{self.path}: table {table}: row {row[0]!r} repeated or out of order "
                        "(corrupt file)"
                    )
                rows.append(row)
        except _SQLITE_ERRORS as error:
            raise DatabaseError(f"{self.path}: cannot read ({error})") from None
        return rows

    def _decode(self, row: tuple) -> Landmark:
        (landmark_id, timestamp_ns, camera_id, *pose_values) = row[:10]
        count, keypoints, descriptors, points, _source = row[10:]
        where = f"{self.path}: table landmarks, landmark {landmark_id!r}"
        landmark_id = _landmark_id(landmark_id, where)
        if not _is_integer(timestamp_ns):
            raise DatabaseError(f"{where}: timestamp_ns {timestamp_ns!r} is not an integer")
        if camera_id not in self.cameras:
            raise DatabaseError(f"{where}: unknown camera {camera_id!r}")
        world_from_cam = self._color_pose(_pose(pose_values, where))
        count = _count(count, MAX_KEYPOINTS, where, "num_keypoints")
        keypoints_uv = _decode_array(keypoints, KEYPOINT_DTYPE, (count, 2), where, "keypoints")
        if not (np.abs(keypoints_uv) <= MAX_IMAGE_SIDE).all():
            raise DatabaseError(f"{where}: keypoints are not finite pixel coordinates")
        features = Features(
            keypoints_uv=keypoints_uv,
            descriptors=_decode_array(
                descriptors, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "descriptors"
            ),
        )
        points_world = None
        if points is not None:
            points_world = _decode_array(points, POINT_DTYPE, (count, 3), where, "points")
            # One pass for the usual case (NaN fails the bound too), a second over the rest.
            valid_rows = (np.abs(points_world) <= MAX_COORDINATE).all(axis=1)
            if not valid_rows.all() and not np.isnan(points_world[~valid_rows]).all():
                raise DatabaseError(
                    f"{where}: points must be finite world coordinates (or all-NaN rows)"
                )
        return Landmark(
            id=landmark_id,
            timestamp_ns=int(timestamp_ns),
            world_from_cam=world_from_cam,
            camera=self.cameras[camera_id],
            features=features,
            points_world=points_world,
        )


class DatabaseWriter:
    """Writes a new database atomically: use as a context manager, add landmarks, commit on exit.

    On an exception, Ctrl-C or SIGTERM inside the ``with`` block nothing is left at ``path``
    (SIGTERM raises ``KeyboardInterrupt`` while the writer is open, see ``interrupts``). The
    file gets the permissions of the user's umask, like any file the user creates.

    Args:
        path: Destination file.
        features: The ORB settings every landmark was extracted with.
        keyframes: The keyframe settings, stored for ``db info``.
        extra_metadata: Further key/value pairs (source dataset, frame range...).
        overwrite: Replace an existing file; otherwise an existing file is an error, also
            when another build publishes to ``path`` while this one runs.
        rig: The sensor of the dataset; landmark poses (given as the colour camera's) are
            stored in its convention. None: one registered camera, that of the first
            landmark.

    Raises:
        DatabaseError: If ``path`` exists and ``overwrite`` is false, or its folder is missing.
    """

    def __init__(
        self,
        path: Path,
        features: FeatureSettings,
        keyframes: KeyframeSettings,
        extra_metadata: dict[str, str] | None = None,
        overwrite: bool = False,
        rig: CameraRig | None = None,
    ) -> None:
        self.path = Path(path)
        self.overwrite = overwrite
        self.rig = rig
        if self.path.exists() and not overwrite:
            raise DatabaseError(f"{self.path}: exists; pass --force to overwrite it")
        if not self.path.parent.is_dir():
            raise DatabaseError(f"{self.path.parent}: no such folder for the database")
        self._metadata = {
            "schema_version": str(SCHEMA_VERSION),
            "features": features.model_dump_json(),
            "keyframes": keyframes.model_dump_json(),
            **(extra_metadata or {}),
        }
        self._temporary: Path | None = None
        self._connection: sqlite3.Connection | None = None
        self._rows: _RowWriter | None = None
        self._signals = TerminateAsInterrupt()

    def __enter__(self) -> DatabaseWriter:
        self._signals.__enter__()
        try:
            sweep_stale_partials(self.path)
            self._temporary = _create_partial(self.path)
            self._connection = connect(self._temporary, "rw")
            self._connection.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            self._connection.execute("BEGIN")
            for statement in CREATE_STATEMENTS:
                self._connection.execute(statement)
            self._rows = _RowWriter(self._connection, self._temporary, self.rig)
        except BaseException as error:
            with self._signals.deferred():
                self._discard()
            self._signals.__exit__(None, None, None)
            if isinstance(error, (*_SQLITE_ERRORS, OSError)):
                raise DatabaseError(f"{self.path}: cannot create the database ({error})") from None
            raise
        return self

    @property
    def rows(self) -> _RowWriter:
        if self._rows is None:
            raise DatabaseError(f"{self.path}: use DatabaseWriter as a context manager")
        return self._rows

    def add(self, landmark: Landmark, source: str = "") -> None:
        """Add one landmark (its id is kept; ids must be unique).

        Raises:
            DatabaseError: If the row cannot be written (disk full, duplicate id).
        """
        self.rows.add_landmark(landmark, source)

    def index(
        self, settings: VocabularySettings, progress: ProgressCallback | None = None
    ) -> Vocabulary:
        """Train the vocabulary on the landmarks added so far and index each of them
        (``cloudvslam.retrieval.indexing.index_landmarks`` on this writer's rows)."""
        return index_landmarks(self.rows, settings, progress)

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        try:
            with self._signals.deferred():
                if exc_type is None:
                    self._commit_and_publish()
                else:
                    self._discard()
        finally:
            self._signals.__exit__(exc_type, exc, traceback)

    def _commit_and_publish(self) -> None:
        assert self._rows is not None and self._temporary is not None
        connection = self._rows.connection
        try:
            self._rows.write_rig()
            self._metadata["landmark_count"] = str(self._rows.count_landmarks())
            for key, value in self._metadata.items():
                connection.execute("INSERT INTO metadata VALUES (?, ?)", (key, value))
            connection.commit()
            connection.close()
            _publish(self._temporary, self.path, self.overwrite)
        except BaseException as error:
            self._discard()
            if isinstance(error, (*_SQLITE_ERRORS, OSError)):
                raise DatabaseError(f"{self.path}: cannot write ({error})") from None
            raise
        logger.info("wrote %s", self.path)

    def _discard(self) -> None:
        """Roll back, close and delete the temporary file (and its journal)."""
        if self._connection is not None:
            with contextlib.suppress(*_SQLITE_ERRORS):
                self._connection.rollback()
            with contextlib.suppress(*_SQLITE_ERRORS):
                self._connection.close()
        if self._temporary is not None:
            for leftover in (self._temporary, journal_path(self._temporary)):
                with contextlib.suppress(FileNotFoundError):
                    leftover.unlink()


class DatabaseAppender:
    """Adds landmarks to an existing database in one SQLite transaction.

    New landmarks get ids after the largest one and are indexed with the stored vocabulary
    (if any), so the bag-of-words index stays complete without retraining. On an exception,
    Ctrl-C or SIGTERM the transaction is rolled back and the file is as before.

    Landmarks (colour-camera poses) are stored in the convention of the database's rig; a
    database without landmarks (and so without a rig yet) takes ``rig``.

    Raises:
        DatabaseError: If the file is not a database of this version, or is corrupt.
    """

    def __init__(self, path: Path, rig: CameraRig | None = None) -> None:
        self.path = Path(path)
        with LandmarkDatabase(self.path) as database:  # validates file and version
            self.feature_settings = database.feature_settings
            self.vocabulary = database.vocabulary()
            ids = database.landmark_ids()
            self.rig = database.rig or rig
            if database.rig is not None and rig is not None and rig != database.rig:
                logger.warning(
                    "%s: the new landmarks' sensor differs from the map's; their poses are "
                    "stored in the map's convention (%s camera)",
                    self.path,
                    database.rig.poses_of,
                )
            self._has_rig = database.rig is not None
        self.next_id = int(ids.max()) + 1 if len(ids) else 0
        self._rows: _RowWriter | None = None
        self._signals = TerminateAsInterrupt()

    def __enter__(self) -> DatabaseAppender:
        self._signals.__enter__()
        try:
            connection = connect(self.path, "rw", isolation_level=None)
            try:
                connection.execute("BEGIN IMMEDIATE")
            except _SQLITE_ERRORS:
                connection.close()
                raise
            self._rows = _RowWriter(connection, self.path, self.rig)
        except BaseException as error:
            self._signals.__exit__(None, None, None)
            if isinstance(error, _SQLITE_ERRORS):
                raise DatabaseError(
                    f"{self.path}: cannot start writing ({error}; is another writer busy?)"
                ) from None
            raise
        return self

    def add(self, landmark: Landmark, source: str = "") -> None:
        """Add one landmark with ``landmark.id`` (use ``next_id``) and index its words.

        Raises:
            DatabaseError: If the row cannot be written, or the id is out of range.
        """
        if self._rows is None:
            raise DatabaseError(f"{self.path}: use DatabaseAppender as a context manager")
        self._rows.add_landmark(landmark, source)
        if self.vocabulary is not None:
            self._rows.add_words(
                landmark.id, histogram_of(self.vocabulary, landmark.features.descriptors)
            )
        self.next_id = max(self.next_id, landmark.id + 1)

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        assert self._rows is not None
        connection = self._rows.connection
        try:
            with self._signals.deferred():
                try:
                    if exc_type is None:
                        if not self._has_rig:
                            self._rows.write_rig()
                        connection.execute(
                            "UPDATE metadata SET value = ? WHERE key = 'landmark_count'",
                            (str(self._rows.count_landmarks()),),
                        )
                        connection.execute("COMMIT")
                    else:
                        connection.execute("ROLLBACK")
                except _SQLITE_ERRORS as error:
                    with contextlib.suppress(*_SQLITE_ERRORS):
                        connection.execute("ROLLBACK")
                    raise DatabaseError(f"{self.path}: cannot write ({error})") from None
                finally:
                    connection.close()
        finally:
            self._signals.__exit__(exc_type, exc, traceback)


def reindex_database(
    path: Path, settings: VocabularySettings, progress: ProgressCallback | None = None
) -> Vocabulary:
    """Retrain the vocabulary of an existing database and re-index every landmark, atomically
    (one transaction around ``cloudvslam.retrieval.indexing.index_landmarks``).

    Raises:
        DatabaseError: If the file is not a database of this version, or cannot be written.
    """
    path = Path(path)
    with LandmarkDatabase(path) as database:  # validates file and version
        rig = database.rig
    with TerminateAsInterrupt() as signals:
        try:
            connection = connect(path, "rw", isolation_level=None)
        except _SQLITE_ERRORS as error:
            raise DatabaseError(f"{path}: cannot open for writing ({error})") from None
        try:
            connection.execute("BEGIN IMMEDIATE")
            vocabulary = index_landmarks(_RowWriter(connection, path, rig), settings, progress)
            with signals.deferred():
                connection.execute("COMMIT")
            return vocabulary
        except BaseException as error:
            with signals.deferred(), contextlib.suppress(*_SQLITE_ERRORS):
                connection.execute("ROLLBACK")
            if isinstance(error, _SQLITE_ERRORS):
                raise DatabaseError(f"{path}: cannot write ({error})") from None
            raise
        finally:
            connection.close()


class _RowWriter:
    """Inserts rows through one open connection (inside its caller's transaction).

    Implements ``cloudvslam.retrieval.indexing.IndexRows``. SQLite errors (a full disk, a
    duplicate id) become ``DatabaseError`` naming the file.
    """

    def __init__(
        self, connection: sqlite3.Connection, path: Path, rig: CameraRig | None = None
    ) -> None:
        self.connection = connection
        self.path = path
        self.rig = rig
        self._cameras = {
            Camera(*row[1:]): row[0]
            for row in self._execute(f"SELECT {_CAMERA_COLUMNS} FROM cameras")
        }

    def write_rig(self) -> None:
        """Store the rig (replacing one); without a rig, none is stored (an empty map)."""
        if self.rig is None:
            return
        rig = self.rig
        color_id = self._camera_id(rig.color)
        depth_id = None if rig.depth is None else self._camera_id(rig.depth)
        transform = (
            [None] * 7
            if rig.color_from_depth is None
            else [float(value) for value in tum_from_pose(rig.color_from_depth)]
        )
        self._execute("DELETE FROM rig")
        self._execute(
            f"INSERT INTO rig (id, {_RIG_COLUMNS}) VALUES (1, {', '.join('?' * 10)})",
            (color_id, depth_id, *transform, rig.poses_of),
        )

    def _execute(self, sql: str, parameters: tuple = ()) -> sqlite3.Cursor:
        try:
            return self.connection.execute(sql, parameters)
        except _SQLITE_ERRORS as error:
            raise DatabaseError(f"{self.path}: cannot write ({error})") from None
        except OverflowError as error:
            raise DatabaseError(f"{self.path}: a value is out of range ({error})") from None

    def add_landmark(self, landmark: Landmark, source: str) -> None:
        where = f"{self.path}: landmark {landmark.id}"
        try:
            _landmark_id(operator.index(landmark.id), where)
        except TypeError:
            raise DatabaseError(f"{where}: the id is not an integer") from None
        features = landmark.features
        points = None
        if landmark.points_world is not None:
            points = np.ascontiguousarray(landmark.points_world, dtype=POINT_DTYPE).tobytes()
        if self.rig is None:
            # A map without a given sensor: one registered camera, the first landmark's.
            self.rig = CameraRig.registered(landmark.camera)
        values = tum_from_pose(self.rig.dataset_pose(np.asarray(landmark.world_from_cam)))
        if not np.all(np.isfinite(values)):
            raise DatabaseError(f"{where}: the pose is not finite")
        self._execute(
            f"INSERT INTO landmarks ({_LANDMARK_COLUMNS}) VALUES ({', '.join('?' * 15)})",
            (
                int(landmark.id),
                int(landmark.timestamp_ns),
                self._camera_id(landmark.camera),
                *map(float, values),
                len(features),
                np.ascontiguousarray(features.keypoints_uv, dtype=KEYPOINT_DTYPE).tobytes(),
                np.ascontiguousarray(features.descriptors, dtype=DESCRIPTOR_DTYPE).tobytes(),
                points,
                source,
            ),
        )

    def add_words(self, landmark_id: int, histogram: WordHistogram) -> None:
        self._execute(
            "INSERT OR REPLACE INTO landmark_words VALUES (?, ?, ?, ?)",
            (
                int(landmark_id),
                len(histogram.words),
                np.ascontiguousarray(histogram.words, dtype=WORD_DTYPE).tobytes(),
                np.ascontiguousarray(histogram.counts, dtype=WORD_DTYPE).tobytes(),
            ),
        )

    def set_vocabulary(self, vocabulary: Vocabulary, trained_on: int) -> None:
        """Store the vocabulary (replacing one) and drop histograms made with an older one."""
        self._execute("DELETE FROM vocabulary")
        self._execute("DELETE FROM landmark_words")
        self._execute(
            "INSERT INTO vocabulary VALUES (1, ?, ?, ?, ?, ?, ?, ?)",
            (
                vocabulary.branching,
                vocabulary.depth,
                len(vocabulary.centroids),
                np.ascontiguousarray(vocabulary.centroids, dtype=DESCRIPTOR_DTYPE).tobytes(),
                np.ascontiguousarray(vocabulary.children, dtype=WORD_DTYPE).tobytes(),
                np.ascontiguousarray(vocabulary.word_of_node, dtype=WORD_DTYPE).tobytes(),
                trained_on,
            ),
        )

    def descriptor_counts(self) -> dict[int, int]:
        counts: dict[int, int] = {}
        for landmark_id, count in self._execute(
            "SELECT id, num_keypoints FROM landmarks ORDER BY id"
        ):
            where = f"{self.path}: table landmarks, landmark {landmark_id!r}"
            if landmark_id in counts:
                raise DatabaseError(f"{where}: repeated (corrupt file)")
            counts[landmark_id] = _count(count, MAX_KEYPOINTS, where, "num_keypoints")
        return counts

    def iter_descriptors(self) -> Iterator[tuple[int, np.ndarray]]:
        """(landmark id, descriptors) of every landmark written so far, by ascending id."""
        rows = self._execute("SELECT id, num_keypoints, descriptors FROM landmarks ORDER BY id")
        last = None
        for landmark_id, count, blob in rows:
            where = f"{self.path}: table landmarks, landmark {landmark_id!r}"
            if last is not None and not landmark_id > last:
                raise DatabaseError(f"{where}: repeated or out of order (corrupt file)")
            last = landmark_id
            count = _count(count, MAX_KEYPOINTS, where, "num_keypoints")
            yield (
                landmark_id,
                _decode_array(
                    blob, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "descriptors"
                ),
            )

    def count_landmarks(self) -> int:
        return self._execute("SELECT COUNT(*) FROM landmarks").fetchone()[0]

    def _camera_id(self, camera: Camera) -> int:
        try:
            values = (
                operator.index(camera.width),
                operator.index(camera.height),
                *(float(value) for value in (camera.fx, camera.fy, camera.cx, camera.cy)),
                *(float(value) for value in camera.distortion),
            )
        except (TypeError, ValueError):
            raise DatabaseError(f"{self.path}: camera {camera} is not numeric") from None
        _camera((0, *values), f"{self.path}: camera {camera}")
        if camera not in self._cameras:
            camera_id = max(self._cameras.values(), default=0) + 1
            self._execute(
                f"INSERT INTO cameras ({_CAMERA_COLUMNS}) VALUES ({', '.join('?' * 12)})",
                (camera_id, *values),
            )
            self._cameras[camera] = camera_id
        return self._cameras[camera]


# Publishing and temporary files.


def _host_token() -> str:
    """8 hex digits naming this host in temporary file names (host names may hold dots)."""
    return hashlib.blake2b(socket.gethostname().encode(), digest_size=4).hexdigest()


def _partial_prefix(path: Path) -> str:
    return f".{path.name}."


def _create_partial(path: Path) -> Path:
    """A new empty temporary file beside ``path``: ``.NAME.<host>-<pid>-<random>.partial``.

    Created with mode 0o666 so that the kernel applies the user's umask (``mkstemp`` would
    make it 0o600 and the published database unreadable to the user's group).
    """
    for _ in range(100):
        token = f"{_host_token()}-{os.getpid()}-{secrets.token_hex(4)}"
        candidate = path.with_name(f"{_partial_prefix(path)}{token}{_PARTIAL_SUFFIX}")
        try:
            handle = os.open(candidate, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
        except FileExistsError:
            continue
        os.close(handle)
        return candidate
    raise DatabaseError(f"{path.parent}: cannot create a temporary file for {path.name}")


def sweep_stale_partials(path: Path) -> list[Path]:
    """Delete the temporary files of builds of ``path`` whose writer process is gone.

    Only files named by this host's writers (``.NAME.<host>-<pid>-<random>.partial`` and
    their journals) whose pid no longer runs are deleted; another running build's file,
    another host's, or a file of unknown origin is left alone.

    Returns:
        The files deleted.
    """
    path = Path(path)
    prefix, host = _partial_prefix(path), _host_token()
    removed: list[Path] = []
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not name.startswith(prefix):
            continue
        token = name[len(prefix) :]
        for suffix in (_PARTIAL_SUFFIX + "-journal", _PARTIAL_SUFFIX):
            if token.endswith(suffix):
                token = token[: -len(suffix)]
                break
        else:
            continue
        parts = token.split("-")
        if len(parts) != 3 or parts[0] != host or not parts[1].isdigit():
            continue
        pid = int(parts[1])
        if _process_alive(pid):
            continue
        with contextlib.suppress(FileNotFoundError):
            entry.unlink()
            removed.append(entry)
            logger.info("removed %s, left by build process %d that is gone", entry, pid)
    return removed


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, another user's
    except OverflowError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    with contextlib.suppress(OSError, IndexError):
        # A killed process nobody has waited for yet is a zombie: gone all the same.
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return True


def _publish(temporary: Path, path: Path, overwrite: bool) -> None:
    """Move the finished temporary file to ``path``: exclusively unless ``overwrite``.

    A check for ``path`` followed by a rename would let two builds both succeed, the second
    silently replacing the first; a hard link fails when ``path`` exists.

    Raises:
        DatabaseError: If ``path`` exists and ``overwrite`` is false (the temporary is deleted).
    """
    if overwrite:
        os.replace(temporary, path)
        return
    try:
        os.link(temporary, path)
    except FileExistsError:
        temporary.unlink()
        raise DatabaseError(
            f"{path}: exists (another build published it while this one ran); "
            "pass --force to overwrite it"
        ) from None
    except OSError as error:
        if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EMLINK):
            raise
        # No hard links on this file system: claim the name exclusively, then rename over it.
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666))
        except FileExistsError:
            temporary.unlink()
            raise DatabaseError(f"{path}: exists; pass --force to overwrite it") from None
        os.replace(temporary, path)
        return
    temporary.unlink()


# Checks of what is read back.


def _is_integer(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _landmark_id(value: object, where: str) -> int:
    if not _is_integer(value) or not 0 <= value <= MAX_LANDMARK_ID:
        raise DatabaseError(f"{where}: landmark id {value!r} is not in 0..{MAX_LANDMARK_ID}")
    return int(value)


def _count(value: object, maximum: int, where: str, name: str) -> int:
    if not _is_integer(value) or not 0 <= value <= maximum:
        raise DatabaseError(f"{where}: {name} {value!r} is not an integer in 0..{maximum}")
    return int(value)


def _camera(row: tuple, where: str) -> Camera:
    _, width, height, fx, fy, cx, cy, *distortion = row
    for name, value in (("width", width), ("height", height)):
        if not _is_integer(value) or not 1 <= value <= MAX_IMAGE_SIDE:
            raise DatabaseError(
                f"{where}: {name} {value!r} is not an integer in 1..{MAX_IMAGE_SIDE}"
            )
    for name, value in (("fx", fx), ("fy", fy)):
        if not _is_number(value) or not (0 < value < math.inf):
            raise DatabaseError(f"{where}: {name} {value!r} is not a positive finite number")
    for name, value in (("cx", cx), ("cy", cy)):
        if not _is_number(value) or not abs(value) <= MAX_COORDINATE:
            raise DatabaseError(f"{where}: {name} {value!r} is not a finite number")
    for name, value in zip(("k1", "k2", "p1", "p2", "k3"), distortion, strict=True):
        if not _is_number(value) or not abs(value) <= MAX_DISTORTION:
            raise DatabaseError(
                f"{where}: {name} {value!r} is not a finite number within +-{MAX_DISTORTION:g}"
            )
    return Camera(
        int(width),
        int(height),
        float(fx),
        float(fy),
        float(cx),
        float(cy),
        *(float(value) for value in distortion),
    )


def _read_rig(rows: list[tuple], cameras: dict[int, Camera], where: str) -> CameraRig | None:
    """The rig row: cameras that exist, a rigid ``color_from_depth`` (or none), a known
    ``poses_of``; None when the table is empty."""
    if not rows:
        return None
    if len(rows) > 1:
        raise DatabaseError(f"{where}: more than one row")
    color_id, depth_id, *transform, poses_of = rows[0]
    if color_id not in cameras:
        raise DatabaseError(f"{where}: unknown colour camera {color_id!r}")
    if depth_id is not None and depth_id not in cameras:
        raise DatabaseError(f"{where}: unknown depth camera {depth_id!r}")
    if poses_of not in POSES_OF:
        raise DatabaseError(f"{where}: poses_of {poses_of!r} is not one of {', '.join(POSES_OF)}")
    color_from_depth = None
    if any(value is not None for value in transform):
        color_from_depth = _pose(transform, f"{where}: color_from_depth")
    try:
        return CameraRig(
            cameras[color_id],
            None if depth_id is None else cameras[depth_id],
            color_from_depth,
            poses_of,
        )
    except ValueError as error:
        raise DatabaseError(f"{where}: {error}") from None


def _pose(values: tuple | list, where: str) -> np.ndarray:
    if not all(_is_number(value) for value in values):
        raise DatabaseError(f"{where}: pose values {list(values)!r} are not all numbers")
    array = np.array(values, dtype=np.float64)
    if not np.all(np.abs(array) <= MAX_COORDINATE):
        raise DatabaseError(f"{where}: pose values are not finite (or beyond {MAX_COORDINATE:g})")
    try:
        return pose_from_tum(array)
    except ValueError as error:
        raise DatabaseError(f"{where}: bad pose ({error})") from None


def _decode_array(
    blob: object, dtype: str, shape: tuple[int, int], where: str, name: str
) -> np.ndarray:
    expected = shape[0] * shape[1] * np.dtype(dtype).itemsize
    if not isinstance(blob, bytes) or len(blob) != expected:
        size = f"{len(blob)} bytes" if isinstance(blob, bytes) else f"a {type(blob).__name__}"
        raise DatabaseError(f"{where}: {name} blob has {size}, expected {expected}")
    return np.frombuffer(blob, dtype=dtype).reshape(shape).astype(dtype.lstrip("<"), copy=True)


def _vocabulary(row: tuple, where: str) -> Vocabulary:
    """Check a vocabulary row: sizes from the blobs, a tree rooted at 0, words of the leaves."""
    branching, depth, count, centroids, children, words, trained_on = row
    branching = _count(branching, MAX_BRANCHING, where, "branching")
    depth = _count(depth, MAX_DEPTH, where, "depth")
    if branching < 2 or depth < 1:
        raise DatabaseError(f"{where}: shape k={branching}, L={depth} (expected k >= 2, L >= 1)")
    # The node count must match the centroid blob before any array of that size is made.
    count = _count(
        count, len(centroids) if isinstance(centroids, bytes) else 0, where, "node_count"
    )
    if count < 1:
        raise DatabaseError(f"{where}: node_count {count} (expected at least the root)")
    _count(trained_on, 2**62, where, "trained_on")
    centroid_array = _decode_array(
        centroids, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "centroids"
    )
    child_array = _decode_array(children, WORD_DTYPE, (count, branching), where, "children")
    word_array = _decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0]
    if np.any((child_array < -1) | (child_array >= count)):
        raise DatabaseError(f"{where}: children hold node ids outside -1..{count - 1}")
    present = child_array >= 0
    # Children fill each row from the left (quantize treats a leading -1 as a leaf).
    if np.any(present[:, 1:] & ~present[:, :-1]):
        raise DatabaseError(f"{where}: children rows have gaps")
    listed = child_array[present]
    parents = np.bincount(listed, minlength=count)
    if parents[0] != 0 or np.any(parents[1:] != 1):
        raise DatabaseError(
            f"{where}: children do not form a tree (each node but the root needs one parent)"
        )
    # One parent each and the root has none: a tree if every node is reached from the root.
    level = np.zeros(count, dtype=np.int64) - 1
    level[0] = 0
    frontier = np.array([0])
    for step in range(1, depth + 1):
        nodes = child_array[frontier][present[frontier]]
        if not len(nodes):
            break
        level[nodes] = step
        frontier = nodes
    if np.any(level < 0):
        raise DatabaseError(f"{where}: nodes below depth {depth} or not reachable from the root")
    leaves = ~present[:, 0]
    if count == 1:
        leaves[0] = True
    else:
        leaves[0] = False
    if np.any(word_array[~leaves] != -1):
        raise DatabaseError(f"{where}: inner nodes have word ids (expected -1)")
    leaf_words = word_array[leaves]
    if len(leaf_words) and not np.array_equal(np.sort(leaf_words), np.arange(len(leaf_words))):
        raise DatabaseError(f"{where}: the leaves' word ids are not 0..{len(leaf_words) - 1}")
    return Vocabulary(branching, depth, centroid_array, child_array, word_array)


def _histogram(
    count: object, words: object, counts: object, num_words: int, where: str
) -> WordHistogram:
    count = _count(count, num_words, where, "word_count")
    word_array = _decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0]
    count_array = _decode_array(counts, WORD_DTYPE, (count, 1), where, "counts")[:, 0]
    if np.any(np.diff(word_array) <= 0) or (
        count and not 0 <= word_array[0] <= word_array[-1] < num_words
    ):
        raise DatabaseError(f"{where}: words are not ascending ids in 0..{num_words - 1}")
    if np.any(count_array < 1):
        raise DatabaseError(f"{where}: word counts must be positive")
    return WordHistogram(word_array.astype(np.int32), count_array.astype(np.int32))


def read_metadata_json(database: LandmarkDatabase, key: str) -> dict:
    """A JSON-valued metadata entry, or an empty dict.

    Raises:
        DatabaseError: If the entry is not a JSON object.
    """
    text = database.metadata.get(key)
    if not text:
        return {}
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as error:
        raise DatabaseError(f"{database.path}: table metadata, {key}: not JSON ({error})") from None
    if not isinstance(value, dict):
        raise DatabaseError(f"{database.path}: table metadata, {key}: not a JSON object")
    return value
