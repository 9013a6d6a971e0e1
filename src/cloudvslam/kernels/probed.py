"""Vocabulary-guided 2-NN matching: each query descriptor is compared only with the train rows
that lie in the vocabulary nodes nearest to it.

ORB-SLAM matches a frame against a keyframe only within shared nodes of its vocabulary tree
(R. Mur-Artal et al., "ORB-SLAM", IEEE T-RO 2015, "search by bag of words"); a true match
whose descriptors fell on two sides of a node boundary is lost there. Here each query
descriptor probes its ``P`` nearest nodes of one level (multi-probe, as in Q. Lv et al.,
"Multi-Probe LSH", VLDB 2007), which keeps most such matches; every map descriptor lies in one
node. With about 100 nodes and 5 probes a frame compares some 5 % of the descriptor pairs of
brute force.

``knn2_probed`` is exact for that restriction, with the tie rule of every kernel: the best is
the lowest train row at the minimal distance, the second distance the second smallest of the
multiset of distances. The tests hold a plain numpy definition (``tests/kernels/test_probed.py``)
and check the C kernel and the node-by-node fallback against it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from cloudvslam.errors import ConfigError
from cloudvslam.kernels.base import (
    NO_DISTANCE,
    NO_INDEX,
    HammingKernel,
    Knn2Result,
    check_knn2_inputs,
)
from cloudvslam.kernels.native import PATH_ENVIRONMENT_VARIABLE, NativeKernel

try:
    from cloudvslam.kernels import _probed  # type: ignore[attr-defined]  # C extension, no stub
except ImportError:  # built with optional=True: absent where it could not be compiled
    _probed = None

NO_NODE = -1
MAX_PROBES = 64

SCAN_OF_PATH = {
    "auto": "auto",
    "avx512": "avx512",
    "avx2": "avx2",
    "neon": "scalar",
    "popcnt": "scalar",
    "scalar": "scalar",
}
"""The scan of the compiled kernel that each native kernel path (``CLOUDVSLAM_NATIVE_PATH``)
runs, so that one setting holds for all of the matching: "auto" the best this CPU runs
(AVX-512, AVX2, scalar), "avx512" and "avx2" that vector scan, the others the scalar scan (the
kernel has no NEON scan, so on ARM the scalar one is also its best)."""

# The compiled scan level of each scan name of SCAN_OF_PATH (none without the extension).
_SCAN_LEVELS = (
    {}
    if _probed is None
    else {
        "auto": _probed.SCAN_AUTO,
        "avx512": _probed.SCAN_AVX512,
        "avx2": _probed.SCAN_AVX2,
        "scalar": _probed.SCAN_SCALAR,
    }
)


def nearest_nodes(descriptors: np.ndarray, centroids: np.ndarray, count: int) -> np.ndarray:
    """The ``count`` nearest centroids of each descriptor, nearest first (the lower index on
    a tie); ``NO_NODE`` where there are fewer centroids.

    Args:
        descriptors: (Q, 32) uint8.
        centroids: (N, 32) uint8.

    Returns:
        (Q, count) int32 centroid indices.
    """
    if not 1 <= count <= MAX_PROBES:
        raise ValueError(f"count must be in 1..{MAX_PROBES}, got {count}")
    descriptors = np.ascontiguousarray(descriptors, dtype=np.uint8)
    centroids = np.ascontiguousarray(centroids, dtype=np.uint8)
    probes = np.full((len(descriptors), count), NO_NODE, dtype=np.int32)
    if not len(descriptors) or not len(centroids):
        return probes
    if _probed is not None:
        _probed.nearest(descriptors, centroids, count, probes)
        return probes
    distances = np.bitwise_count(
        np.bitwise_xor(
            descriptors.view(np.uint64)[:, None, :], centroids.view(np.uint64)[None, :, :]
        )
    ).sum(axis=2, dtype=np.int32)
    taken = min(count, len(centroids))
    order = np.argsort(distances, axis=1, kind="stable")[:, :taken]
    probes[:, :taken] = order
    return probes


LANES = 8  # queries per block of a prepared query (the C kernel's PROBED_LANES)
WORDS = 8  # 32-bit words per descriptor


@dataclass(frozen=True)
class ProbedQuery:
    """A query's descriptors and probed nodes, arranged once for every segment it is matched
    against: per node, the queries probing it in blocks of ``LANES``, their descriptors
    transposed so that one vector register holds one 32-bit word of a whole block.

    Attributes:
        descriptors: (Q, 32) uint8.
        nodes: (Q, P) int32 probed nodes of each query (``NO_NODE`` pads), distinct per query.
        node_count: Nodes 0 .. node_count - 1 exist (train rows of other nodes never match).
        node_blocks: (node_count + 1,) int64: node n's blocks are node_blocks[n] .. [n + 1].
        lane_query: (B * LANES,) int32 query of each lane, -1 for a padding lane.
        words: (B, WORDS, LANES) uint32, word w of each lane's descriptor.
    """

    descriptors: np.ndarray
    nodes: np.ndarray
    node_count: int
    node_blocks: np.ndarray
    lane_query: np.ndarray
    words: np.ndarray

    @classmethod
    def build(cls, descriptors: np.ndarray, nodes: np.ndarray, node_count: int) -> ProbedQuery:
        """Arrange (Q, 32) uint8 descriptors probing (Q, P) int32 nodes (see the attributes).

        Raises:
            ValueError: If the shapes do not fit together.
        """
        descriptors = check_knn2_inputs(descriptors, descriptors[:0], np.zeros(1, np.int64))[0]
        nodes = np.ascontiguousarray(nodes, dtype=np.int32)
        if nodes.ndim != 2 or len(nodes) != len(descriptors):
            raise ValueError(f"nodes must have shape (Q, P), got {nodes.shape}")
        if _probed is not None and 1 <= nodes.shape[1] <= MAX_PROBES:
            blocks, lanes, words = _probed.prepare(descriptors, nodes, nodes.shape[1], node_count)
            node_blocks = np.frombuffer(blocks, dtype=np.int64)
            lane_query = np.frombuffer(lanes, dtype=np.int32)
            words = np.frombuffer(words, dtype=np.uint32).reshape(-1, WORDS, LANES)
            return cls(descriptors, nodes, node_count, node_blocks, lane_query, words)
        flat = nodes.ravel()
        queries = np.repeat(np.arange(len(nodes), dtype=np.int32), nodes.shape[1])
        keep = (flat >= 0) & (flat < node_count)
        flat, queries = flat[keep], queries[keep]
        order = np.argsort(flat, kind="stable")  # by node, then query (queries ascend already)
        flat, queries = flat[order], queries[order]
        counts = np.bincount(flat, minlength=node_count)
        node_blocks = np.concatenate([[0], np.cumsum(-(-counts // LANES))]).astype(np.int64)
        blocks = int(node_blocks[-1])
        lane_query = np.full(blocks * LANES, -1, dtype=np.int32)
        first_entry = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        lane = node_blocks[flat] * LANES + np.arange(len(flat)) - first_entry[flat]
        lane_query[lane] = queries
        lane_words = np.zeros((blocks * LANES, WORDS), dtype=np.uint32)
        used = lane_query >= 0
        lane_words[used] = descriptors.view(np.uint32)[lane_query[used]]
        words = np.ascontiguousarray(lane_words.reshape(blocks, LANES, WORDS).transpose(0, 2, 1))
        return cls(descriptors, nodes, node_count, node_blocks, lane_query, words)


def knn2_probed(
    kernel: HammingKernel,
    query: ProbedQuery,
    train: np.ndarray,
    offsets: np.ndarray,
    train_nodes: np.ndarray,
) -> Knn2Result:
    """Per segment, each query's 2-NN among the segment's rows whose node is one of the
    query's: in C where the extension is built, else node by node
    with ``kernel``.

    Args:
        kernel: The node-by-node fallback's kernel; a ``NativeKernel``'s path also picks the
            compiled scan (``scan_level``), any other kernel leaves that to
            ``CLOUDVSLAM_NATIVE_PATH``.
        query: The prepared query (``ProbedQuery.build``).
        train: (T, 32) uint8.
        offsets: (S + 1,) int64 segment boundaries in ``train``.
        train_nodes: (T,) int32 node of each train row.

    Raises:
        ValueError: If a shape or dtype is not as above.
        ConfigError: If the path asks for a scan that does not exist or this CPU lacks.
    """
    _, train, offsets = check_knn2_inputs(query.descriptors, train, offsets)
    train_nodes = np.ascontiguousarray(train_nodes, dtype=np.int32)
    if train_nodes.shape != (len(train),):
        raise ValueError(f"train_nodes must have shape ({len(train)},), got {train_nodes.shape}")
    if _probed is None:
        return knn2_probed_by_node(
            kernel, query.descriptors, query.nodes, train, offsets, train_nodes
        )
    result = Knn2Result.empty(len(offsets) - 1, len(query.descriptors))
    _probed.knn2(
        query.descriptors,
        query.node_blocks,
        query.lane_query,
        query.words,
        query.node_count,
        train,
        offsets,
        train_nodes,
        result.best_index,
        result.best_distance,
        result.second_distance,
        1,
        scan_level(kernel.path if isinstance(kernel, NativeKernel) else None),
    )
    return result


def scan_level(path: str | None = None) -> int:
    """The compiled kernel's scan level (``_probed.SCAN_*``) for a native kernel path.

    Args:
        path: A key of ``SCAN_OF_PATH``, or None for the environment variable
            CLOUDVSLAM_NATIVE_PATH, defaulting to "auto".

    Raises:
        ConfigError: If the extension is not built, or the path is unknown or asks for a
            vector scan this CPU lacks; the message names the path and the known ones.
    """
    if _probed is None:
        raise ConfigError("the vocabulary-guided kernel (cloudvslam.kernels._probed) is not built")
    from_environment = path is None
    if path is None:
        path = os.environ.get(PATH_ENVIRONMENT_VARIABLE, "auto")
    source = f" (from {PATH_ENVIRONMENT_VARIABLE})" if from_environment else ""
    if path not in SCAN_OF_PATH:
        raise ConfigError(
            f"native kernel path {path!r}{source} does not exist; known: {', '.join(SCAN_OF_PATH)}"
        )
    level = _SCAN_LEVELS[SCAN_OF_PATH[path]]
    if not _probed.scan_available(level):
        raise ConfigError(
            f"native kernel path {path!r}{source}: the vocabulary-guided kernel's "
            f"{SCAN_OF_PATH[path]} scan is not available on this CPU"
        )
    return level


def scan_name(path: str | None = None) -> str:
    """The scan the compiled kernel runs here for ``path`` (as ``scan_level``): "avx512",
    "avx2", "popcnt" or "scalar"; segments of 2**23 rows or more always take the scalar one.

    Raises:
        ConfigError: As ``scan_level``.
    """
    return _probed.scan_name(scan_level(path))


def knn2_probed_by_node(
    kernel: HammingKernel,
    query: np.ndarray,
    query_nodes: np.ndarray,
    train: np.ndarray,
    offsets: np.ndarray,
    train_nodes: np.ndarray,
) -> Knn2Result:
    """``knn2_probed`` over any kernel's ``knn2``: one call per node, on the queries
    that probe it and the rows in it, merged over a query's nodes (disjoint row sets)."""
    segments, queries = len(offsets) - 1, len(query)
    result = Knn2Result(
        best_index=np.full((segments, queries), NO_INDEX, dtype=np.int32),
        best_distance=np.full((segments, queries), NO_DISTANCE, dtype=np.int32),
        second_distance=np.full((segments, queries), NO_DISTANCE, dtype=np.int32),
    )
    if not segments or not queries or not len(train):
        return result
    segment_of_row = np.repeat(np.arange(segments), np.diff(offsets))
    order = np.lexsort((np.arange(len(train)), train_nodes))  # by node, rows ascending
    node_starts = np.searchsorted(train_nodes[order], np.unique(train_nodes[order]))
    for node_rows in np.split(order, node_starts[1:]):
        node = train_nodes[node_rows[0]]
        asking = np.nonzero((query_nodes == node).any(axis=1))[0]
        if not len(asking):
            continue
        local_offsets = np.searchsorted(segment_of_row[node_rows], np.arange(segments + 1))
        found = kernel.knn2(
            np.ascontiguousarray(query[asking]),
            np.ascontiguousarray(train[node_rows]),
            local_offsets.astype(np.int64),
        )
        rows = np.where(found.best_index >= 0, node_rows[np.maximum(found.best_index, 0)], -1)
        _merge(result, asking, rows, found.best_distance, found.second_distance)
    return result


