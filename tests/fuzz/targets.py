"""Fuzz targets: every parser and decoder of cloudvslam, with a hypothesis strategy for its input.

The property of a target: fed anything, the code under test raises only the errors it
documents (``CloudVslamError`` subclasses; ``ValueError`` for the two flag parsers, which the
CLI turns into ``ConfigError``), never anything else; round-trip targets check that valid
inputs come back unchanged. ``tests/fuzz/test_fuzz.py`` runs a fast subset of every target
in the normal test run; ``bench/bench_fuzz.py`` runs them long and times the slowest input.

Inputs mix three kinds: well-formed values (so that the deep parts of a parser are reached),
values at the edge of their type (``1e308``, ``nan``, 5000 digits, int64 limits), and noise.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import sqlite3
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
from hypothesis import strategies as st

from cloudvslam.errors import CloudVslamError
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw

# Text of numbers at the edge of their type.
EDGE_NUMBERS = [
    "0",
    "-0",
    "1e308",
    "-1e308",
    "1e309",
    "9e18",
    "9223372036854775807",
    "9223372036854775808",
    "-9223372036854775809",
    "1e-400",
    "5e-324",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-inf",
    "Infinity",
    "1" * 5000,
    "1" + "0" * 400,
    "0." + "0" * 300 + "1",
    "1e999999999",
    "1e9999999999999999999999",
    "-1e-999999999",
    "1_000",
    "0x10",
    "1.5e2",
    "4294967296",
    "18446744073709551616",
    "",
    "+",
    "-",
    ".",
    "e5",
    "١٢٣",  # Arabic-Indic digits: float() accepts them
]


def numbers_as_text() -> st.SearchStrategy[str]:
    return st.one_of(
        st.sampled_from(EDGE_NUMBERS),
        st.floats(allow_nan=True, allow_infinity=True).map(repr),
        st.integers(min_value=-(2**70), max_value=2**70).map(str),
        st.decimals(allow_nan=True, allow_infinity=True).map(str),
        st.floats(min_value=-1e4, max_value=1e4).map(lambda value: f"{value:.6f}"),
    )


def noise_text(max_size: int = 40) -> st.SearchStrategy[str]:
    return st.text(max_size=max_size)


def short(value: object, limit: int = 90) -> str:
    """A one-line description of an input for the bench's table."""
    text = " ".join(repr(value).split())
    return text if len(text) <= limit else text[: limit - 14] + f"... ({len(text)} chars)"


@dataclass
class Target:
    """A parser or decoder under test.

    Attributes:
        name: Short name for tables.
        strategy: Hypothesis strategy of inputs.
        check: Feeds one input to the code under test (and checks round trips).
        allowed: The exception types the code may raise on bad input.
        describe: One line about an input.
    """

    name: str
    strategy: st.SearchStrategy
    check: Callable[[object], None]
    allowed: tuple[type[BaseException], ...] = (CloudVslamError,)
    describe: Callable[[object], str] = short

    def run(self, value: object) -> None:
        """Raises only what is not allowed (the property's violations)."""
        with contextlib.suppress(*self.allowed):
            self.check(value)


# Inputs become files in memory where possible: thousands of small files per target.
_SCRATCH = "/dev/shm" if Path("/dev/shm").is_dir() and os.access("/dev/shm", os.W_OK) else None


def _temporary_folder() -> tempfile.TemporaryDirectory:
    return tempfile.TemporaryDirectory(prefix="cloudvslam-fuzz-", dir=_SCRATCH)


def _connect_for_mutation(path: Path) -> sqlite3.Connection:
    connection = sqlite3.connect(path)
    connection.execute("PRAGMA synchronous = OFF")  # a scratch copy: no need to wait for disk
    return connection


def _file_content() -> st.SearchStrategy[bytes]:
    """Bytes of a text file: mostly UTF-8 text, sometimes not."""
    return st.one_of(
        st.text(max_size=200).map(str.encode),
        st.binary(max_size=200),
    )


# Dataset text files.


def _list_line() -> st.SearchStrategy[str]:
    return st.one_of(
        st.tuples(numbers_as_text(), st.sampled_from(["rgb/a.png", "depth/b.png", "x y"])).map(
            " ".join
        ),
        st.sampled_from(["# comment", "", "   ", "#", "1305031102.175304 rgb/1.png"]),
        noise_text(),
    )


def _file_lines(line: st.SearchStrategy[str]) -> st.SearchStrategy[bytes]:
    return st.one_of(
        st.lists(line, max_size=6).map(lambda lines: "\n".join(lines).encode()),
        _file_content(),
    )


def check_file_list(content: bytes) -> None:
    from cloudvslam.datasets.tum import read_file_list

    with _temporary_folder() as folder:
        path = Path(folder) / "rgb.txt"
        path.write_bytes(content)
        for entry in read_file_list(path):
            assert isinstance(entry.timestamp_ns, int) and abs(entry.timestamp_ns) < 2**63


def _trajectory_line() -> st.SearchStrategy[str]:
    return st.one_of(
        st.lists(numbers_as_text(), min_size=8, max_size=8).map(" ".join),
        st.tuples(
            numbers_as_text(),
            st.lists(st.floats(-10, 10).map(str), min_size=7, max_size=7).map(" ".join),
        ).map(" ".join),
        st.lists(numbers_as_text(), max_size=10).map(" ".join),
        noise_text(),
    )


def check_trajectory(content: bytes) -> None:
    from cloudvslam.datasets.tum import read_trajectory

    with _temporary_folder() as folder:
        path = Path(folder) / "groundtruth.txt"
        path.write_bytes(content)
        stamps, poses = read_trajectory(path)
        assert stamps.dtype == np.int64 and np.all(np.isfinite(poses))


