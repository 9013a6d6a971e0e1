"""The landmark store: one SQLite file with a schema version and the feature settings.

A database is written to a temporary file next to its destination inside one transaction and
renamed into place when complete, so an interrupted build leaves no half database behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sqlite3
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
from cloudvslam.database.schema import (
    APPLICATION_ID,
    CREATE_STATEMENTS,
    DESCRIPTOR_DTYPE,
    KEYPOINT_DTYPE,
    POINT_DTYPE,
    SCHEMA_VERSION,
    WORD_DTYPE,
)
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import pose_from_tum, tum_from_pose
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary, train_vocabulary
from cloudvslam.types import DESCRIPTOR_BYTES, Camera, Features, Landmark

logger = logging.getLogger(__name__)

_LANDMARK_COLUMNS = (
    "id, timestamp_ns, camera_id, tx, ty, tz, qx, qy, qz, qw, "
    "num_keypoints, keypoints, descriptors, points, source"
)


class LandmarkDatabase:
    """Read access to a landmark database file.

    Opening checks the file is a cloudvslam database of the version this code reads.

    Args:
        path: The ``.db`` file.

    Raises:
        DatabaseError: If the file is missing, not SQLite, not ours, or of another version.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatabaseError(f"{self.path}: no such database file")
        try:
            # Read-only URI: opening never creates or modifies the file.
            self._connection = sqlite3.connect(
                f"file:{self.path.resolve()}?mode=ro", uri=True, check_same_thread=False
            )
            self.metadata = dict(self._connection.execute("SELECT key, value FROM metadata"))
            application_id = self._connection.execute("PRAGMA application_id").fetchone()[0]
        except sqlite3.DatabaseError as error:
            raise DatabaseError(f"{self.path}: not a cloudvslam database ({error})") from None
        if application_id != APPLICATION_ID or "schema_version" not in self.metadata:
            raise DatabaseError(f"{self.path}: SQLite file, but not a cloudvslam database")
        version = self.metadata["schema_version"]
        if version != str(SCHEMA_VERSION):
            raise DatabaseError(
                f"{self.path}: database schema version {version}, this cloudvslam reads "
                f"version {SCHEMA_VERSION}; rebuild it with `cloudvslam build-db`"
            )
        try:
            self.feature_settings = FeatureSettings.model_validate_json(self.metadata["features"])
            self.keyframe_settings = KeyframeSettings.model_validate_json(
                self.metadata.get("keyframes", "{}")
            )
            self.cameras = {
                row[0]: Camera(*row[1:])
                for row in self._connection.execute(
                    "SELECT id, width, height, fx, fy, cx, cy FROM cameras"
                )
            }
        except (sqlite3.DatabaseError, KeyError, ValueError) as error:
            raise DatabaseError(f"{self.path}: corrupt metadata ({error})") from None

    def close(self) -> None:
        self._connection.close()

    def __enter__(self) -> LandmarkDatabase:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __len__(self) -> int:
        return self._query("SELECT COUNT(*) FROM landmarks")[0][0]

    def landmark_ids(self) -> np.ndarray:
        """(L,) int64 ids in ascending order."""
        rows = self._query("SELECT id FROM landmarks ORDER BY id")
        return np.array([row[0] for row in rows], dtype=np.int64)

    def poses(self) -> tuple[np.ndarray, np.ndarray]:
        """Ids (L,) int64 and ``world_from_cam`` (L, 4, 4) of all landmarks, by ascending id."""
        rows = self._query("SELECT id, tx, ty, tz, qx, qy, qz, qw FROM landmarks ORDER BY id")
        ids = np.array([row[0] for row in rows], dtype=np.int64)
        poses = np.array([pose_from_tum(np.array(row[1:])) for row in rows]).reshape(-1, 4, 4)
        return ids, poses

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
        """All landmarks by ascending id, decoded in batches."""
        last = -(2**63)
        while True:
            rows = self._query(
                f"SELECT {_LANDMARK_COLUMNS} FROM landmarks WHERE id > ? ORDER BY id LIMIT ?",
                (last, batch),
            )
            if not rows:
                return
            for row in rows:
                yield self._decode(row)
            last = rows[-1][0]

    def vocabulary(self) -> Vocabulary | None:
        """The stored vocabulary tree, or None if the database has none.

        Raises:
            DatabaseError: If its arrays are corrupt.
        """
        rows = self._query(
            "SELECT branching, depth, node_count, centroids, children, words FROM vocabulary"
        )
        if not rows:
            return None
        branching, depth, count, centroids, children, words = rows[0]
        where = f"{self.path}: vocabulary"
        return Vocabulary(
            branching=branching,
            depth=depth,
            centroids=_decode_array(
                centroids, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "centroids"
            ),
            children=_decode_array(children, WORD_DTYPE, (count, branching), where, "children"),
            word_of_node=_decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0],
        )

    def word_histograms(self) -> tuple[np.ndarray, list[WordHistogram]]:
        """Ids (ascending) and word histograms of the indexed landmarks.

        Raises:
            DatabaseError: If a row is corrupt.
        """
        ids, histograms = [], []
        for landmark_id, count, words, counts in self._query(
            "SELECT landmark_id, word_count, words, counts FROM landmark_words ORDER BY landmark_id"
        ):
            where = f"{self.path}: words of landmark {landmark_id}"
            ids.append(landmark_id)
            histograms.append(
                WordHistogram(
                    _decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0],
                    _decode_array(counts, WORD_DTYPE, (count, 1), where, "counts")[:, 0],
                )
            )
        return np.array(ids, dtype=np.int64), histograms

    def integrity_problems(self) -> list[str]:
        """SQLite's own integrity check; an empty list when the file is sound."""
        rows = self._query("PRAGMA integrity_check")
        return [] if rows == [("ok",)] else [row[0] for row in rows]

    def _query(self, sql: str, parameters: tuple = ()) -> list[tuple]:
        try:
            return self._connection.execute(sql, parameters).fetchall()
        except sqlite3.DatabaseError as error:
            raise DatabaseError(f"{self.path}: cannot read ({error})") from None

    def _decode(self, row: tuple) -> Landmark:
        (landmark_id, timestamp_ns, camera_id, *pose_values) = row[:10]
        count, keypoints, descriptors, points, _source = row[10:]
        where = f"{self.path}: landmark {landmark_id}"
        if camera_id not in self.cameras:
            raise DatabaseError(f"{where}: unknown camera {camera_id}")
        try:
            world_from_cam = pose_from_tum(np.array(pose_values, dtype=np.float64))
        except ValueError as error:
            raise DatabaseError(f"{where}: bad pose ({error})") from None
        features = Features(
            keypoints_uv=_decode_array(keypoints, KEYPOINT_DTYPE, (count, 2), where, "keypoints"),
            descriptors=_decode_array(
                descriptors, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "descriptors"
            ),
        )
        points_world = None
        if points is not None:
            points_world = _decode_array(points, POINT_DTYPE, (count, 3), where, "points")
        return Landmark(
            id=landmark_id,
            timestamp_ns=timestamp_ns,
            world_from_cam=world_from_cam,
            camera=self.cameras[camera_id],
            features=features,
            points_world=points_world,
        )


