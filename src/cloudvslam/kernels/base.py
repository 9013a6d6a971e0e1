"""The interface every Hamming matching kernel implements, its result, and input checks."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

DESCRIPTOR_BYTES = 32
"""An ORB descriptor: 256 bits packed into 32 uint8."""

NO_DISTANCE = 257
"""Distance reported where a segment has no row (or no second row): above any real one."""

NO_INDEX = -1
"""Index reported where a segment is empty."""


@dataclass(frozen=True, eq=False)
class Knn2Result:
    """The two nearest train rows of every segment, for every query.

    Attributes:
        best_index: (S, Q) int32, absolute row into ``train`` of the nearest row of segment s
            for query q; the lowest such row where several are equally near; -1 if the
            segment is empty.
        best_distance: (S, Q) int32, its Hamming distance (0..256); 257 if the segment is empty.
        second_distance: (S, Q) int32, the distance of the second-nearest row of the segment
            (equal to ``best_distance`` when two rows tie); 257 if the segment has < 2 rows.
    """

    best_index: np.ndarray
    best_distance: np.ndarray
    second_distance: np.ndarray

    @classmethod
    def empty(cls, segment_count: int, query_count: int) -> Knn2Result:
        """A result as for empty segments: index -1, distances 257."""
        shape = (segment_count, query_count)
        return cls(
            best_index=np.full(shape, NO_INDEX, dtype=np.int32),
            best_distance=np.full(shape, NO_DISTANCE, dtype=np.int32),
            second_distance=np.full(shape, NO_DISTANCE, dtype=np.int32),
        )


class HammingKernel(Protocol):
    """Exact per-segment 2-nearest-neighbour matching of binary descriptors.

    Every kernel returns identical arrays for the same input, including the tie rule.
    """

    name: ClassVar[str]
    exact: ClassVar[bool]

    @classmethod
    def is_available(cls) -> bool:
        """Whether the kernel's library (or compiled extension) can be used here."""
        ...

    def knn2(self, query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> Knn2Result:
        """Match every query against every segment of ``train``.

        Args:
            query: (Q, 32) uint8 descriptors.
            train: (T, 32) uint8 descriptors, the segments one after another.
            offsets: (S + 1,) integer, non-decreasing, from 0 to T; segment s is
                ``train[offsets[s]:offsets[s + 1]]`` (for example one landmark's descriptors).

        Returns:
            The (S, Q) best index, best distance and second distance.

        Raises:
            ValueError: If a shape or dtype is not as above.
        """
        ...


def check_knn2_inputs(
    query: np.ndarray, train: np.ndarray, offsets: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate the inputs of ``knn2`` and return them C-contiguous, offsets as int64.

    Raises:
        ValueError: Naming the argument and what was expected.
    """
    query = _check_descriptors("query", query)
    train = _check_descriptors("train", train)
    offsets = np.asarray(offsets)
    if offsets.ndim != 1 or offsets.shape[0] < 1:
        raise ValueError(
            f"offsets must be a 1-D array of S + 1 >= 1 values, got shape {offsets.shape}"
        )
    if not np.issubdtype(offsets.dtype, np.integer):
        raise ValueError(f"offsets must be integers, got dtype {offsets.dtype}")
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    if offsets[0] != 0 or offsets[-1] != train.shape[0]:
        raise ValueError(
            f"offsets must run from 0 to the train row count {train.shape[0]}, "
            f"got {offsets[0]} .. {offsets[-1]}"
        )
    if offsets.shape[0] > 1 and np.any(np.diff(offsets) < 0):
        first = int(np.flatnonzero(np.diff(offsets) < 0)[0])
        raise ValueError(
            f"offsets must be non-decreasing, but offsets[{first + 1}] = {offsets[first + 1]} "
            f"< offsets[{first}] = {offsets[first]}"
        )
    if train.shape[0] > np.iinfo(np.int32).max:
        raise ValueError(f"train has {train.shape[0]} rows, more than an int32 index can address")
    return query, train, offsets


def _check_descriptors(argument: str, descriptors: np.ndarray) -> np.ndarray:
    descriptors = np.asarray(descriptors)
    if descriptors.dtype != np.uint8:
        raise ValueError(f"{argument} must be uint8 descriptors, got dtype {descriptors.dtype}")
    if descriptors.ndim != 2 or descriptors.shape[1] != DESCRIPTOR_BYTES:
        raise ValueError(
            f"{argument} must have shape (N, {DESCRIPTOR_BYTES}), got {descriptors.shape}"
        )
    return np.ascontiguousarray(descriptors)