@st.composite
def _valid_tum_files(draw) -> dict[str, bytes]:
    """rgb.txt, depth.txt and groundtruth.txt of one small valid sequence."""
    stamps = sorted(draw(st.lists(st.floats(0.0, 2e9), min_size=1, max_size=6, unique=True)))
    poses = [
        " ".join(
            f"{value:.4f}" for value in draw(st.lists(st.floats(-10, 10), min_size=7, max_size=7))
        )
        for _ in stamps
    ]
    return {
        "rgb.txt": "\n".join(f"{stamp:.6f} rgb/a.png" for stamp in stamps).encode(),
        "depth.txt": "\n".join(f"{stamp:.6f} depth/b.png" for stamp in stamps).encode(),
        "groundtruth.txt": "\n".join(
            f"{stamp:.6f} {pose}" for stamp, pose in zip(stamps, poses, strict=True)
        ).encode(),
    }


@st.composite
def _tum_folder(draw) -> dict[str, bytes]:
    valid = draw(_valid_tum_files())
    if draw(st.booleans()):  # a whole valid folder, so that the reader's success path runs
        camera = draw(_valid_camera_fields())
        return {**valid, "camera.json": json.dumps(camera).encode()}
    return {
        "rgb.txt": draw(st.one_of(st.just(valid["rgb.txt"]), _file_lines(_list_line()))),
        "depth.txt": draw(st.one_of(st.just(valid["depth.txt"]), _file_lines(_list_line()))),
        "groundtruth.txt": draw(
            st.one_of(st.just(valid["groundtruth.txt"]), _file_lines(_trajectory_line()))
        ),
        "camera.json": draw(
            st.one_of(
                _valid_camera_fields().map(lambda data: json.dumps(data).encode()),
                _camera_json(),
            )
        ),
    }


def check_tum_folder(files: dict[str, bytes]) -> None:
    from cloudvslam.datasets.tum import TumDataset

    with _temporary_folder() as folder:
        root = Path(folder)
        (root / "rgb").mkdir()
        cv2.imwrite(str(root / "rgb" / "a.png"), np.zeros((8, 8, 3), np.uint8))
        for name, content in files.items():
            (root / name).write_bytes(content)
        dataset = TumDataset(root)
        for index in range(len(dataset)):
            dataset.timestamp_ns(index)
            dataset.ground_truth(index)
            with contextlib.suppress(CloudVslamError):
                dataset.load_frame(index)


@st.composite
def _valid_pose_entries(draw) -> list[list[str]]:
    """A rigid 4x4 pose as the 7-Scenes files write it (rows of 6-decimal numbers)."""
    quaternion = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
    if np.linalg.norm(quaternion) < 1e-3:
        quaternion = np.array([0.0, 0.0, 0.0, 1.0])
    translation = draw(st.lists(st.floats(-100.0, 100.0), min_size=3, max_size=3))
    pose = pose_from_rt(rotation_from_quat_xyzw(quaternion), translation)
    return [[f"{value:.6f}" for value in row] for row in pose]


@st.composite
def _pose_entry_changed(draw) -> list[list[str]]:
    rows = draw(_valid_pose_entries())
    row, column = draw(st.integers(0, 3)), draw(st.integers(0, 3))
    rows[row][column] = draw(numbers_as_text())
    return rows


def _pose_file() -> st.SearchStrategy[bytes]:
    row = st.lists(numbers_as_text(), min_size=3, max_size=5).map(" ".join)
    identity = ["1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"]

    def text(rows: list[list[str]]) -> bytes:
        return "\n".join(" ".join(entries) for entries in rows).encode()

    return st.one_of(
        _valid_pose_entries().map(text),
        _pose_entry_changed().map(text),
        st.lists(st.one_of(row, st.sampled_from(identity)), max_size=6).map(
            lambda rows: "\n".join(rows).encode()
        ),
        st.integers(0, 3).map(
            lambda i: "\n".join([*identity[:i], "x", *identity[i + 1 :]]).encode()
        ),
        _file_content(),
    )


# A black frame of the 7-Scenes colour camera's size (the reader checks the images' size
# against its rig before any pose is read), encoded once.
_SEVEN_SCENES_FRAME = cv2.imencode(".png", np.zeros((480, 640, 3), np.uint8))[1].tobytes()


def check_pose_file(content: bytes) -> None:
    from cloudvslam.datasets.seven_scenes import SevenScenesDataset

    with _temporary_folder() as folder:
        root = Path(folder)
        (root / "frame-000000.color.png").write_bytes(_SEVEN_SCENES_FRAME)
        (root / "frame-000000.pose.txt").write_bytes(content)
        pose = SevenScenesDataset(root).ground_truth(0)
        assert pose is not None and pose.shape == (4, 4) and np.all(np.isfinite(pose))


_JSON_LEAF = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=10),
)


def _valid_camera_fields() -> st.SearchStrategy[dict]:
    """A camera.json object the reader must accept."""
    positive = st.floats(1e-3, 1e5)
    return st.fixed_dictionaries(
        {
            "width": st.integers(1, 4096),
            "height": st.integers(1, 4096),
            "fx": positive,
            "fy": positive,
            "cx": st.floats(-1e4, 1e4),
            "cy": st.floats(-1e4, 1e4),
        },
        optional={name: st.floats(-2.0, 2.0) for name in ("k1", "k2", "p1", "p2", "k3")},
    )