class DatabaseWriter:
    """Writes a new database atomically: use as a context manager, add landmarks, commit on exit.

    On an exception (or Ctrl-C) inside the ``with`` block nothing is left at ``path``.

    Args:
        path: Destination file.
        features: The ORB settings every landmark was extracted with.
        keyframes: The keyframe settings, stored for ``db info``.
        extra_metadata: Further key/value pairs (source dataset, frame range...).
        overwrite: Replace an existing file; otherwise an existing file is an error.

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
    ) -> None:
        self.path = Path(path)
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
        self._rows: _RowWriter | None = None

    def __enter__(self) -> DatabaseWriter:
        handle, name = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent
        )
        os.close(handle)
        self._temporary = Path(name)
        connection = sqlite3.connect(self._temporary)
        connection.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        connection.execute("BEGIN")
        for statement in CREATE_STATEMENTS:
            connection.execute(statement)
        self._rows = _RowWriter(connection)
        return self

    @property
    def rows(self) -> _RowWriter:
        assert self._rows is not None, "use DatabaseWriter as a context manager"
        return self._rows

    def add(self, landmark: Landmark, source: str = "") -> None:
        """Add one landmark (its id is kept; ids must be unique)."""
        self.rows.add_landmark(landmark, source)

    def index(
        self, settings: VocabularySettings, progress: ProgressCallback | None = None
    ) -> Vocabulary:
        """Train the vocabulary on the landmarks added so far and index each of them."""
        return index_landmarks(self.rows, settings, progress)

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        assert self._rows is not None and self._temporary is not None
        connection = self._rows.connection
        try:
            if exc_type is None:
                self._metadata["landmark_count"] = str(self._rows.count_landmarks())
                for key, value in self._metadata.items():
                    connection.execute("INSERT INTO metadata VALUES (?, ?)", (key, value))
                connection.commit()
            else:
                connection.rollback()
        finally:
            connection.close()
        if exc_type is None:
            os.replace(self._temporary, self.path)
            logger.info("wrote %s", self.path)
        else:
            with contextlib.suppress(FileNotFoundError):
                self._temporary.unlink()


class DatabaseAppender:
    """Adds landmarks to an existing database in one SQLite transaction.

    New landmarks get ids after the largest one and are indexed with the stored vocabulary
    (if any), so the bag-of-words index stays complete without retraining. On an exception
    the transaction is rolled back and the file is as before.

    Raises:
        DatabaseError: If the file is not a database of this version.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with LandmarkDatabase(self.path) as database:  # validates file and version
            self.feature_settings = database.feature_settings
            self.vocabulary = database.vocabulary()
            ids = database.landmark_ids()
        self.next_id = int(ids.max()) + 1 if len(ids) else 0
        self._rows: _RowWriter | None = None

    def __enter__(self) -> DatabaseAppender:
        connection = sqlite3.connect(self.path, isolation_level=None)
        connection.execute("BEGIN IMMEDIATE")
        self._rows = _RowWriter(connection)
        return self

    def add(self, landmark: Landmark, source: str = "") -> None:
        """Add one landmark with ``landmark.id`` (use ``next_id``) and index its words."""
        assert self._rows is not None, "use DatabaseAppender as a context manager"
        self._rows.add_landmark(landmark, source)
        if self.vocabulary is not None:
            self._rows.add_words(
                landmark.id,
                WordHistogram.of(self.vocabulary.quantize(landmark.features.descriptors)),
            )
        self.next_id = max(self.next_id, landmark.id + 1)

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        assert self._rows is not None
        connection = self._rows.connection
        try:
            if exc_type is None:
                connection.execute(
                    "UPDATE metadata SET value = ? WHERE key = 'landmark_count'",
                    (str(self._rows.count_landmarks()),),
                )
                connection.execute("COMMIT")
            else:
                connection.execute("ROLLBACK")
        except sqlite3.DatabaseError as error:
            raise DatabaseError(f"{self.path}: cannot write ({error})") from None
        finally:
            connection.close()


