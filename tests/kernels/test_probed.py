"""Vocabulary-guided 2-NN: the node-by-node implementation over every kernel equals the numpy
definition, which in turn equals brute force restricted by hand."""

from __future__ import annotations

import numpy as np
import pytest
from testing.requirements import skip_or_fail

from cloudvslam.errors import ConfigError
from cloudvslam.kernels import Knn2Result, available_kernels, make_kernel
from cloudvslam.kernels.probed import (
    NO_NODE,
    ProbedQuery,
    knn2_probed,
    knn2_probed_by_node,
    nearest_nodes,
    probed_pairs,
)


def problem(seed: int, queries: int, sizes: list[int], nodes: int, probes: int, ties: bool):
    rng = np.random.default_rng(seed)
    train = rng.integers(0, 256, size=(sum(sizes), 32), dtype=np.uint8)
    query = rng.integers(0, 256, size=(queries, 32), dtype=np.uint8)
    if ties and len(train):
        # Duplicated rows and queries equal to rows: equal distances everywhere.
        train[1::3] = train[0]
        query[::2] = train[rng.integers(0, len(train), size=len(query[::2]))]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    train_nodes = rng.integers(0, nodes, size=len(train)).astype(np.int32)
    query_nodes = np.array(
        [rng.choice(nodes, size=min(probes, nodes), replace=False) for _ in range(queries)],
        dtype=np.int32,
    ).reshape(queries, min(probes, nodes))
    if queries:
        query_nodes[0, 1:] = NO_NODE  # a query that probes one node only
    return query, query_nodes, train, offsets, train_nodes


def reference_knn2_probed(
    query: np.ndarray,
    query_nodes: np.ndarray,
    train: np.ndarray,
    offsets: np.ndarray,
    train_nodes: np.ndarray,
) -> Knn2Result:
    """The definition, in numpy: per segment, each query's 2-NN among the segment's rows whose
    node is one of the query's.

    Args:
        query: (Q, 32) uint8.
        query_nodes: (Q, P) int32 nodes of each query (``NO_NODE`` pads).
        train: (T, 32) uint8.
        offsets: (S + 1,) int64 segment boundaries in ``train``.
        train_nodes: (T,) int32 node of each train row.
    """
    segments, queries = len(offsets) - 1, len(query)
    result = Knn2Result.empty(segments, queries)
    query_words = np.ascontiguousarray(query, dtype=np.uint8).view(np.uint64)
    train_words = np.ascontiguousarray(train, dtype=np.uint8).view(np.uint64)
    for segment in range(segments):
        start, stop = int(offsets[segment]), int(offsets[segment + 1])
        if start == stop or not queries:
            continue
        distances = np.bitwise_count(
            np.bitwise_xor(query_words[:, None, :], train_words[None, start:stop, :])
        ).sum(axis=2, dtype=np.int32)
        allowed = (train_nodes[None, start:stop, None] == query_nodes[:, None, :]).any(axis=2)
        allowed &= np.any(query_nodes >= 0, axis=1)[:, None]
        masked = np.where(allowed, distances, 257)
        best = np.argmin(masked, axis=1)  # the first (lowest row) of the minimal ones
        rows = np.arange(queries)
        best_distance = masked[rows, best]
        found = best_distance < 257
        result.best_distance[segment] = best_distance
        result.best_index[segment] = np.where(found, start + best, -1)
        if stop - start >= 2:
            result.second_distance[segment] = np.partition(masked, 1, axis=1)[:, 1]
    return result


CASES = {
    "plain": (0, 50, [40, 60, 1, 0, 33], 6, 2, False),
    "ties": (1, 41, [30, 30, 7, 2], 4, 3, True),
    "one node": (2, 17, [20, 5], 1, 1, True),
    "many nodes": (3, 64, [100, 90, 80], 40, 5, False),
    "no queries": (4, 0, [10, 10], 3, 2, False),
    "no rows": (5, 9, [0, 0], 3, 2, False),
}


def brute_force_restricted(query, query_nodes, train, offsets, train_nodes):
    """By hand: every (segment, query) pair scanned row by row, with the tie rule."""
    segments, queries = len(offsets) - 1, len(query)
    best = np.full((segments, queries), -1)
    best_distance = np.full((segments, queries), 257)
    second = np.full((segments, queries), 257)
    bits_q = np.unpackbits(query, axis=1).astype(int)
    bits_t = np.unpackbits(train, axis=1).astype(int)
    for s in range(segments):
        for q in range(queries):
            wanted = set(query_nodes[q][query_nodes[q] >= 0].tolist())
            distances = []
            for row in range(offsets[s], offsets[s + 1]):
                if train_nodes[row] in wanted:
                    distance = int(np.sum(bits_q[q] != bits_t[row]))
                    distances.append(distance)
                    if distance < best_distance[s, q]:
                        best[s, q], best_distance[s, q] = row, distance
            if len(distances) >= 2:
                second[s, q] = sorted(distances)[1]
    return best, best_distance, second