@st.composite
def _one_field_changed(draw, valid: st.SearchStrategy[dict]) -> dict:
    """A valid object with one field removed or given any JSON value: the reader's checks one
    at a time, next to inputs that pass them all."""
    fields = dict(draw(valid))
    name = draw(st.sampled_from(sorted(fields)))
    if draw(st.booleans()):
        del fields[name]
    else:
        fields[name] = draw(_JSON_LEAF)
    return fields


def _camera_json() -> st.SearchStrategy[bytes]:
    value = st.one_of(
        st.integers(-10, 5000), st.floats(allow_nan=True, allow_infinity=True), _JSON_LEAF
    )
    fields = st.fixed_dictionaries(
        {},
        optional={name: value for name in ("width", "height", "fx", "fy", "cx", "cy", "extra")},
    )
    return st.one_of(
        _valid_camera_fields().map(lambda data: json.dumps(data).encode()),
        _one_field_changed(_valid_camera_fields()).map(lambda data: json.dumps(data).encode()),
        fields.map(lambda data: json.dumps(data).encode()),
        st.recursive(
            _JSON_LEAF,
            lambda inner: st.lists(inner) | st.dictionaries(st.text(max_size=5), inner),
            max_leaves=10,
        ).map(lambda data: json.dumps(data).encode()),
        st.sampled_from(
            [
                b"[" * 50_000,
                b'{"width": ' + b"9" * 5000 + b"}",
                b"\xef\xbb\xbf{}",
                b'{"width": 1e400}',
            ]
        ),
        _file_content(),
    )


def check_camera_json(content: bytes) -> None:
    from cloudvslam.datasets.intrinsics import read_camera_file

    with _temporary_folder() as folder:
        path = Path(folder) / "camera.json"
        path.write_bytes(content)
        camera = read_camera_file(path)
        assert camera.width >= 1 and camera.height >= 1
        assert camera.fx > 0 and camera.fy > 0 and math.isfinite(camera.cx + camera.cy)


def _flag_text(parts: int) -> st.SearchStrategy[str]:
    separator = ":" if parts == 3 else ","
    return st.one_of(
        st.lists(st.one_of(numbers_as_text(), st.just("")), min_size=1, max_size=parts + 1).map(
            separator.join
        ),
        noise_text(),
    )


def check_frames_flag(value: tuple[str, int]) -> None:
    from cloudvslam.flags import parse_selection

    text, length = value
    selection = parse_selection(text)
    selection.indices(length)


def check_intrinsics_flag(text: str) -> None:
    from cloudvslam.flags import parse_intrinsics

    intrinsics = parse_intrinsics(text)
    if intrinsics is not None:
        assert intrinsics.fx > 0 and math.isfinite(intrinsics.cx + intrinsics.cy + intrinsics.fy)
        intrinsics.camera(640, 480)


def check_timestamp_round_trip(stamp: int) -> None:
    from cloudvslam.datasets.base import format_timestamp, parse_timestamp_ns

    assert parse_timestamp_ns(format_timestamp(stamp)) == stamp


def check_selection_round_trip(values: tuple[int | None, int | None, int | None]) -> None:
    from cloudvslam.datasets.base import FrameSelection

    selection = FrameSelection(*values)
    assert FrameSelection.parse(str(selection)) == selection


def check_camera_round_trip(values: tuple) -> None:
    from cloudvslam.datasets.intrinsics import read_camera_file, write_camera_file
    from cloudvslam.types import Camera

    camera = Camera(*values)
    with _temporary_folder() as folder:
        write_camera_file(Path(folder), camera)
        assert read_camera_file(Path(folder) / "camera.json") == camera


# The landmark database.

_BASE_DATABASE: dict[str, bytes] = {}


def base_database() -> bytes:
    """A small valid database (with a vocabulary), built once per process."""
    if "data" not in _BASE_DATABASE:
        from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
        from cloudvslam.database import DatabaseWriter
        from cloudvslam.types import Camera, Features, Landmark

        rng = np.random.default_rng(0)
        camera = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
        with _temporary_folder() as folder:
            path = Path(folder) / "map.db"
            with DatabaseWriter(path, FeatureSettings(), KeyframeSettings()) as writer:
                for i in range(4):
                    n = 30
                    points = rng.normal(size=(n, 3)).astype(np.float32)
                    points[0] = np.nan
                    writer.add(
                        Landmark(
                            i,
                            i * 500_000_000,
                            np.eye(4),
                            camera,
                            Features(
                                rng.uniform(0, 60, (n, 2)).astype(np.float32),
                                rng.integers(0, 256, (n, 32), dtype=np.uint8),
                            ),
                            points if i % 2 == 0 else None,
                        )
                    )
                writer.index(VocabularySettings(branching=3, depth=2))
            _BASE_DATABASE["data"] = path.read_bytes()
    return _BASE_DATABASE["data"]


COLUMNS = {
    "metadata": ["key", "value"],
    "cameras": ["id", "width", "height", "fx", "fy", "cx", "cy"],
    "landmarks": [
        "id",
        "timestamp_ns",
        "camera_id",
        "tx",
        "ty",
        "tz",
        "qx",
        "qy",
        "qz",
        "qw",
        "num_keypoints",
        "keypoints",
        "descriptors",
        "points",
        "source",
    ],
    "vocabulary": [
        "branching",
        "depth",
        "node_count",
        "centroids",
        "children",
        "words",
        "trained_on",
    ],
    "landmark_words": ["landmark_id", "word_count", "words", "counts"],
}

