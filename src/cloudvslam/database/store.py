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
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from cloudvslam.config import FeatureSettings, KeyframeSettings
from cloudvslam.database.schema import (
    APPLICATION_ID,
    CREATE_STATEMENTS,
    DESCRIPTOR_DTYPE,
    KEYPOINT_DTYPE,
    POINT_DTYPE,
    SCHEMA_VERSION,
)
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import pose_from_tum, tum_from_pose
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
        self._cameras: dict[Camera, int] = {}
        self._count = 0
        self._temporary: Path | None = None
        self._connection: sqlite3.Connection | None = None

    def __enter__(self) -> DatabaseWriter:
        handle, name = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent
        )
        os.close(handle)
        self._temporary = Path(name)
        self._connection = sqlite3.connect(self._temporary)
        self._connection.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        self._connection.execute("BEGIN")
        for statement in CREATE_STATEMENTS:
            self._connection.execute(statement)
        return self

    def add(self, landmark: Landmark, source: str = "") -> None:
        """Add one landmark (its id is kept; ids must be unique)."""
        assert self._connection is not None, "use DatabaseWriter as a context manager"
        camera_id = self._camera_id(landmark.camera)
        features = landmark.features
        points = None
        if landmark.points_world is not None:
            points = np.ascontiguousarray(landmark.points_world, dtype=POINT_DTYPE).tobytes()
        values = tum_from_pose(landmark.world_from_cam)
        self._connection.execute(
            f"INSERT INTO landmarks ({_LANDMARK_COLUMNS}) VALUES ({', '.join('?' * 15)})",
            (
                int(landmark.id),
                int(landmark.timestamp_ns),
                camera_id,
                *map(float, values),
                len(features),
                np.ascontiguousarray(features.keypoints_uv, dtype=KEYPOINT_DTYPE).tobytes(),
                np.ascontiguousarray(features.descriptors, dtype=DESCRIPTOR_DTYPE).tobytes(),
                points,
                source,
            ),
        )
        self._count += 1

    def __exit__(self, exc_type: object, exc: object, traceback: object) -> None:
        assert self._connection is not None and self._temporary is not None
        try:
            if exc_type is None:
                for key, value in self._metadata.items():
                    self._connection.execute("INSERT INTO metadata VALUES (?, ?)", (key, value))
                self._connection.execute(
                    "INSERT INTO metadata VALUES ('landmark_count', ?)", (str(self._count),)
                )
                self._connection.commit()
            else:
                self._connection.rollback()
        finally:
            self._connection.close()
        if exc_type is None:
            os.replace(self._temporary, self.path)
            logger.info("wrote %d landmarks to %s", self._count, self.path)
        else:
            with contextlib.suppress(FileNotFoundError):
                self._temporary.unlink()

    def _camera_id(self, camera: Camera) -> int:
        assert self._connection is not None
        if camera not in self._cameras:
            camera_id = len(self._cameras) + 1
            self._connection.execute(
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
