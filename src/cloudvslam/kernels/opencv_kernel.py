"""OpenCV's brute-force matcher (BFMatcher, NORM_HAMMING, knnMatch with k = 2)."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cloudvslam.kernels.base import NO_DISTANCE, Knn2Result, check_knn2_inputs
from cloudvslam.kernels.top2 import (
    TIE_NEIGHBOURS,
    lowest_among_neighbours,
    lowest_index_at,
    merge_top2,
)


class OpencvKernel:
    """knnMatch per segment (in pieces of at most ``max_train_rows`` rows).

    OpenCV asserts that one train set has fewer than 2**18 rows (its image-index packing),
    so longer segments are matched piece by piece and the pieces' top-2 merged. Where the
    best two distances of a piece are equal, the best index is recomputed as the lowest row
    at that distance.
    """

    name: ClassVar[str] = "opencv"
    exact: ClassVar[bool] = True
    max_train_rows: int = (1 << 18) - 1  # the class's limit; an instance may lower it

    def __init__(self, threads: int = 1, max_train_rows: int | None = None) -> None:
        self.threads = threads
        if max_train_rows is not None:
            if not 1 <= max_train_rows <= OpencvKernel.max_train_rows:
                raise ValueError(
                    f"max_train_rows must be in 1..{OpencvKernel.max_train_rows}, "
                    f"got {max_train_rows}"
                )
            self.max_train_rows = max_train_rows

    @classmethod
    def is_available(cls) -> bool:
        try:
            import cv2  # noqa: F401
        except ImportError:
            return False
        return True

    def knn2(self, query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> Knn2Result:
        import cv2

        query, train, offsets = check_knn2_inputs(query, train, offsets)
        segment_count = offsets.shape[0] - 1
        result = Knn2Result.empty(segment_count, query.shape[0])
        if query.shape[0] == 0 or train.shape[0] == 0:
            return result
        cv2.setNumThreads(self.threads)  # process-wide, like faiss's
        matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        all_queries = slice(0, query.shape[0])
        for segment in range(segment_count):
            a, b = int(offsets[segment]), int(offsets[segment + 1])
            for r0 in range(a, b, self.max_train_rows):
                rows = train[r0 : min(r0 + self.max_train_rows, b)]
                best_distance, best_index, second_distance = _match_piece(matcher, query, rows)
                merge_top2(
                    result, segment, all_queries, best_distance, best_index + r0, second_distance
                )
        return result


def _match_piece(
    matcher, query: np.ndarray, rows: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(best distance, best index into rows, second distance) of each query in one piece."""
    distances, labels = _knn_arrays(matcher, query, rows, 2)
    best_distance, second_distance = distances[:, 0], distances[:, 1]
    best_index = labels[:, 0]
    tied = np.flatnonzero(best_distance == second_distance)
    if tied.size:
        k = min(TIE_NEIGHBOURS, rows.shape[0])
        tied_distances, tied_labels = _knn_arrays(matcher, query[tied], rows, k)
        lowest, unsure = lowest_among_neighbours(
            tied_distances, tied_labels, best_distance[tied], rows.shape[0]
        )
        if unsure.any():
            lowest[unsure] = lowest_index_at(query[tied[unsure]], rows, best_distance[tied[unsure]])
        best_index[tied] = lowest
    return best_distance, best_index, second_distance


def _knn_arrays(
    matcher, query: np.ndarray, rows: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """knnMatch as (Q, k) int32 distances and int64 labels; missing neighbours 257 and -1."""
    distances = np.full((query.shape[0], k), NO_DISTANCE, dtype=np.int32)
    labels = np.full((query.shape[0], k), -1, dtype=np.int64)
    for matches in matcher.knnMatch(query, rows, k=k):
        for rank, match in enumerate(matches):
            distances[match.queryIdx, rank] = int(match.distance)
            labels[match.queryIdx, rank] = match.trainIdx
    return distances, labels
