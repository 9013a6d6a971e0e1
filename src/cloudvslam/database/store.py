"""The landmark store: one SQLite file with a schema version and the feature settings; this
module reads it (``files`` opens and publishes, ``writer`` writes, ``rows`` checks rows).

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

import json
import logging
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database.files import SQLITE_ERRORS, connect, journal_path, recover_hot_journal
from cloudvslam.database.rows import (
    CAMERA_COLUMNS,
    LANDMARK_COLUMNS,
    RIG_COLUMNS,
    camera_of_row,
    count_of,
    decode_array,
    histogram_of_row,
    is_integer,
    landmark_id_of,
    pose_of_row,
    rig_of_rows,
    vocabulary_of_row,
)
from cloudvslam.database.schema import (
    APPLICATION_ID,
    DESCRIPTOR_DTYPE,
    KEYPOINT_DTYPE,
    MAX_COORDINATE,
    MAX_IMAGE_SIDE,
    MAX_KEYPOINTS,
    POINT_DTYPE,
    SCHEMA_VERSION,
)
from cloudvslam.errors import DatabaseError
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import (
    DESCRIPTOR_BYTES,
    CameraRig,
    Features,
    Landmark,
)

logger = logging.getLogger(__name__)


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
            row[0]: camera_of_row(row, f"{self.path}: table cameras, row {row[0]!r}")
            for row in self._scan(
                f"SELECT {CAMERA_COLUMNS} FROM cameras ORDER BY id", (), "cameras"
            )
        }
        self.rig: CameraRig | None = rig_of_rows(
            self._query(f"SELECT {RIG_COLUMNS} FROM rig LIMIT 2"),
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
            except SQLITE_ERRORS as error:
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
            except SQLITE_ERRORS as error:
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
            landmark_id_of(landmark_id, f"{self.path}: table landmarks")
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
            ids.append(landmark_id_of(row[0], where))
            poses.append(self._color_pose(pose_of_row(row[1:], where)))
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
            f"SELECT {LANDMARK_COLUMNS} FROM landmarks WHERE id = ?", (int(landmark_id),)
        )
        if not rows:
            raise DatabaseError(f"{self.path}: no landmark with id {landmark_id}")
        return self._decode(rows[0])

    def iter_landmarks(self, batch: int = 256) -> Iterator[Landmark]:
        """All landmarks by ascending id, decoded (and checked) in batches."""
        last = -(2**63)
        while True:
            rows = self._scan(
                f"SELECT {LANDMARK_COLUMNS} FROM landmarks WHERE id > ? ORDER BY id LIMIT ?",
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
                vocabulary_of_row(rows[0], f"{self.path}: table vocabulary") if rows else None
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
            histograms.append(histogram_of_row(count, words, counts, vocabulary.num_words, where))
            ids.append(landmark_id)
        return np.array(ids, dtype=np.int64), histograms

    def integrity_problems(self) -> list[str]:
        """SQLite's own integrity check; an empty list when the file is sound."""
        rows = self._query("PRAGMA integrity_check")
        return [] if rows == [("ok",)] else [str(row[0]) for row in rows]

    def _query(self, sql: str, parameters: tuple = ()) -> list[tuple]:
        try:
            return self._connection.execute(sql, parameters).fetchall()
        except SQLITE_ERRORS as error:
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
                if rows and not (is_integer(row[0]) and row[0] > rows[-1][0]):
                    raise DatabaseError(
                        f"{self.path}: table {table}: row {row[0]!r} repeated or out of order "
                        "(corrupt file)"
                    )
                rows.append(row)
        except SQLITE_ERRORS as error:
            raise DatabaseError(f"{self.path}: cannot read ({error})") from None
        return rows

    def _decode(self, row: tuple) -> Landmark:
        (landmark_id, timestamp_ns, camera_id, *pose_values) = row[:10]
        count, keypoints, descriptors, points, _source = row[10:]
        where = f"{self.path}: table landmarks, landmark {landmark_id!r}"
        landmark_id = landmark_id_of(landmark_id, where)
        if not is_integer(timestamp_ns):
            raise DatabaseError(f"{where}: timestamp_ns {timestamp_ns!r} is not an integer")
        if camera_id not in self.cameras:
            raise DatabaseError(f"{where}: unknown camera {camera_id!r}")
        world_from_cam = self._color_pose(pose_of_row(pose_values, where))
        count = count_of(count, MAX_KEYPOINTS, where, "num_keypoints")
        keypoints_uv = decode_array(keypoints, KEYPOINT_DTYPE, (count, 2), where, "keypoints")
        if not (np.abs(keypoints_uv) <= MAX_IMAGE_SIDE).all():
            raise DatabaseError(f"{where}: keypoints are not finite pixel coordinates")
        features = Features(
            keypoints_uv=keypoints_uv,
            descriptors=decode_array(
                descriptors, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "descriptors"
            ),
        )
        points_world = None
        if points is not None:
            points_world = decode_array(points, POINT_DTYPE, (count, 3), where, "points")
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
