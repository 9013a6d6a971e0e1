"""Everything read back from a database is checked: a corrupt row is a DatabaseError naming the
file, the table and the row, quickly and without allocating more than the file holds."""

from __future__ import annotations

import contextlib
import sqlite3
import struct

import numpy as np
import pytest

from cloudvslam.config import FeatureSettings, KeyframeSettings, VocabularySettings
from cloudvslam.database import DatabaseAppender, DatabaseWriter, LandmarkDatabase, LandmarkMap
from cloudvslam.errors import DatabaseError
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.types import Camera, Features, Landmark

CAMERA = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)


def make_database(path, count=6, seed=0):
    rng = np.random.default_rng(seed)
    with DatabaseWriter(path, FeatureSettings(), KeyframeSettings()) as writer:
        for i in range(count):
            n = 60
            points = rng.normal(size=(n, 3)).astype(np.float32)
            points[0] = np.nan
            writer.add(
                Landmark(
                    i,
                    i * 500_000_000,
                    np.eye(4),
                    CAMERA,
                    Features(
                        rng.uniform(0, 60, (n, 2)).astype(np.float32),
                        rng.integers(0, 256, (n, 32), dtype=np.uint8),
                    ),
                    points,
                )
            )
        writer.index(VocabularySettings(branching=4, depth=2))
    return path


def read_everything(path):
    """What `db info`, `localize` and `db add` read."""
    with LandmarkDatabase(path) as database:
        database.poses()
        list(database.iter_landmarks())
        database.vocabulary()
        database.word_histograms()
        Retriever.from_database(database)
    LandmarkMap.load(path)
    DatabaseAppender(path)


@pytest.fixture
def database(tmp_path):
    return make_database(tmp_path / "map.db")


def test_the_valid_database_reads(database):
    read_everything(database)


def corrupt(path, sql, parameters=()):
    connection = sqlite3.connect(path)
    if ";" in sql:
        connection.executescript(sql)
    else:
        connection.execute(sql, parameters)
    connection.commit()
    connection.close()