_SQL_VALUE = st.one_of(
    st.none(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.sampled_from([0, 1, -1, 2, 3, 30, 31, 2**31, 2**62, 2**63 - 1, -(2**63)]),
    st.floats(allow_nan=False, allow_infinity=True),
    st.text(max_size=20),
    st.binary(max_size=300),
    st.sampled_from(["{}", '{"n_features": 0}', "[" * 5000, "2", "null"]),
)


@st.composite
def _row_mutation(draw) -> tuple:
    table = draw(st.sampled_from(sorted(COLUMNS)))
    column = draw(st.sampled_from(COLUMNS[table]))
    kind = draw(st.sampled_from(["value", "blob bytes", "blob cut", "delete", "duplicate"]))
    row = draw(st.integers(0, 5))
    return (
        table,
        column,
        kind,
        row,
        draw(_SQL_VALUE),
        draw(st.binary(min_size=1, max_size=8)),
        draw(st.integers(0, 400)),
    )


def _mutate_rows(connection: sqlite3.Connection, mutation: tuple) -> None:
    table, column, kind, row, value, patch, position = mutation
    rowids = [r[0] for r in connection.execute(f"SELECT rowid FROM {table} ORDER BY rowid")]
    if not rowids:
        return
    rowid = rowids[row % len(rowids)]
    if kind == "delete":
        connection.execute(f"DELETE FROM {table} WHERE rowid = ?", (rowid,))
    elif kind == "duplicate" and table == "landmarks":
        with contextlib.suppress(sqlite3.IntegrityError):
            connection.execute(
                f"INSERT INTO landmarks SELECT id + 1000, {', '.join(COLUMNS['landmarks'][1:])} "
                "FROM landmarks WHERE rowid = ?",
                (rowid,),
            )
    elif kind in ("blob bytes", "blob cut"):
        (old,) = connection.execute(
            f"SELECT {column} FROM {table} WHERE rowid = ?", (rowid,)
        ).fetchone()
        if not isinstance(old, bytes):
            return
        data = bytearray(old)
        if kind == "blob cut":
            data = data[: position % (len(data) + 1)]
        elif data:
            start = position % len(data)
            data[start : start + len(patch)] = patch
        connection.execute(f"UPDATE {table} SET {column} = ? WHERE rowid = ?", (bytes(data), rowid))
    else:
        with contextlib.suppress(sqlite3.IntegrityError, OverflowError):
            connection.execute(f"UPDATE {table} SET {column} = ? WHERE rowid = ?", (value, rowid))


def read_everything(path: Path) -> None:
    """What `db info`, `localize` and `db add` read from a database."""
    from cloudvslam.database import DatabaseAppender, LandmarkDatabase, LandmarkMap
    from cloudvslam.features import FeatureExtractor
    from cloudvslam.retrieval.retriever import Retriever

    with LandmarkDatabase(path) as database:
        database.poses()
        landmarks = list(database.iter_landmarks())
        retriever = Retriever.from_database(database)
        FeatureExtractor.from_settings(database.feature_settings)
        if retriever is not None and landmarks:
            histogram = retriever.histogram(landmarks[0].features.descriptors)
            retriever.rank(histogram, 3)
    landmark_map = LandmarkMap.load(path)
    if len(landmark_map):
        landmark_map.gather(landmark_map.rows(landmark_map.ids.tolist()))
    DatabaseAppender(path)


def check_database_rows(mutations: list[tuple]) -> None:
    with _temporary_folder() as folder:
        path = Path(folder) / "map.db"
        path.write_bytes(base_database())
        connection = _connect_for_mutation(path)
        for mutation in mutations:
            _mutate_rows(connection, mutation)
        connection.commit()
        connection.close()
        read_everything(path)


@st.composite
def _file_mutation(draw) -> tuple:
    return (
        draw(st.sampled_from(["truncate", "flip", "overwrite", "append"])),
        draw(st.integers(0, 2**20)),
        draw(st.binary(min_size=1, max_size=64)),
    )


def check_database_file(mutations: list[tuple]) -> None:
    data = bytearray(base_database())
    for kind, position, patch in mutations:
        if kind == "truncate":
            data = data[: position % (len(data) + 1)]
        elif kind == "append":
            data += patch
        elif data:
            start = position % len(data)
            if kind == "flip":
                for offset, byte in enumerate(patch):
                    if start + offset < len(data):
                        data[start + offset] ^= byte
            else:
                data[start : start + len(patch)] = patch
    with _temporary_folder() as folder:
        path = Path(folder) / "map.db"
        path.write_bytes(bytes(data))
        read_everything(path)


def check_database_metadata(entries: dict[str, str]) -> None:
    with _temporary_folder() as folder:
        path = Path(folder) / "map.db"
        path.write_bytes(base_database())
        connection = _connect_for_mutation(path)
        for key, value in entries.items():
            connection.execute("INSERT OR REPLACE INTO metadata VALUES (?, ?)", (key, value))
        connection.commit()
        connection.close()
        read_everything(path)


def _metadata_entries() -> st.SearchStrategy[dict]:
    value = st.one_of(
        st.text(max_size=30),
        st.sampled_from(["2", "1", "", "{}", "null", '{"n_features": 100000000000}', "[" * 3000]),
        st.builds(
            lambda settings: json.dumps(settings),
            st.dictionaries(
                st.sampled_from(
                    [
                        "n_features",
                        "scale_factor",
                        "n_levels",
                        "fast_threshold",
                        "edge_threshold",
                        "downscale",
                    ]
                ),
                st.one_of(st.integers(-5, 2**40), st.floats(allow_nan=False)),
            ),
        ),
    )
    return st.dictionaries(
        st.sampled_from(["schema_version", "features", "keyframes", "source", "landmark_count"]),
        value,
        max_size=3,
    )


# The ROS wire format.


def _query_features() -> st.SearchStrategy:
    from cloudvslam.types import Camera, Features, QueryFeatures

    @st.composite
    def build(draw):
        count = draw(st.integers(0, 20))
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        camera = Camera(
            draw(st.integers(1, 2**32 - 1)),
            draw(st.integers(1, 2**32 - 1)),
            draw(st.floats(min_value=1e-3, max_value=1e7)),
            draw(st.floats(min_value=1e-3, max_value=1e7)),
            draw(st.floats(-1e7, 1e7)),
            draw(st.floats(-1e7, 1e7)),
        )
        return QueryFeatures(
            draw(st.integers(-(2**63), 2**63 - 1)),
            draw(st.integers(-(2**63), 2**63 - 1)),
            camera,
            Features(
                rng.uniform(-1e4, 1e4, (count, 2)).astype(np.float32),
                rng.integers(0, 256, (count, 32), dtype=np.uint8),
            ),
        )

    return build()


def _round_id() -> st.SearchStrategy:
    from cloudvslam.ros.wire import RoundId

    return st.builds(RoundId, st.integers(0, 2**64 - 1), st.integers(0, 2**64 - 1))


def _assignments() -> st.SearchStrategy:
    from cloudvslam.ros.wire import Assignment
    from cloudvslam.types import SearchTask

    task = st.builds(
        SearchTask,
        st.integers(-(2**31), 2**31 - 1),
        st.lists(st.integers(-(2**63), 2**63 - 1), max_size=5).map(tuple),
    )
    return st.lists(
        st.builds(Assignment, st.integers(0, 2**32 - 1), task, st.integers(0, 2**32 - 1)),
        max_size=4,
    )


def _task_result() -> st.SearchStrategy:
    from cloudvslam.types import Candidate, TaskResult

    @st.composite
    def candidate(draw):
        k = draw(st.integers(0, 6))
        pose = None
        if draw(st.booleans()):
            pose = np.array(draw(st.lists(st.floats(-1e6, 1e6), min_size=16, max_size=16))).reshape(
                4, 4
            )
        return Candidate(
            draw(st.integers(-(2**63), 2**63 - 1)),
            draw(st.integers(-(2**31), 2**31 - 1)),
            draw(st.integers(-(2**31), 2**31 - 1)),
            np.array(draw(st.lists(st.integers(0, 2**31 - 1), min_size=k, max_size=k)), np.int32),
            np.array(draw(st.lists(st.integers(0, 2**31 - 1), min_size=k, max_size=k)), np.int32),
            pose,
        )

    return st.builds(
        TaskResult,
        part=st.integers(-(2**31), 2**31 - 1),
        candidates=st.lists(candidate(), max_size=3),
        node=st.text(max_size=20),
        matching_ms=st.floats(allow_nan=False),
        verification_ms=st.floats(allow_nan=False),
        landmarks_searched=st.integers(0, 2**32 - 1),
        error=st.none() | st.text(max_size=20),
    )


@st.composite
def _mutated_record(draw, valid: st.SearchStrategy[bytes]) -> bytes:
    """A valid record, then byte flips, cuts, insertions; or random bytes with a magic."""
    from cloudvslam.ros.wire import ASSIGNMENT_MAGIC, FEATURES_MAGIC, RESULT_MAGIC

    if draw(st.integers(0, 4)) == 0:
        magic = draw(st.sampled_from([FEATURES_MAGIC, ASSIGNMENT_MAGIC, RESULT_MAGIC, b""]))
        return (
            magic + draw(st.sampled_from([b"\x01", b"\x02", b""])) + draw(st.binary(max_size=200))
        )
    data = bytearray(draw(valid))
    for _ in range(draw(st.integers(0, 4))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "set"]))
        position = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "flip" and data:
            data[position] ^= draw(st.integers(1, 255))
        elif kind == "cut":
            data = data[:position]
        elif kind == "insert":
            data[position:position] = draw(st.binary(min_size=1, max_size=8))
        elif data:
            data[position : position + 4] = draw(
                st.sampled_from([b"\xff\xff\xff\xff", b"\x00\x00\x00\x00", b"\xff\xff\xff\x7f"])
            )
    return bytes(data)