ProgressCallback = Callable[[str, int, int], None]


def index_landmarks(
    rows: _RowWriter, settings: VocabularySettings, progress: ProgressCallback | None = None
) -> Vocabulary:
    """Train a vocabulary on a sample of the landmarks' descriptors, store it, index them all.

    Args:
        rows: Writer inside an open transaction.
        settings: Tree shape, sample size, seed.
        progress: Called with (phase, done, total).
    """
    counts = dict(rows.connection.execute("SELECT id, num_keypoints FROM landmarks").fetchall())
    total = int(sum(counts.values()))
    if total == 0:
        raise DatabaseError("cannot train a vocabulary: the database has no descriptors")
    rng = np.random.default_rng(settings.seed)
    sample_size = min(total, settings.max_training_descriptors)
    chosen = np.sort(rng.choice(total, size=sample_size, replace=False))
    sample, offset = [], 0
    for _, descriptors in rows.iter_descriptors():
        local = chosen[(chosen >= offset) & (chosen < offset + len(descriptors))] - offset
        sample.append(descriptors[local])
        offset += len(descriptors)
    depth = settings.depth or automatic_depth(total, sample_size, settings.branching)
    vocabulary = train_vocabulary(
        np.concatenate(sample),
        settings.branching,
        depth,
        settings.iterations,
        settings.seed,
        progress=(lambda done, levels: progress("vocabulary levels", done, levels))
        if progress
        else None,
    )
    rows.set_vocabulary(vocabulary, trained_on=sample_size)
    for done, (landmark_id, descriptors) in enumerate(list(rows.iter_descriptors()), start=1):
        rows.add_words(landmark_id, WordHistogram.of(vocabulary.quantize(descriptors)))
        if progress:
            progress("indexing landmarks", done, len(counts))
    return vocabulary