MUTATIONS = {
    "negative focal length": ("UPDATE cameras SET fx = -1", "table cameras.*fx"),
    "infinite focal length": ("UPDATE cameras SET fy = 9e999", "table cameras.*fy"),
    "text width": ("UPDATE cameras SET width = 'wide'", "table cameras.*width"),
    "zero height": ("UPDATE cameras SET height = 0", "table cameras.*height"),
    "huge principal point": ("UPDATE cameras SET cx = 1e300", "table cameras.*cx"),
    "text timestamp": (
        "UPDATE landmarks SET timestamp_ns = 'soon' WHERE id = 2",
        "table landmarks, landmark 2: timestamp_ns",
    ),
    "infinite translation": (
        "UPDATE landmarks SET tx = 9e999 WHERE id = 3",
        "table landmarks, landmark 3: pose",
    ),
    "zero quaternion": (
        "UPDATE landmarks SET qx = 0, qy = 0, qz = 0, qw = 0 WHERE id = 3",
        "landmark 3: bad pose",
    ),
    "blob quaternion": (
        "UPDATE landmarks SET qw = x'00ff' WHERE id = 1",
        "landmark 1: pose values",
    ),
    "unknown camera": ("UPDATE landmarks SET camera_id = 7 WHERE id = 4", "landmark 4: unknown"),
    "negative count": (
        "UPDATE landmarks SET num_keypoints = -3 WHERE id = 1",
        "landmark 1: num_keypoints -3",
    ),
    "huge count": (
        "UPDATE landmarks SET num_keypoints = 4000000000000 WHERE id = 1",
        "landmark 1: num_keypoints",
    ),
    "text count": (
        "UPDATE landmarks SET num_keypoints = '60' || 'x' WHERE id = 1",
        "landmark 1: num_keypoints",
    ),
    "descriptors as text": (
        "UPDATE landmarks SET descriptors = 'abc' WHERE id = 5",
        "landmark 5: descriptors blob has a str",
    ),
    "negative id": ("UPDATE landmarks SET id = -5 WHERE id = 5", "landmark -5"),
    "non-UTF-8 metadata": (
        "UPDATE metadata SET value = CAST(x'ff00fe' AS TEXT) WHERE key = 'features'",
        "table metadata: text that is not UTF-8",
    ),
    "blob metadata": (
        "UPDATE metadata SET value = x'0102' WHERE key = 'features'",
        "table metadata",
    ),
    "metadata not JSON": (
        "UPDATE metadata SET value = '{\"n_features\": ' WHERE key = 'features'",
        "table metadata: corrupt features",
    ),
    "nested metadata": (
        "UPDATE metadata SET value = ? WHERE key = 'keyframes'",
        "table metadata: corrupt",
        ("[" * 100_000 + "]" * 100_000,),
    ),
    "source not JSON": (
        "INSERT INTO metadata VALUES ('source', '{\"dataset\": ')",
        "table metadata, source: not JSON",
    ),
    "source not an object": (
        "INSERT INTO metadata VALUES ('source', '[1, 2]')",
        "table metadata, source: not a JSON object",
    ),
    "huge node count": (
        "UPDATE vocabulary SET node_count = 1000000000000",
        "table vocabulary: node_count",
    ),
    "huge branching": ("UPDATE vocabulary SET branching = 100000000", "table vocabulary"),
    "huge depth": ("UPDATE vocabulary SET depth = 1000000000", "table vocabulary: depth"),
    "short children": (
        "UPDATE vocabulary SET children = substr(children, 1, 12)",
        "table vocabulary: children blob",
    ),
    "words of another landmark": (
        "UPDATE landmark_words SET landmark_id = 99 WHERE landmark_id = 2",
        "table landmark_words, landmark 99: no such landmark",
    ),
    "histograms without vocabulary": ("DELETE FROM vocabulary", "no vocabulary"),
    "huge distortion": ("UPDATE cameras SET k1 = 1e300", "table cameras.*k1"),
    "text distortion": ("UPDATE cameras SET k3 = 'barrel'", "table cameras.*k3"),
    "no rig": ("DELETE FROM rig", "table rig is empty but there are landmarks"),
    "rig of an unknown camera": ("UPDATE rig SET color_camera_id = 9", "table rig: unknown colour"),
    "rig of an unknown depth camera": (
        "UPDATE rig SET depth_camera_id = 9",
        "table rig: unknown depth camera",
    ),
    "rig poses of nothing": ("UPDATE rig SET poses_of = 'lidar'", "table rig: poses_of 'lidar'"),
    "half an extrinsic": ("UPDATE rig SET tx = 0.1", "table rig: color_from_depth: pose values"),
    "two rigs": (
        "CREATE TABLE rig_copy AS SELECT * FROM rig; DROP TABLE rig; "
        "CREATE TABLE rig AS SELECT * FROM rig_copy UNION ALL SELECT 2, * FROM "
        "(SELECT color_camera_id, depth_camera_id, tx, ty, tz, qx, qy, qz, qw, poses_of "
        "FROM rig_copy)",
        "table rig: more than one row",
    ),
}


@pytest.mark.parametrize("name", sorted(MUTATIONS))
def test_a_corrupt_row_names_file_table_and_row(database, name):
    sql, expected, *parameters = MUTATIONS[name]
    corrupt(database, sql, *parameters)
    with pytest.raises(DatabaseError, match=rf"map\.db.*{expected}"):
        read_everything(database)


def vocabulary_arrays(path):
    connection = sqlite3.connect(path)
    row = connection.execute(
        "SELECT branching, node_count, children, words FROM vocabulary"
    ).fetchone()
    connection.close()
    branching, count, children, words = row
    return (
        branching,
        count,
        np.frombuffer(children, "<i4").reshape(count, branching).copy(),
        np.frombuffer(words, "<i4").copy(),
    )


def store_vocabulary(path, children, words):
    corrupt(
        path,
        "UPDATE vocabulary SET children = ?, words = ?",
        (children.astype("<i4").tobytes(), words.astype("<i4").tobytes()),
    )


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("child out of range", "outside -1"),
        ("cycle", "tree"),
        ("two parents", "tree"),
        ("root as child", "tree"),
        ("gap in children", "gaps"),
        ("word of inner node", "inner nodes"),
        ("duplicate word", "word ids"),
        ("word out of range", "word ids"),
    ],
)
def test_a_corrupt_vocabulary_tree_is_rejected(database, name, expected):
    _, count, children, words = vocabulary_arrays(database)
    inner = np.nonzero(children[:, 0] >= 0)[0]
    leaves = np.nonzero(words >= 0)[0]
    if name == "child out of range":
        children[inner[-1], 0] = count + 5
    elif name == "cycle":
        children[children[0, 0], 0], children[0, 0] = 0, -1
        children[0] = np.roll(children[0], -1)
    elif name == "two parents":
        children[inner[1], 0] = children[inner[2], 0]
    elif name == "root as child":
        children[inner[1], 0] = 0
    elif name == "gap in children":
        children[0, 0] = -1
    elif name == "word of inner node":
        words[inner[1]] = 0
    elif name == "duplicate word":
        words[leaves[1]] = words[leaves[0]]
    elif name == "word out of range":
        words[leaves[0]] = 10**6
    store_vocabulary(database, children, words)
    with pytest.raises(DatabaseError, match=rf"map\.db: table vocabulary: .*{expected}"):
        read_everything(database)