@pytest.mark.parametrize("case", CASES)
def test_the_numpy_definition_equals_a_restricted_scan(case):
    inputs = problem(*CASES[case])
    result = reference_knn2_probed(*inputs)
    expected = brute_force_restricted(*inputs)
    np.testing.assert_array_equal(result.best_index, expected[0])
    np.testing.assert_array_equal(result.best_distance, expected[1])
    np.testing.assert_array_equal(result.second_distance, expected[2])


@pytest.mark.parametrize("kernel_name", available_kernels())
@pytest.mark.parametrize("case", CASES)
def test_node_by_node_over_every_kernel_equals_the_definition(kernel_name, case):
    inputs = problem(*CASES[case])
    expected = reference_knn2_probed(*inputs)
    result = knn2_probed_by_node(make_kernel(kernel_name), *inputs)
    for name in ("best_index", "best_distance", "second_distance"):
        np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), name)


def test_nearest_nodes_are_ordered_by_distance_then_index():
    centroids = np.zeros((5, 32), dtype=np.uint8)
    centroids[1, 0] = 0b1  # distance 1 from a zero descriptor
    centroids[2, 0] = 0b11  # 2
    centroids[3, 0] = 0b1  # 1, a tie with centroid 1
    centroids[4, :] = 255  # 256
    query = np.zeros((1, 32), dtype=np.uint8)
    assert nearest_nodes(query, centroids, 4).tolist() == [[0, 1, 3, 2]]
    assert nearest_nodes(query, centroids[:2], 3).tolist() == [[0, 1, NO_NODE]]


def test_the_compiled_path_is_built_and_equals_the_definition():
    from cloudvslam.kernels import probed

    if probed._probed is None:
        skip_or_fail("the vocabulary-guided kernel (cloudvslam.kernels._probed) is not built")
    for case in CASES.values():
        query, query_nodes, train, offsets, train_nodes = problem(*case)
        expected = reference_knn2_probed(query, query_nodes, train, offsets, train_nodes)
        prepared = ProbedQuery.build(query, query_nodes, case[3])
        result = knn2_probed(make_kernel("numpy"), prepared, train, offsets, train_nodes)
        for name in ("best_index", "best_distance", "second_distance"):
            np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), name)


@pytest.mark.parametrize("case", CASES)
def test_the_pairs_counted_are_the_pairs_a_restricted_scan_compares(case):
    query, query_nodes, train, _, train_nodes = problem(*CASES[case])
    by_hand = sum(
        int(train_nodes[row] in set(query_nodes[q][query_nodes[q] >= 0].tolist()))
        for q in range(len(query))
        for row in range(len(train))
    )
    assert probed_pairs(query_nodes, train_nodes) == by_hand


def test_the_compiled_tree_descent_equals_numpy(monkeypatch):
    from cloudvslam.kernels import probed
    from cloudvslam.retrieval import train_vocabulary

    if probed._probed is None:
        skip_or_fail("the vocabulary-guided kernel (cloudvslam.kernels._probed) is not built")
    rng = np.random.default_rng(5)
    vocabulary = train_vocabulary(rng.integers(0, 256, (3000, 32), dtype=np.uint8), 4, 3)
    descriptors = rng.integers(0, 256, (500, 32), dtype=np.uint8)
    descriptors[:40] = vocabulary.centroids[1:41]  # on centroids: ties between siblings
    compiled = {levels: vocabulary.descend(descriptors, levels) for levels in range(5)}
    monkeypatch.setattr(probed, "_probed", None)
    for levels, nodes in compiled.items():
        np.testing.assert_array_equal(nodes, vocabulary.descend(descriptors, levels))


STRESS = {
    "partial blocks": (10, 13, [9, 17, 1, 40], 3, 2, True),
    "large": (11, 300, [500, 700, 0, 3, 1200], 50, 8, False),
    "ties everywhere": (12, 64, [64, 64, 64], 2, 2, True),
    "a block per query": (13, 7, [33, 8, 9], 7, 7, True),
    # One node: each segment is one bucket, of 1 to 5 rows, with duplicated rows tying; the
    # AVX-512 scan takes a node's blocks in pairs, so 1, 2 and 3 blocks (8, 16 and 21
    # queries) end on a pair or on a block alone, full or partial.
    "buckets of 1 to 5 rows": (14, 21, [1, 2, 3, 4, 5, 1, 3, 2, 1], 1, 1, True),
    "one full block": (17, 8, [3, 1, 2, 5], 1, 1, True),
    "two full blocks": (18, 16, [2, 3, 1, 4], 1, 1, True),
    "two blocks, one partial": (19, 13, [5, 2, 1, 3], 1, 1, True),
    "short buckets": (15, 45, [2, 3, 5, 7, 6, 4, 1], 3, 2, True),
    "long buckets": (16, 24, [2500, 1, 2049, 2], 2, 1, True),
}