def _valid_features_record() -> st.SearchStrategy[bytes]:
    from cloudvslam.ros.wire import encode_features

    return st.builds(encode_features, _round_id(), _query_features())


def _valid_assignment_record() -> st.SearchStrategy[bytes]:
    from cloudvslam.ros.wire import encode_assignment

    return st.builds(encode_assignment, _round_id(), _assignments())


def _valid_result_record() -> st.SearchStrategy[bytes]:
    from cloudvslam.ros.wire import encode_result

    return st.builds(
        encode_result,
        _round_id(),
        st.integers(0, 2**32 - 1),
        st.integers(0, 2**32 - 1),
        _task_result(),
    )


def check_decode_features(data: bytes) -> None:
    from cloudvslam.ros.wire import decode_features

    decode_features(data)


def check_decode_assignment(data: bytes) -> None:
    from cloudvslam.ros.wire import decode_assignment

    decode_assignment(data)


def check_decode_result(data: bytes) -> None:
    from cloudvslam.ros.wire import decode_result

    decode_result(data)


def check_wire_round_trip(value: tuple) -> None:
    from cloudvslam.ros.wire import (
        decode_assignment,
        decode_features,
        decode_result,
        encode_assignment,
        encode_features,
        encode_result,
    )

    round_id, query, assignments, result = value
    decoded_round, decoded = decode_features(encode_features(round_id, query))
    assert decoded_round == round_id and decoded.camera == query.camera
    assert (decoded.frame_index, decoded.timestamp_ns) == (query.frame_index, query.timestamp_ns)
    np.testing.assert_array_equal(decoded.features.keypoints_uv, query.features.keypoints_uv)
    np.testing.assert_array_equal(decoded.features.descriptors, query.features.descriptors)
    assert decode_assignment(encode_assignment(round_id, assignments)) == (round_id, assignments)
    back = decode_result(encode_result(round_id, 3, 1, result)).result
    assert (back.part, back.node, back.error) == (result.part, result.node, result.error)
    assert (back.matching_ms, back.landmarks_searched) == (
        result.matching_ms,
        result.landmarks_searched,
    )
    for have, want in zip(back.candidates, result.candidates, strict=True):
        assert (have.landmark_id, have.inliers, have.matches) == (
            want.landmark_id,
            want.inliers,
            want.matches,
        )
        np.testing.assert_array_equal(have.query_indices, want.query_indices)
        assert (have.cam_from_world is None) == (want.cam_from_world is None)