@pytest.mark.parametrize(
    ("name", "expected"),
    [
        ("not ascending", "ascending"),
        ("unknown word", "ascending ids"),
        ("zero count", "positive"),
        ("too many words", "word_count"),
    ],
)
def test_a_corrupt_histogram_is_rejected(database, name, expected):
    connection = sqlite3.connect(database)
    count, words, counts = connection.execute(
        "SELECT word_count, words, counts FROM landmark_words WHERE landmark_id = 1"
    ).fetchone()
    connection.close()
    words = np.frombuffer(words, "<i4").copy()
    counts = np.frombuffer(counts, "<i4").copy()
    if name == "not ascending":
        words[[0, 1]] = words[[1, 0]]
    elif name == "unknown word":
        words[-1] = 10**6
    elif name == "zero count":
        counts[0] = 0
    elif name == "too many words":
        count = 10**9
    corrupt(
        database,
        "UPDATE landmark_words SET word_count = ?, words = ?, counts = ? WHERE landmark_id = 1",
        (count, words.tobytes(), counts.tobytes()),
    )
    with pytest.raises(DatabaseError, match=rf"table landmark_words, landmark 1: .*{expected}"):
        read_everything(database)


@pytest.mark.parametrize(
    ("values", "expected"),
    [
        ([np.nan, 1.0], "keypoints are not finite"),
        ([np.inf, 1.0], "keypoints are not finite"),
    ],
)
def test_non_finite_keypoints_are_rejected(database, values, expected):
    connection = sqlite3.connect(database)
    (blob,) = connection.execute("SELECT keypoints FROM landmarks WHERE id = 2").fetchone()
    connection.close()
    keypoints = np.frombuffer(blob, "<f4").copy()
    keypoints[:2] = values
    corrupt(database, "UPDATE landmarks SET keypoints = ? WHERE id = 2", (keypoints.tobytes(),))
    with pytest.raises(DatabaseError, match=rf"landmark 2: {expected}"):
        read_everything(database)


def test_points_may_be_nan_rows_but_not_infinite_or_half_nan(database):
    connection = sqlite3.connect(database)
    (blob,) = connection.execute("SELECT points FROM landmarks WHERE id = 2").fetchone()
    connection.close()
    points = np.frombuffer(blob, "<f4").reshape(-1, 3).copy()
    points[1] = np.nan  # a keypoint without depth: fine
    corrupt(database, "UPDATE landmarks SET points = ? WHERE id = 2", (points.tobytes(),))
    read_everything(database)
    points[2, 0] = np.inf
    points[3, 1] = np.nan
    corrupt(database, "UPDATE landmarks SET points = ? WHERE id = 2", (points.tobytes(),))
    with pytest.raises(DatabaseError, match="landmark 2: points must be finite"):
        read_everything(database)


def test_a_truncated_or_bit_flipped_file_is_a_database_error(database):
    data = bytearray(database.read_bytes())
    for cut in (100, 1024, 4096, len(data) // 2):
        database.write_bytes(bytes(data[:cut]))
        with pytest.raises(DatabaseError, match=r"map\.db: (corrupt or truncated|not a)"):
            read_everything(database)
    database.write_bytes(bytes(data[:-1]))  # SQLite may not notice one byte: no crash either
    with contextlib.suppress(DatabaseError):
        read_everything(database)
    rng = np.random.default_rng(3)
    for _ in range(20):
        flipped = bytearray(data)
        for position in rng.integers(100, len(data), size=8):
            flipped[position] ^= 0xFF
        database.write_bytes(bytes(flipped))
        with contextlib.suppress(DatabaseError):
            read_everything(database)


def test_header_fields_of_a_blob_cannot_make_it_allocate(database):
    # node_count matches nothing: the check compares blob sizes before making any array.
    corrupt(database, "UPDATE vocabulary SET node_count = ?", (2**62,))
    with pytest.raises(DatabaseError, match="node_count"):
        LandmarkDatabase(database).vocabulary()
    assert struct.calcsize("<i") == 4
