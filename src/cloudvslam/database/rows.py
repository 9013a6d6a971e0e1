"""Every row read back from a database, checked before use: ids, sizes, shapes, finite values,
the rig, the vocabulary tree. A bad value raises a ``DatabaseError`` naming the file, the
table and the row; nothing allocates more than the file holds."""

from __future__ import annotations

import logging
import math
from typing import TypeGuard

import numpy as np

from cloudvslam.database.schema import (
    DESCRIPTOR_DTYPE,
    MAX_BRANCHING,
    MAX_COORDINATE,
    MAX_DEPTH,
    MAX_DISTORTION,
    MAX_IMAGE_SIDE,
    MAX_LANDMARK_ID,
    WORD_DTYPE,
)
from cloudvslam.errors import DatabaseError
from cloudvslam.geometry import pose_from_tum
from cloudvslam.retrieval.index import WordHistogram
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import (
    DESCRIPTOR_BYTES,
    POSES_OF,
    Camera,
    CameraRig,
)

logger = logging.getLogger(__name__)

LANDMARK_COLUMNS = (
    "id, timestamp_ns, camera_id, tx, ty, tz, qx, qy, qz, qw, "
    "num_keypoints, keypoints, descriptors, points, source"
)
CAMERA_COLUMNS = "id, width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3"
RIG_COLUMNS = "color_camera_id, depth_camera_id, tx, ty, tz, qx, qy, qz, qw, poses_of"


def is_integer(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def landmark_id_of(value: object, where: str) -> int:
    if not is_integer(value) or not 0 <= value <= MAX_LANDMARK_ID:
        raise DatabaseError(f"{where}: landmark id {value!r} is not in 0..{MAX_LANDMARK_ID}")
    return int(value)


def count_of(value: object, maximum: int, where: str, name: str) -> int:
    if not is_integer(value) or not 0 <= value <= maximum:
        raise DatabaseError(f"{where}: {name} {value!r} is not an integer in 0..{maximum}")
    return int(value)


def camera_of_row(row: tuple, where: str) -> Camera:
    _, width, height, fx, fy, cx, cy, *distortion = row
    for name, value in (("width", width), ("height", height)):
        if not is_integer(value) or not 1 <= value <= MAX_IMAGE_SIDE:
            raise DatabaseError(
                f"{where}: {name} {value!r} is not an integer in 1..{MAX_IMAGE_SIDE}"
            )
    for name, value in (("fx", fx), ("fy", fy)):
        if not is_number(value) or not (0 < value < math.inf):
            raise DatabaseError(f"{where}: {name} {value!r} is not a positive finite number")
    for name, value in (("cx", cx), ("cy", cy)):
        if not is_number(value) or not abs(value) <= MAX_COORDINATE:
            raise DatabaseError(f"{where}: {name} {value!r} is not a finite number")
    for name, value in zip(("k1", "k2", "p1", "p2", "k3"), distortion, strict=True):
        if not is_number(value) or not abs(value) <= MAX_DISTORTION:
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


def rig_of_rows(rows: list[tuple], cameras: dict[int, Camera], where: str) -> CameraRig | None:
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
        color_from_depth = pose_of_row(transform, f"{where}: color_from_depth")
    try:
        return CameraRig(
            cameras[color_id],
            None if depth_id is None else cameras[depth_id],
            color_from_depth,
            poses_of,
        )
    except ValueError as error:
        raise DatabaseError(f"{where}: {error}") from None


def pose_of_row(values: tuple | list, where: str) -> np.ndarray:
    if not all(is_number(value) for value in values):
        raise DatabaseError(f"{where}: pose values {list(values)!r} are not all numbers")
    array = np.array(values, dtype=np.float64)
    if not np.all(np.abs(array) <= MAX_COORDINATE):
        raise DatabaseError(f"{where}: pose values are not finite (or beyond {MAX_COORDINATE:g})")
    try:
        return pose_from_tum(array)
    except ValueError as error:
        raise DatabaseError(f"{where}: bad pose ({error})") from None


def decode_array(
    blob: object, dtype: str, shape: tuple[int, int], where: str, name: str
) -> np.ndarray:
    expected = shape[0] * shape[1] * np.dtype(dtype).itemsize
    if not isinstance(blob, bytes) or len(blob) != expected:
        size = f"{len(blob)} bytes" if isinstance(blob, bytes) else f"a {type(blob).__name__}"
        raise DatabaseError(f"{where}: {name} blob has {size}, expected {expected}")
    return np.frombuffer(blob, dtype=dtype).reshape(shape).astype(dtype.lstrip("<"), copy=True)


def vocabulary_of_row(row: tuple, where: str) -> Vocabulary:
    """Check a vocabulary row: sizes from the blobs, a tree rooted at 0, words of the leaves."""
    branching, depth, count, centroids, children, words, trained_on = row
    branching = count_of(branching, MAX_BRANCHING, where, "branching")
    depth = count_of(depth, MAX_DEPTH, where, "depth")
    if branching < 2 or depth < 1:
        raise DatabaseError(f"{where}: shape k={branching}, L={depth} (expected k >= 2, L >= 1)")
    # The node count must match the centroid blob before any array of that size is made.
    count = count_of(
        count, len(centroids) if isinstance(centroids, bytes) else 0, where, "node_count"
    )
    if count < 1:
        raise DatabaseError(f"{where}: node_count {count} (expected at least the root)")
    count_of(trained_on, 2**62, where, "trained_on")
    centroid_array = decode_array(
        centroids, DESCRIPTOR_DTYPE, (count, DESCRIPTOR_BYTES), where, "centroids"
    )
    child_array = decode_array(children, WORD_DTYPE, (count, branching), where, "children")
    word_array = decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0]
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


def histogram_of_row(
    count: object, words: object, counts: object, num_words: int, where: str
) -> WordHistogram:
    count = count_of(count, num_words, where, "word_count")
    word_array = decode_array(words, WORD_DTYPE, (count, 1), where, "words")[:, 0]
    count_array = decode_array(counts, WORD_DTYPE, (count, 1), where, "counts")[:, 0]
    if np.any(np.diff(word_array) <= 0) or (
        count and not 0 <= word_array[0] <= word_array[-1] < num_words
    ):
        raise DatabaseError(f"{where}: words are not ascending ids in 0..{num_words - 1}")
    if np.any(count_array < 1):
        raise DatabaseError(f"{where}: word counts must be positive")
    return WordHistogram(word_array.astype(np.int32), count_array.astype(np.int32))
