"""Helpers shared by the kernels: merging partial top-2 results and resolving ties exactly."""

from __future__ import annotations

import numpy as np

from cloudvslam.kernels.base import Knn2Result

# Pairs per distance block: bounds the numpy temporaries to about 16 MB.
_BLOCK_PAIRS = 1 << 21


def hamming_distances(query: np.ndarray, train: np.ndarray) -> np.ndarray:
    """Hamming distances between all pairs, without chunking (callers bound the sizes).

    Args:
        query: (Q, 32) uint8, C-contiguous.
        train: (T, 32) uint8, C-contiguous.

    Returns:
        (Q, T) int16 distances 0..256.
    """
    query_words = query.view(np.uint64)
    train_words = train.view(np.uint64)
    distances = np.bitwise_count(query_words[:, 0, None] ^ train_words[None, :, 0]).astype(np.int16)
    for word in range(1, query_words.shape[1]):
        distances += np.bitwise_count(query_words[:, word, None] ^ train_words[None, :, word])
    return distances


def block_sizes(query_count: int) -> tuple[int, int]:
    """(queries, rows) per distance block, so that one block holds about _BLOCK_PAIRS pairs."""
    queries = max(1, min(query_count, 1024))
    rows = max(64, _BLOCK_PAIRS // queries)
    return queries, rows


def lowest_index_at(query: np.ndarray, rows: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """For each query, the lowest row whose distance to it equals ``distance``.

    Used to make tie order exact after a library that breaks ties its own way. Every query
    must have such a row.

    Args:
        query: (Q, 32) uint8.
        rows: (N, 32) uint8.
        distance: (Q,) the distance to look for (each query's best distance).

    Returns:
        (Q,) int64 indices into ``rows``.
    """
    found = np.full(query.shape[0], -1, dtype=np.int64)
    query_step, row_step = block_sizes(query.shape[0])
    for q0 in range(0, query.shape[0], query_step):
        q1 = min(q0 + query_step, query.shape[0])
        for r0 in range(0, rows.shape[0], row_step):
            pending = np.flatnonzero(found[q0:q1] < 0) + q0
            if pending.size == 0:
                break
            block = hamming_distances(query[pending], rows[r0 : r0 + row_step])
            hit = block == distance[pending, None]
            has_hit = hit.any(axis=1)
            found[pending[has_hit]] = r0 + hit[has_hit].argmax(axis=1)
    return found


TIE_NEIGHBOURS = 16
"""Neighbours a library is asked for again where the best distance is tied: enough that all
rows at the best distance are among them nearly always."""


def lowest_among_neighbours(
    distances: np.ndarray, labels: np.ndarray, best: np.ndarray, row_count: int
) -> tuple[np.ndarray, np.ndarray]:
    """The lowest label at the best distance among each query's k nearest rows.

    Args:
        distances: (Q, k) distances of the k nearest rows, in any order of ties.
        labels: (Q, k) their row indices.
        best: (Q,) the best distance of each query.
        row_count: Rows searched; if k < row_count, a query whose k neighbours are all at
            the best distance may have further tied rows that were left out.

    Returns:
        (Q,) lowest labels, and (Q,) bool: True where that lowest label is not certain.
    """
    at_best = distances == best[:, None]
    lowest = np.where(at_best, labels, np.iinfo(np.int64).max).min(axis=1)
    unsure = at_best[:, -1] if distances.shape[1] < row_count else np.zeros(len(best), bool)
    return lowest, unsure


def merge_top2(
    result: Knn2Result,
    segment: int,
    queries: slice,
    best_distance: np.ndarray,
    best_index: np.ndarray,
    second_distance: np.ndarray,
) -> None:
    """Fold the top-2 of a later piece of ``segment`` into ``result`` in place.

    Pieces must come in increasing row order and each piece's ``best_index`` must already
    be the lowest index at its best distance; then a strict comparison keeps the lowest
    index overall.
    """
    old_best = result.best_distance[segment, queries]
    old_second = result.second_distance[segment, queries]
    replace = best_distance < old_best
    result.second_distance[segment, queries] = np.minimum(
        np.minimum(old_second, second_distance), np.maximum(old_best, best_distance)
    )
    result.best_distance[segment, queries] = np.where(replace, best_distance, old_best)
    result.best_index[segment, queries] = np.where(
        replace, best_index, result.best_index[segment, queries]
    )