def _heartbeat_text() -> st.SearchStrategy[str]:
    from cloudvslam.ros.wire import Heartbeat

    valid = st.builds(
        Heartbeat,
        worker=st.integers(0, 2**40),
        node=st.text(max_size=10),
        pid=st.integers(0, 2**31),
        connected=st.booleans(),
    ).map(Heartbeat.to_json)
    return st.one_of(
        valid,
        st.recursive(
            _JSON_LEAF,
            lambda inner: (
                st.lists(inner)
                | st.dictionaries(
                    st.sampled_from(["worker", "node", "pid", "connected", "x"]), inner
                )
            ),
            max_leaves=8,
        ).map(lambda data: json.dumps(data)),
        st.sampled_from(["[" * 100_000, '{"worker": ' + "9" * 5000 + "}", "{", ""]),
        noise_text(),
    )


def check_heartbeat(text: str) -> None:
    from cloudvslam.ros.wire import Heartbeat

    beat = Heartbeat.from_json(text)
    assert Heartbeat.from_json(beat.to_json()) == beat


# Image messages (fake message objects, as rospy or rosbags would give).


@st.composite
def _image_message(draw) -> SimpleNamespace:
    from cloudvslam.images import ENCODINGS

    integer = st.one_of(
        st.integers(-2, 40),
        st.sampled_from([2**31, 2**32 - 1, 2**63, -(2**63)]),
        st.floats(allow_nan=True),
        st.none(),
        st.text(max_size=3),
    )
    height, width = draw(st.integers(0, 12)), draw(st.integers(0, 12))
    encoding = draw(
        st.one_of(st.sampled_from(sorted(ENCODINGS)), st.text(max_size=6), st.none(), st.integers())
    )
    layout = ENCODINGS.get(encoding) if isinstance(encoding, str) else None
    pixel = layout.channels * layout.dtype.itemsize if layout else 1
    step = width * pixel + draw(st.integers(0, 3))
    size = step * height
    data = draw(
        st.one_of(
            st.binary(min_size=size, max_size=size),
            st.binary(max_size=64),
            st.lists(st.integers(-5, 300), max_size=30),
            st.just(np.zeros(size, np.uint8)),
            st.just(np.zeros(max(size // 4, 0), np.float32)),
            st.text(max_size=5),
            st.none(),
        )
    )
    message = SimpleNamespace(
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=draw(st.sampled_from([0, 1, True])),
        step=step,
        data=data,
    )
    # Sometimes one field is garbage.
    field = draw(st.sampled_from([None, "height", "width", "step", "is_bigendian"]))
    if field:
        setattr(message, field, draw(integer))
    return message


def check_image_message(message: SimpleNamespace) -> None:
    from cloudvslam.images import (
        bgr_or_grey_from_message,
        depth_from_message,
        image_from_message,
    )

    for convert in (image_from_message, bgr_or_grey_from_message, depth_from_message):
        with contextlib.suppress(CloudVslamError):
            convert(message, "fuzz")


def _encoded_image(kind: str) -> bytes:
    image = np.random.default_rng(1).integers(0, 255, (9, 7, 3), dtype=np.uint8)
    return cv2.imencode(".png" if kind == "png" else ".jpg", image)[1].tobytes()


_ENCODED = {"png": _encoded_image("png"), "jpeg": _encoded_image("jpeg")}


@st.composite
def _compressed_message(draw) -> SimpleNamespace:
    kind = draw(st.sampled_from(["png", "jpeg"]))
    data = bytearray(_ENCODED[kind])
    for _ in range(draw(st.integers(0, 3))):
        position = draw(st.integers(0, len(data) - 1))
        data[position] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    choice = draw(st.integers(0, 3))
    if choice == 0:
        data = bytearray(draw(st.binary(max_size=100)))
    elif choice == 1:  # a PNG header declaring a huge image
        data[16:24] = draw(st.binary(min_size=8, max_size=8))
    format_text = draw(
        st.one_of(
            st.sampled_from(
                ["jpeg", "png", "rgb8; jpeg compressed bgr8", "16UC1; compressedDepth", "bmp"]
            ),
            st.text(max_size=10),
            st.none(),
        )
    )
    return SimpleNamespace(
        format=format_text,
        data=draw(st.sampled_from([bytes(data), np.frombuffer(bytes(data), np.uint8)])),
    )


def check_compressed_message(message: SimpleNamespace) -> None:
    from cloudvslam.images import image_from_compressed

    image = image_from_compressed(message, "fuzz")
    assert image.dtype in (np.uint8, np.uint16) and image.ndim in (2, 3)


@st.composite
def _image_for_encoding(draw) -> tuple[str, np.ndarray, int]:
    from cloudvslam.images import ENCODINGS

    encoding = draw(st.sampled_from(sorted(ENCODINGS)))
    layout = ENCODINGS[encoding]
    shape = (draw(st.integers(1, 9)), draw(st.integers(1, 9)))
    if layout.channels > 1:
        shape = (*shape, layout.channels)
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if layout.dtype == np.float32:
        array = rng.normal(size=shape).astype(np.float32)
    else:
        array = rng.integers(
            0, np.iinfo(layout.dtype).max, size=shape, dtype=layout.dtype, endpoint=True
        )
    return encoding, array, draw(st.integers(0, 5))


def check_image_round_trip(value: tuple[str, np.ndarray, int]) -> None:
    from cloudvslam.images import fill_image_message, image_from_message

    encoding, array, padding = value
    message = SimpleNamespace(height=0, width=0, encoding="", is_bigendian=0, step=0, data=b"")
    fill_image_message(message, array, encoding, row_padding=padding)
    np.testing.assert_array_equal(image_from_message(message), array)


# The results folder.

_FRAME_LOG_HEADER: list[str] = []


def _valid_frame_log() -> str:
    from cloudvslam.results import write_frame_log
    from cloudvslam.types import LocalizationResult, PoseSource, Stage, Status

    pose = np.eye(4)
    pose[:3, 3] = [0.5, -1.0, 2.0]
    results = [
        LocalizationResult(
            3,
            1_000_000_000,
            Status.OK,
            Stage.FULL,
            2,
            30,
            7,
            55,
            80,
            900,
            pose,
            PoseSource.PNP,
            {"features": 1.5, "total": 20.25},
            False,
            0,
            "a0:w1@n",
            "",
        ),
        LocalizationResult(4, 1_033_333_333, Status.LOST, message='no candidate, with "quotes"'),
    ]
    with _temporary_folder() as folder:
        path = Path(folder) / "frames.csv"
        write_frame_log(path, results)
        return path.read_text()


@st.composite
def _frame_log(draw) -> bytes:
    rows = list(csv.reader(io.StringIO(_valid_frame_log())))
    for _ in range(draw(st.integers(0, 5))):
        row = draw(st.integers(0, len(rows) - 1))
        if draw(st.integers(0, 5)) == 0:
            rows[row] = rows[row][: draw(st.integers(0, len(rows[row])))]
            continue
        column = draw(st.integers(0, len(rows[row]) - 1)) if rows[row] else 0
        if rows[row]:
            rows[row][column] = draw(
                st.one_of(
                    numbers_as_text(),
                    noise_text(10),
                    st.sampled_from(["ok", "lost", "1", "", "\x00"]),
                )
            )
    buffer = io.StringIO()
    csv.writer(buffer).writerows(rows)
    choice = draw(st.integers(0, 6))
    if choice == 0:
        return draw(_file_content())
    if choice == 1:
        return buffer.getvalue().encode() + b"\xff\xfe"
    return buffer.getvalue().encode()


def check_frame_log(content: bytes) -> None:
    from cloudvslam.results import read_frame_log

    with _temporary_folder() as folder:
        path = Path(folder) / "frames.csv"
        path.write_bytes(content)
        for result in read_frame_log(path):
            assert abs(result.timestamp_ns) < 2**63


def check_frame_log_round_trip(values: tuple) -> None:
    from cloudvslam.results import read_frame_log, write_frame_log
    from cloudvslam.types import LocalizationResult, PoseSource

    index, stamp, status, stage, numbers, timing, message = values
    result = LocalizationResult(
        index,
        stamp,
        status,
        stage,
        *numbers,
        None,
        PoseSource.NONE,
        {"total": timing},
        False,
        0,
        "",
        message,
    )
    with _temporary_folder() as folder:
        path = Path(folder) / "frames.csv"
        write_frame_log(path, [result])
        (back,) = read_frame_log(path)
    assert (back.frame_index, back.timestamp_ns, back.status, back.stage, back.message) == (
        index,
        stamp,
        status,
        stage,
        message,
    )
    assert back.timings_ms["total"] == float(f"{timing:.3f}")


def _json_documents() -> st.SearchStrategy:
    return st.recursive(
        _JSON_LEAF | st.floats(allow_nan=True, allow_infinity=True).map(np.float64),
        lambda inner: (
            st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
        ),
        max_leaves=12,
    )


def _read_metrics(folder: Path) -> dict:
    from cloudvslam.results import read_run

    (folder / "trajectory.txt").write_text("# empty\n")
    return read_run(folder)[3]


def check_json_round_trip(data: object) -> None:
    from cloudvslam.results import write_json

    def strict(text: str) -> None:
        raise AssertionError(f"bare {text} in JSON")

    with _temporary_folder() as folder:
        path = Path(folder) / "metrics.json"
        write_json(path, {"data": data})
        json.loads(path.read_text(), parse_constant=strict)  # no NaN / Infinity
        assert set(_read_metrics(Path(folder))) == {"data"}


def check_metrics_json(content: bytes) -> None:
    with _temporary_folder() as folder:
        (Path(folder) / "metrics.json").write_bytes(content)
        assert isinstance(_read_metrics(Path(folder)), dict)


# ORB on frames of any shape.


@st.composite
def _odd_image(draw) -> tuple[np.ndarray, dict]:
    dtype = draw(
        st.sampled_from([np.uint8, np.uint8, np.uint8, np.uint16, np.float32, np.int8, bool])
    )
    shape = draw(
        st.one_of(
            st.tuples(st.integers(0, 70), st.integers(0, 70)),
            st.tuples(st.integers(0, 50), st.integers(0, 50), st.integers(0, 5)),
            st.lists(st.integers(0, 4), max_size=4).map(tuple),
        )
    )
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    image = (rng.integers(0, 256, size=shape) if shape else np.array(7)).astype(dtype)
    if draw(st.booleans()) and image.ndim >= 2 and image.shape[1] > 1:
        image = image[:, ::2]  # not contiguous
    settings = draw(
        st.fixed_dictionaries(
            {},
            optional={
                "n_features": st.integers(-1, 3000),
                "scale_factor": st.floats(0.5, 5.0),
                "n_levels": st.integers(0, 40),
                "edge_threshold": st.integers(0, 64),
                "downscale": st.floats(0.0, 1.5),
            },
        )
    )
    return image, settings


def check_orb(value: tuple[np.ndarray, dict]) -> None:
    from cloudvslam.features import FeatureExtractor

    image, settings = value
    features = FeatureExtractor(**settings).extract(image, source="fuzz")
    assert features.descriptors.shape[1:] == (32,) and len(features.keypoints_uv) == len(features)


def _describe_image(value: tuple) -> str:
    image, settings = value
    return f"{image.dtype} {image.shape} {settings}"


def _describe_message(message: SimpleNamespace) -> str:
    fields = {name: getattr(message, name) for name in vars(message) if name != "data"}
    data = message.data
    size = len(data) if hasattr(data, "__len__") else data
    return short(f"{fields} data: {type(data).__name__} of {size}")


def _describe_bytes(data: bytes) -> str:
    return short(data[:60]) + f" ({len(data)} bytes)"


def all_targets() -> dict[str, Target]:
    """Every target, by name."""
    from cloudvslam.types import Stage, Status

    max_ns = 9_000_000_000 * 1_000_000_000  # the bound of datasets.base.parse_timestamp_ns
    selection_part = st.none() | st.integers(-(2**70), 2**70)
    targets = [
        Target(
            "tum file list", _file_lines(_list_line()), check_file_list, describe=_describe_bytes
        ),
        Target(
            "tum trajectory",
            _file_lines(_trajectory_line()),
            check_trajectory,
            describe=_describe_bytes,
        ),
        Target("tum folder", _tum_folder(), check_tum_folder),
        Target("7-scenes pose file", _pose_file(), check_pose_file, describe=_describe_bytes),
        Target("camera.json", _camera_json(), check_camera_json, describe=_describe_bytes),
        Target("--frames flag", st.tuples(_flag_text(3), st.integers(0, 10**6)), check_frames_flag),
        Target("--intrinsics flag", _flag_text(4), check_intrinsics_flag),
        Target(
            "timestamp round trip",
            st.integers(-max_ns, max_ns),
            check_timestamp_round_trip,
            allowed=(),
        ),
        Target(
            "--frames round trip",
            st.tuples(selection_part, selection_part, st.none() | st.integers(1, 2**70)),
            check_selection_round_trip,
            allowed=(),
        ),
        Target(
            "camera.json round trip",
            st.tuples(
                st.integers(1, 100_000),
                st.integers(1, 100_000),
                st.floats(1e-3, 1e7),
                st.floats(1e-3, 1e7),
                st.floats(-1e7, 1e7),
                st.floats(-1e7, 1e7),
            ),
            check_camera_round_trip,
            allowed=(),
        ),
        Target(
            "database rows", st.lists(_row_mutation(), min_size=1, max_size=3), check_database_rows
        ),
        Target(
            "database file bytes",
            st.lists(_file_mutation(), min_size=1, max_size=4),
            check_database_file,
        ),
        Target("database metadata", _metadata_entries(), check_database_metadata),
        Target(
            "wire features",
            _mutated_record(_valid_features_record()),
            check_decode_features,
            describe=_describe_bytes,
        ),
        Target(
            "wire assignment",
            _mutated_record(_valid_assignment_record()),
            check_decode_assignment,
            describe=_describe_bytes,
        ),
        Target(
            "wire result",
            _mutated_record(_valid_result_record()),
            check_decode_result,
            describe=_describe_bytes,
        ),
        Target(
            "wire round trip",
            st.tuples(_round_id(), _query_features(), _assignments(), _task_result()),
            check_wire_round_trip,
            allowed=(),
        ),
        Target("heartbeat json", _heartbeat_text(), check_heartbeat),
        Target("image message", _image_message(), check_image_message, describe=_describe_message),
        Target(
            "compressed image",
            _compressed_message(),
            check_compressed_message,
            describe=_describe_message,
        ),
        Target("image round trip", _image_for_encoding(), check_image_round_trip, allowed=()),
        Target("frame log", _frame_log(), check_frame_log, describe=_describe_bytes),
        Target(
            "frame log round trip",
            st.tuples(
                st.integers(-(2**62), 2**62),
                st.integers(-max_ns, max_ns),
                st.sampled_from(list(Status)),
                st.sampled_from(list(Stage)),
                st.tuples(
                    *(st.integers(0, 2**40) for _ in range(5)), st.none() | st.integers(0, 2**40)
                ).map(lambda n: (n[0], n[1], n[5], n[2], n[3], n[4])),
                st.floats(0, 1e9),
                st.text(
                    alphabet=st.characters(
                        blacklist_categories=("Cs",), blacklist_characters="\r\x00"
                    ),
                    max_size=20,
                ),
            ),
            check_frame_log_round_trip,
            allowed=(),
        ),
        Target("metrics.json write", _json_documents(), check_json_round_trip, allowed=()),
        Target(
            "metrics.json read",
            st.one_of(
                st.dictionaries(st.text(max_size=5), _json_documents(), max_size=4).map(
                    lambda data: json.dumps(data).encode()
                ),
                _file_content(),
            ),
            check_metrics_json,
            describe=_describe_bytes,
        ),
        Target("orb on odd frames", _odd_image(), check_orb, describe=_describe_image),
    ]
    return {target.name: target for target in targets}
