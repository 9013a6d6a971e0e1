"""The reference kernel: blocks of all-pairs distances with np.bitwise_count."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cloudvslam.kernels.base import NO_DISTANCE, Knn2Result, check_knn2_inputs
from cloudvslam.kernels.top2 import block_sizes, hamming_distances, merge_top2


class NumpyKernel:
    """Pure NumPy matching; slow but simple, and the reference the others are tested against.

    Memory is bounded: distances are computed in blocks of about two million pairs, and the
    top-2 of each block's piece of a segment is merged into the result.
    """

    name: ClassVar[str] = "numpy"
    exact: ClassVar[bool] = True

    def __init__(self, threads: int = 1) -> None:
        self.threads = threads  # numpy's elementwise loops are single-threaded

    @classmethod
    def is_available(cls) -> bool:
        return True

    def knn2(self, query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> Knn2Result:
        query, train, offsets = check_knn2_inputs(query, train, offsets)
        segment_count = offsets.shape[0] - 1
        result = Knn2Result.empty(segment_count, query.shape[0])
        if query.shape[0] == 0 or train.shape[0] == 0:
            return result
        query_step, row_step = block_sizes(query.shape[0])
        for q0 in range(0, query.shape[0], query_step):
            queries = slice(q0, min(q0 + query_step, query.shape[0]))
            for r0 in range(0, train.shape[0], row_step):
                r1 = min(r0 + row_step, train.shape[0])
                distances = hamming_distances(query[queries], train[r0:r1])
                self._fold_block(result, queries, distances, r0, r1, offsets)
        return result

    @staticmethod
    def _fold_block(
        result: Knn2Result,
        queries: slice,
        distances: np.ndarray,
        r0: int,
        r1: int,
        offsets: np.ndarray,
    ) -> None:
        """Merge the top-2 of every segment piece inside rows r0:r1 into ``result``."""
        # Segments overlapping [r0, r1): those with offsets[s] < r1 and offsets[s + 1] > r0.
        first = int(np.searchsorted(offsets, r0, side="right")) - 1
        last = int(np.searchsorted(offsets, r1, side="left"))
        query_rows = np.arange(distances.shape[0])
        for segment in range(max(first, 0), last):
            a = max(int(offsets[segment]), r0)
            b = min(int(offsets[segment + 1]), r1)
            if b <= a:
                continue
            piece = distances[:, a - r0 : b - r0]
            best_local = piece.argmin(axis=1)  # first occurrence: the lowest index
            best_distance = piece[query_rows, best_local].astype(np.int32)
            if b - a >= 2:
                second_distance = np.partition(piece, 1, axis=1)[:, 1].astype(np.int32)
            else:
                second_distance = np.full_like(best_distance, NO_DISTANCE)
            merge_top2(result, segment, queries, best_distance, best_local + a, second_distance)
