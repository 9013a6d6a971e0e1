"""Writing a database: a new one (``DatabaseWriter``, published atomically by ``files``), more
keyframes into an existing one (``DatabaseAppender``), or a new retrieval index.

Landmark poses are stored in the convention of the map's rig (``rig.poses_of``: the camera the
dataset's ground truth describes): ``add`` converts with ``CameraRig.dataset_pose``. Training a
vocabulary and computing histograms is ``cloudvslam.retrieval.indexing``, which the writer and
the appender call.
"""

from __future__ import annotations

import contextlib
import logging
import operator
import sqlite3
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
from cloudvslam.database.files import (
    SQLITE_ERRORS,
    connect,
    create_partial,
    journal_path,
    publish,
    sweep_stale_partials,
)
from cloudvslam.database.interrupts import TerminateAsInterrupt
from cloudvslam.database.rows import (
    CAMERA_COLUMNS,
    LANDMARK_COLUMNS,
    RIG_COLUMNS,
    camera_of_row,
    count_of,
    decode_array,
    landmark_id_of,
)
from cloudvslam.database.schema import (
    APPLICATION_ID,
    CREATE_STATEMENTS,
    DESCRIPTOR_DTYPE,
    KEYPOINT_DTYPE,
    MAX_KEYPOINTS,
    POINT_DTYPE,
    SCHEMA_VERSION,
    WORD_DTYPE,
)
from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import tum_from_pose
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.indexing import histogram_of, index_landmarks
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import (
    DESCRIPTOR_BYTES,
    Camera,
    CameraRig,
    Landmark,
    PhaseProgress,
)

logger = logging.getLogger(__name__)

_SQLITE_MAGIC = b"SQLite format 3\x00"
_APPLICATION_ID_OFFSET = 68  # in the SQLite file header, big-endian