def _merge(
    result: Knn2Result,
    columns: np.ndarray,
    rows: np.ndarray,
    best: np.ndarray,
    second: np.ndarray,
) -> None:
    """Merge top-2s over another set of rows into ``result``'s ``columns`` (queries)."""
    old_rows = result.best_index[:, columns]
    old_best = result.best_distance[:, columns]
    old_second = result.second_distance[:, columns]
    nearer = (best < old_best) | ((best == old_best) & (rows >= 0) & (rows < old_rows))
    nearer &= rows >= 0
    result.best_index[:, columns] = np.where(nearer, rows, old_rows)
    result.best_distance[:, columns] = np.minimum(old_best, best)
    result.second_distance[:, columns] = np.minimum(
        np.minimum(old_second, second), np.maximum(old_best, best)
    )


def probed_pairs(query_nodes: np.ndarray, train_nodes: np.ndarray) -> int:
    """How many (query, train row) pairs ``knn2_probed`` compares: over the nodes, the queries
    probing a node times the rows in it (summed over segments alike)."""
    probing = query_nodes[query_nodes >= 0]
    length = int(max(probing.max(initial=-1), train_nodes.max(initial=-1))) + 1
    return int(
        np.dot(np.bincount(probing, minlength=length), np.bincount(train_nodes, minlength=length))
    )


def descend_tree(
    descriptors: np.ndarray, centroids: np.ndarray, children: np.ndarray, levels: int
) -> np.ndarray | None:
    """The node of a vocabulary tree each descriptor reaches after ``levels`` steps from the
    root to the nearest child (the first child on a tie), stopping at a leaf; None where the
    extension is not built (``Vocabulary.descend`` then does it in numpy).

    Args:
        descriptors: (N, 32) uint8.
        centroids: (M, 32) uint8 of every node.
        children: (M, k) int32 child ids, -1 after the last.
    """
    if _probed is None or not len(centroids):
        return None
    nodes = np.empty(len(descriptors), dtype=np.int32)
    children = np.ascontiguousarray(children, dtype=np.int32)
    _probed.descend(
        np.ascontiguousarray(descriptors, dtype=np.uint8),
        np.ascontiguousarray(centroids, dtype=np.uint8),
        children,
        children.shape[1],
        levels,
        nodes,
    )
    return nodes