def automatic_depth(total_descriptors: int, training_descriptors: int, branching: int) -> int:
    """Levels giving about one word per 20 map descriptors and 5 training descriptors per word
    (deep enough to separate places, shallow enough that words are trained), within 2..6."""
    target_words = max(branching, min(total_descriptors / 20, training_descriptors / 5))
    return int(np.clip(round(np.log(target_words) / np.log(branching)), 2, 6))


def reindex_database(
    path: Path, settings: VocabularySettings, progress: ProgressCallback | None = None
) -> Vocabulary:
    """Retrain the vocabulary of an existing database and re-index every landmark, atomically.

    Raises:
        DatabaseError: If the file is not a database of this version.
    """
    LandmarkDatabase(path).close()  # validates file and version
    connection = sqlite3.connect(path, isolation_level=None)
    try:
        connection.execute("BEGIN IMMEDIATE")
        vocabulary = index_landmarks(_RowWriter(connection), settings, progress)
        connection.execute("COMMIT")
        return vocabulary
    except BaseException:
        connection.execute("ROLLBACK")
        raise
    finally:
        connection.close()


class _RowWriter:
    """Inserts rows through one open connection (inside its caller's transaction)."""

    def __init__(self, connection: sqlite3.Connection) -> None:
        self.connection = connection
        self._cameras = {
            Camera(*row[1:]): row[0]
            for row in connection.execute("SELECT id, width, height, fx, fy, cx, cy FROM cameras")
        }

    def add_landmark(self, landmark: Landmark, source: str) -> None:
        features = landmark.features
        points = None
        if landmark.points_world is not None:
            points = np.ascontiguousarray(landmark.points_world, dtype=POINT_DTYPE).tobytes()
        values = tum_from_pose(landmark.world_from_cam)
        self.connection.execute(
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
        self.connection.execute(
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
        self.connection.execute("DELETE FROM vocabulary")
        self.connection.execute("DELETE FROM landmark_words")
        self.connection.execute(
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

    def iter_descriptors(self) -> Iterator[tuple[int, np.ndarray]]:
        """(landmark id, descriptors) of every landmark written so far, by ascending id."""
        for landmark_id, count, blob in self.connection.execute(
            "SELECT id, num_keypoints, descriptors FROM landmarks ORDER BY id"
        ):
            yield landmark_id, np.frombuffer(blob, dtype=np.uint8).reshape(count, DESCRIPTOR_BYTES)

    def count_landmarks(self) -> int:
        return self.connection.execute("SELECT COUNT(*) FROM landmarks").fetchone()[0]

    def _camera_id(self, camera: Camera) -> int:
        if camera not in self._cameras:
            camera_id = max(self._cameras.values(), default=0) + 1
            self.connection.execute(
                "INSERT INTO cameras VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    camera_id,
                    camera.width,
                    camera.height,
                    camera.fx,
                    camera.fy,
                    camera.cx,
                    camera.cy,
                ),
            )
            self._cameras[camera] = camera_id
        return self._cameras[camera]


def _decode_array(
    blob: bytes, dtype: str, shape: tuple[int, int], where: str, name: str
) -> np.ndarray:
    expected = shape[0] * shape[1] * np.dtype(dtype).itemsize
    if not isinstance(blob, bytes) or len(blob) != expected:
        size = len(blob) if isinstance(blob, bytes) else type(blob).__name__
        raise DatabaseError(f"{where}: {name} blob has {size} bytes, expected {expected}")
    return np.frombuffer(blob, dtype=dtype).reshape(shape).astype(dtype.lstrip("<"), copy=True)


def read_metadata_json(database: LandmarkDatabase, key: str) -> dict:
    """A JSON-valued metadata entry, or an empty dict."""
    text = database.metadata.get(key)
    return json.loads(text) if text else {}