def is_landmark_database(path: Path) -> bool:
    """Whether ``path`` is a file cloudvslam wrote as a landmark database (its SQLite header
    carries our application id); read without opening it as a database."""
    try:
        with open(path, "rb") as handle:
            header = handle.read(100)
    except OSError:
        return False
    offset = _APPLICATION_ID_OFFSET
    return (
        header.startswith(_SQLITE_MAGIC)
        and int.from_bytes(header[offset : offset + 4], "big") == APPLICATION_ID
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
        DatabaseError: If ``path`` exists and ``overwrite`` is false, or is not a landmark
            database (a file of the user's is never replaced), or its folder is missing.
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
        if self.path.exists() and not is_landmark_database(self.path):
            raise DatabaseError(f"{self.path}: not a database cloudvslam wrote; not replacing it")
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
        self.published = False  # the database is at ``path``, whole (an interrupt may follow)

    def __enter__(self) -> DatabaseWriter:
        self._signals.__enter__()
        try:
            with self._signals.deferred():  # never a temporary file this writer does not know
                self._start()
        except BaseException as error:
            with self._signals.deferred():
                self._discard()
            self._signals.__exit__(None, None, None)
            if isinstance(error, (*SQLITE_ERRORS, OSError)):
                raise DatabaseError(f"{self.path}: cannot create the database ({error})") from None
            raise
        return self

    def _start(self) -> None:
        """The temporary file, its tables, and the open transaction that fills them."""
        sweep_stale_partials(self.path)
        self._temporary = create_partial(self.path)
        self._connection = connect(self._temporary, "rw")
        self._connection.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        self._connection.execute("BEGIN")
        for statement in CREATE_STATEMENTS:
            self._connection.execute(statement)
        self._rows = _RowWriter(self._connection, self._temporary, self.rig)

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
        self, settings: VocabularySettings, progress: PhaseProgress | None = None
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
            publish(self._temporary, self.path, self.overwrite)
            self.published = True
        except BaseException as error:
            self._discard()
            if isinstance(error, (*SQLITE_ERRORS, OSError)):
                raise DatabaseError(f"{self.path}: cannot write ({error})") from None
            raise
        logger.info("wrote %s", self.path)

    def _discard(self) -> None:
        """Roll back, close and delete the temporary file (and its journal)."""
        if self._connection is not None:
            with contextlib.suppress(*SQLITE_ERRORS):
                self._connection.rollback()
            with contextlib.suppress(*SQLITE_ERRORS):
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
            if database.rig is not None and rig is not None and not rig.agrees_with(database.rig):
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
        self.committed = False  # the landmarks are in the file (an interrupt may follow)

    def __enter__(self) -> DatabaseAppender:
        self._signals.__enter__()
        try:
            with self._signals.deferred():  # never an open connection this appender does not know
                connection = connect(self.path, "rw", isolation_level=None)
                try:
                    connection.execute("BEGIN IMMEDIATE")
                except SQLITE_ERRORS:
                    connection.close()
                    raise
                self._rows = _RowWriter(connection, self.path, self.rig)
        except BaseException as error:
            if self._rows is not None:
                self._rows.connection.close()  # rolls the transaction back
            self._signals.__exit__(None, None, None)
            if isinstance(error, SQLITE_ERRORS):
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
                        self.committed = True
                    else:
                        connection.execute("ROLLBACK")
                except SQLITE_ERRORS as error:
                    with contextlib.suppress(*SQLITE_ERRORS):
                        connection.execute("ROLLBACK")
                    raise DatabaseError(f"{self.path}: cannot write ({error})") from None
                finally:
                    connection.close()
        finally:
            self._signals.__exit__(exc_type, exc, traceback)


def reindex_database(
    path: Path, settings: VocabularySettings, progress: PhaseProgress | None = None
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
        except SQLITE_ERRORS as error:
            raise DatabaseError(f"{path}: cannot open for writing ({error})") from None
        try:
            connection.execute("BEGIN IMMEDIATE")
            vocabulary = index_landmarks(_RowWriter(connection, path, rig), settings, progress)
            with signals.deferred():
                connection.execute("COMMIT")
            return vocabulary
        except BaseException as error:
            with signals.deferred(), contextlib.suppress(*SQLITE_ERRORS):
                connection.execute("ROLLBACK")
            if isinstance(error, SQLITE_ERRORS):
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
            for row in self._execute(f"SELECT {CAMERA_COLUMNS} FROM cameras")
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
            f"INSERT INTO rig (id, {RIG_COLUMNS}) VALUES (1, {', '.join('?' * 10)})",
            (color_id, depth_id, *transform, rig.poses_of),
        )

    def _execute(self, sql: str, parameters: tuple = ()) -> sqlite3.Cursor:
        try:
            return self.connection.execute(sql, parameters)
        except SQLITE_ERRORS as error:
            raise DatabaseError(f"{self.path}: cannot write ({error})") from None
        except OverflowError as error:
            raise DatabaseError(f"{self.path}: a value is out of range ({error})") from None

    def add_landmark(self, landmark: Landmark, source: str) -> None:
        where = f"{self.path}: landmark {landmark.id}"
        try:
            landmark_id_of(operator.index(landmark.id), where)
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
            f"INSERT INTO landmarks ({LANDMARK_COLUMNS}) VALUES ({', '.join('?' * 15)})",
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
            counts[landmark_id] = count_of(count, MAX_KEYPOINTS, where, "num_keypoints")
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
            count = count_of(count, MAX_KEYPOINTS, where, "num_keypoints")
            yield (
                landmark_id,
                decode_array(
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
        camera_of_row((0, *values), f"{self.path}: camera {camera}")
        if camera not in self._cameras:
            camera_id = max(self._cameras.values(), default=0) + 1
            self._execute(
                f"INSERT INTO cameras ({CAMERA_COLUMNS}) VALUES ({', '.join('?' * 12)})",
                (camera_id, *values),
            )
            self._cameras[camera] = camera_id
        return self._cameras[camera]
