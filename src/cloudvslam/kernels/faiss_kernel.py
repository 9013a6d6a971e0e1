"""faiss.IndexBinaryFlat per segment, with ties put into the common order."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cloudvslam.kernels.base import NO_DISTANCE, Knn2Result, check_knn2_inputs
from cloudvslam.kernels.top2 import TIE_NEIGHBOURS, lowest_among_neighbours, lowest_index_at


class FaissKernel:
    """Brute-force binary search with faiss, one flat index per segment.

    faiss orders equal distances its own way, so where the best two distances are equal the
    best index is recomputed as the lowest row at that distance.
    """

    name: ClassVar[str] = "faiss"
    exact: ClassVar[bool] = True

    def __init__(self, threads: int = 1) -> None:
        self.threads = threads

    @classmethod
    def is_available(cls) -> bool:
        try:
            import faiss  # noqa: F401
        except ImportError:
            return False
        return True

    def knn2(self, query: np.ndarray, train: np.ndarray, offsets: np.ndarray) -> Knn2Result:
        import faiss

        query, train, offsets = check_knn2_inputs(query, train, offsets)
        segment_count = offsets.shape[0] - 1
        result = Knn2Result.empty(segment_count, query.shape[0])
        if query.shape[0] == 0 or train.shape[0] == 0:
            return result
        # A process-wide setting: set it on every call, as other code may change it.
        faiss.omp_set_num_threads(self.threads)
        for segment in range(segment_count):
            a, b = int(offsets[segment]), int(offsets[segment + 1])
            if b == a:
                continue
            rows = train[a:b]
            index = faiss.IndexBinaryFlat(rows.shape[1] * 8)
            index.add(rows)
            distances, labels = index.search(query, min(2, b - a))
            best_distance = distances[:, 0]
            best_index = labels[:, 0]
            if b - a >= 2:
                second_distance = distances[:, 1]
                tied = np.flatnonzero(best_distance == second_distance)
                if tied.size:
                    best_index = best_index.copy()
                    best_index[tied] = _lowest_tied(index, query[tied], rows, best_distance[tied])
                result.second_distance[segment] = second_distance
            else:
                result.second_distance[segment] = NO_DISTANCE
            result.best_distance[segment] = best_distance
            result.best_index[segment] = best_index + a
        return result


def _lowest_tied(index, query: np.ndarray, rows: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Lowest row at distance ``best`` for queries whose best distance is shared."""
    distances, labels = index.search(query, min(TIE_NEIGHBOURS, rows.shape[0]))
    lowest, unsure = lowest_among_neighbours(distances, labels, best, rows.shape[0])
    if unsure.any():
        lowest[unsure] = lowest_index_at(query[unsure], rows, best[unsure])
    return lowest
