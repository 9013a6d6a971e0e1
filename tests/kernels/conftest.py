"""Synthetic matching problems and an independent reference for the kernel tests.

The reference computes distances from unpacked bits with a matrix product and applies the
tie rule with explicit searches, so it shares no code with the kernels. Tests get the helpers
through fixtures; the case names, which parametrize needs at collection, come from the plain
module ``hamming_cases`` beside them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hamming_cases import CASE_SEEDS
from testing.requirements import skip_or_fail

from cloudvslam.kernels import KERNELS

NO_DISTANCE = 257


def reference_knn2(
    query: np.ndarray, train: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(best_index, best_distance, second_distance), each (S, Q) int32."""
    query_bits = np.unpackbits(np.asarray(query, dtype=np.uint8), axis=1).astype(np.float64)
    train_bits = np.unpackbits(np.asarray(train, dtype=np.uint8), axis=1).astype(np.float64)
    # |q xor t| = |q| + |t| - 2 q.t, exact in float64 for 0/1 entries.
    distances = (
        query_bits.sum(axis=1)[:, None]
        + train_bits.sum(axis=1)[None, :]
        - 2.0 * query_bits @ train_bits.T
    )
    distances = np.rint(distances).astype(np.int64)
    segment_count, query_count = len(offsets) - 1, query.shape[0]
    best_index = np.full((segment_count, query_count), -1, dtype=np.int32)
    best_distance = np.full((segment_count, query_count), NO_DISTANCE, dtype=np.int32)
    second_distance = np.full((segment_count, query_count), NO_DISTANCE, dtype=np.int32)
    for s in range(segment_count):
        a, b = int(offsets[s]), int(offsets[s + 1])
        for q in range(query_count):
            row = distances[q, a:b]
            if row.size == 0:
                continue
            smallest = row.min()
            best_distance[s, q] = smallest
            best_index[s, q] = a + np.flatnonzero(row == smallest)[0]
            if row.size >= 2:
                second_distance[s, q] = np.sort(row)[1]
    return best_index, best_distance, second_distance


def random_descriptors(rng: np.random.Generator, count: int) -> np.ndarray:
    return rng.integers(0, 256, size=(count, 32), dtype=np.uint8)


def offsets_from_sizes(sizes: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def _problem(rng: np.random.Generator, query_count: int, sizes: list[int]):
    query = random_descriptors(rng, query_count)
    return query, random_descriptors(rng, sum(sizes)), offsets_from_sizes(sizes)


def make_case(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query, train, offsets) of a named case; every case is seeded."""
    rng = np.random.default_rng(CASE_SEEDS[name])
    if name == "no_queries":
        return _problem(rng, 0, [20, 30])
    if name == "no_train_rows":
        return _problem(rng, 7, [0, 0, 0])
    if name == "no_segments":
        return _problem(rng, 5, [])
    if name == "empty_segments":
        return _problem(rng, 21, [0, 5, 0, 0, 17, 1, 0])
    if name == "single_row_segments":
        return _problem(rng, 19, [1] * 9)
    if name == "odd_sizes":
        return _problem(rng, 37, [int(n) for n in rng.integers(1, 40, size=23)])
    if name == "one_query":
        return _problem(rng, 1, [13, 1, 0, 64, 9])
    if name in ("duplicates", "many_ties"):
        # Rows drawn from a small pool, queries including the pool: many equal distances.
        pool = random_descriptors(rng, 4 if name == "duplicates" else 2)
        sizes = [3, 8, 50, 1, 2, 31]
        train = pool[rng.integers(0, len(pool), size=sum(sizes))]
        query = np.concatenate([pool, random_descriptors(rng, 30)])
        return query, train, offsets_from_sizes(sizes)
    if name == "extremes":
        zeros, ones = np.zeros((1, 32), np.uint8), np.full((1, 32), 255, np.uint8)
        train = np.concatenate([ones, zeros, ones, ones, ones])
        query = np.concatenate([zeros, ones, random_descriptors(rng, 3)])
        return query, train, offsets_from_sizes([2, 1, 2])
    if name == "long_segments":
        # Longer than the scalar chunk (1024 rows) and the AVX-512 tile (4096 rows).
        return _problem(rng, 40, [5000, 3, 1200, 0, 2500, 8, 8, 8])
    if name == "large":
        return _problem(rng, 500, [int(n) for n in rng.integers(600, 800, size=20)])
    raise KeyError(name)


def make_stress_case(
    query_count: int, sizes: list[int], seed: int, pool: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(query, train, offsets) for the vector paths' blocking: `query_count` queries against
    segments of `sizes` rows. With `pool` > 0 the rows repeat `pool` distinct descriptors and
    the queries are those, near copies (a few bits flipped) and random ones, so that most
    distances tie; otherwise all are random."""
    rng = np.random.default_rng(seed)
    if pool == 0:
        return _problem(rng, query_count, sizes)
    rows = random_descriptors(rng, pool)
    train = rows[rng.integers(0, pool, size=sum(sizes))]
    query = rows[rng.integers(0, pool, size=query_count)]
    flips = np.packbits(rng.random((query_count, 256)) < 1 / 32, axis=1)  # about 8 bits
    kind = rng.integers(0, 3, size=query_count)[:, None]  # copy, near copy, random
    query = np.where(kind == 0, query, np.where(kind == 1, query ^ flips, 0))
    query[kind[:, 0] == 2] = random_descriptors(rng, int(np.sum(kind == 2)))
    return query.astype(np.uint8), train, offsets_from_sizes(sizes)


def assert_equals_reference(result, query, train, offsets) -> None:
    best_index, best_distance, second_distance = reference_knn2(query, train, offsets)
    for field, expected in (
        ("best_index", best_index),
        ("best_distance", best_distance),
        ("second_distance", second_distance),
    ):
        actual = getattr(result, field)
        assert actual.dtype == np.int32, field
        assert actual.shape == expected.shape, field
        np.testing.assert_array_equal(actual, expected, err_msg=field)


@pytest.fixture
def make_problem() -> Callable[[str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return make_case


@pytest.fixture
def make_stress_problem() -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return make_stress_case


@pytest.fixture
def check_result() -> Callable[..., None]:
    return assert_equals_reference


@pytest.fixture
def reference() -> Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return reference_knn2


def require_kernel(config: pytest.Config, name: str) -> None:
    """Skip a test of a kernel that cannot run here; under CI=true, fail instead: CI builds
    the native extension (CLOUDVSLAM_REQUIRE_NATIVE=1) and installs faiss and OpenCV."""
    if not KERNELS[name].is_available():
        hint = " (build it: a C compiler and the Python headers)" if name == "native" else ""
        skip_or_fail(f"the {name} Hamming kernel is not available here{hint}")


@pytest.fixture
def kernel_available(request) -> Callable[[str], None]:
    """``kernel_available(name)``: skip (or under CI fail) unless that kernel can run."""
    return lambda name: require_kernel(request.config, name)