def require_compiled():
    from cloudvslam.kernels import probed

    if probed._probed is None:
        skip_or_fail("the vocabulary-guided kernel (cloudvslam.kernels._probed) is not built")
    return probed._probed


def require_scan(path: str) -> None:
    """Skip unless this CPU runs the compiled scan a native path asks for (a CPU without
    AVX-512 is no missing part of the system: CI on it skips, as for the native kernel)."""
    compiled = require_compiled()
    level = {"avx512": compiled.SCAN_AVX512, "avx2": compiled.SCAN_AVX2}.get(path)
    if level is not None and not compiled.scan_available(level):
        pytest.skip(f"this CPU has no {path} scan of the vocabulary-guided kernel")


@pytest.mark.parametrize("scan", ["auto", "avx512", "avx2", "popcnt"])
@pytest.mark.parametrize("case", {**CASES, **STRESS})
def test_each_compiled_scan_equals_the_definition(case, scan, monkeypatch):
    """Each scan, forced as CLOUDVSLAM_NATIVE_PATH does for the whole matching: AVX-512 and
    AVX2 (where the CPU has them), the scalar one (popcnt), and the best (auto)."""
    require_scan(scan)
    if scan != "auto":
        monkeypatch.setenv("CLOUDVSLAM_NATIVE_PATH", scan)
    parameters = {**CASES, **STRESS}[case]
    query, query_nodes, train, offsets, train_nodes = problem(*parameters)
    expected = reference_knn2_probed(query, query_nodes, train, offsets, train_nodes)
    prepared = ProbedQuery.build(query, query_nodes, parameters[3])
    result = knn2_probed(make_kernel("numpy"), prepared, train, offsets, train_nodes)
    for name in ("best_index", "best_distance", "second_distance"):
        np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), name)


@pytest.mark.parametrize("path", ["avx512", "avx2", "popcnt", "scalar", "neon"])
def test_a_forced_native_path_picks_its_scan(path, monkeypatch):
    from cloudvslam.kernels import probed

    require_scan(path)
    scalar = probed.scan_name("scalar")
    assert scalar in ("popcnt", "scalar")
    monkeypatch.setenv("CLOUDVSLAM_NATIVE_PATH", path)
    assert probed.scan_name() == (path if path in ("avx512", "avx2") else scalar)


def test_auto_picks_the_best_scan_this_cpu_runs():
    from cloudvslam.kernels import probed

    compiled = require_compiled()
    best = next(
        (
            name
            for name, level in (("avx512", compiled.SCAN_AVX512), ("avx2", compiled.SCAN_AVX2))
            if compiled.scan_available(level)
        ),
        probed.scan_name("scalar"),
    )
    assert probed.scan_name("auto") == best


def test_an_unknown_path_is_a_config_error(monkeypatch):
    from cloudvslam.kernels import probed

    require_compiled()
    monkeypatch.setenv("CLOUDVSLAM_NATIVE_PATH", "sse9")
    with pytest.raises(ConfigError, match=r"'sse9' \(from CLOUDVSLAM_NATIVE_PATH\) does not exist"):
        probed.scan_level()
    query, query_nodes, train, offsets, train_nodes = problem(*CASES["plain"])
    prepared = ProbedQuery.build(query, query_nodes, CASES["plain"][3])
    with pytest.raises(ConfigError, match="sse9"):
        knn2_probed(make_kernel("numpy"), prepared, train, offsets, train_nodes)


def test_the_binding_takes_a_scan_level_or_the_former_vector_flag():
    compiled = require_compiled()
    parameters = CASES["ties"]
    query, query_nodes, train, offsets, train_nodes = problem(*parameters)
    expected = reference_knn2_probed(query, query_nodes, train, offsets, train_nodes)
    prepared = ProbedQuery.build(query, query_nodes, parameters[3])

    def run(scan):
        result = Knn2Result.empty(len(offsets) - 1, len(query))
        compiled.knn2(
            *(prepared.descriptors, prepared.node_blocks, prepared.lane_query, prepared.words),
            prepared.node_count,
            *(train, offsets, train_nodes),
            *(result.best_index, result.best_distance, result.second_distance),
            1,
            scan,
        )
        return result

    for scan in (True, False, compiled.SCAN_SCALAR, compiled.SCAN_AUTO):
        result = run(scan)
        for name in ("best_index", "best_distance", "second_distance"):
            np.testing.assert_array_equal(getattr(result, name), getattr(expected, name), name)
    for level in (-1, 4, 99):
        with pytest.raises(ValueError, match=f"unknown scan level {level}"):
            run(level)
    for level, name in ((compiled.SCAN_AVX2, "avx2"), (compiled.SCAN_AVX512, "avx512")):
        if not compiled.scan_available(level):
            with pytest.raises(ValueError, match=f"the {name} scan is not available"):
                run(level)
