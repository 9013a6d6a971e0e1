"""The native kernel's code paths, their blocking, threads and C-level checks."""

import numpy as np
import pytest
from hamming_cases import CASES

from cloudvslam.errors import ConfigError
from cloudvslam.kernels import NativeKernel, supported_paths
from cloudvslam.kernels import native as native_module


@pytest.fixture(autouse=True)
def native_built(kernel_available):
    """Every test here needs the extension: skip without it, fail under CI=true."""
    kernel_available("native")


PATHS = ["avx512", "avx2", "neon", "popcnt", "scalar"]
VECTOR_PATHS = ["avx512", "avx2", "neon"]


# Empty segments, single rows (no second distance) and small sizes, each next to the others:
# the per-segment set-up and the fold of each segment's keys into its outputs.
EDGE_SIZES = [0, 1, 7, 8, 9, 33, 0, 0, 9, 1, 33, 8, 7, 16, 17, 0]


def require_path(path: str) -> None:
    if path not in supported_paths():
        pytest.skip(f"this CPU has no {path} path")


def test_scalar_path_is_always_supported():
    assert "scalar" in supported_paths()


def test_supported_paths_are_known_fastest_first():
    known = native_module.known_paths()
    assert known == ("avx512", "avx2", "neon", "popcnt", "scalar")
    paths = supported_paths()
    assert paths == tuple(path for path in known if path in paths)
    assert paths[-1] == "scalar"
    assert NativeKernel(path="auto").path == paths[0]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("path", PATHS)
def test_each_path_equals_reference(path, case, make_problem, check_result):
    require_path(path)
    query, train, offsets = make_problem(case)
    check_result(NativeKernel(path=path).knn2(query, train, offsets), query, train, offsets)


@pytest.mark.parametrize("pool", [0, 3], ids=["random", "ties"])
@pytest.mark.parametrize("query_count", range(1, 41))
@pytest.mark.parametrize("path", PATHS)
def test_query_counts_across_blocks(path, query_count, pool, make_stress_problem, check_result):
    # 1..40 queries: partial and full vector groups and passes, the scalar blocks of 8 (4 for
    # the portable popcount) and their remainders, and the switch between the vector and the
    # scalar loop.
    require_path(path)
    query, train, offsets = make_stress_problem(query_count, EDGE_SIZES, query_count, pool)
    check_result(NativeKernel(path=path).knn2(query, train, offsets), query, train, offsets)


# Tiles of the lane paths hold 2048 rows and 256 segments: sizes on both sides of those.
TILE_CASES = {
    "tile_edges": [2047, 1, 2048, 2049, 0, 1, 4095, 4097, 3, 0],
    "many_small": [1, 0, 7, 8, 9] * 70,
    "small_then_long": [3] * 300 + [5000, 2, 2046],
}


@pytest.mark.parametrize("case", list(TILE_CASES))
@pytest.mark.parametrize("path", PATHS)
def test_tiles_equal_reference(path, case, make_stress_problem, check_result):
    require_path(path)
    query, train, offsets = make_stress_problem(37, TILE_CASES[case], 40, pool=2)
    check_result(NativeKernel(path=path).knn2(query, train, offsets), query, train, offsets)


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("sizes", [EDGE_SIZES * 3, [300, 0, 257]], ids=["segments", "queries"])
@pytest.mark.parametrize("path", PATHS)
def test_threads_equal_reference(path, sizes, threads, make_stress_problem, check_result):
    # Many segments split by segment ranges; few segments split by queries (70 queries:
    # items of 32, 32 and 6).
    require_path(path)
    query, train, offsets = make_stress_problem(70, sizes, 50 + threads, pool=4)
    kernel = NativeKernel(threads=threads, path=path)
    check_result(kernel.knn2(query, train, offsets), query, train, offsets)


def test_environment_variable_forces_the_path(monkeypatch, make_problem, check_result):
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "scalar")
    kernel = NativeKernel()
    assert kernel.path == "scalar"
    query, train, offsets = make_problem("odd_sizes")
    check_result(kernel.knn2(query, train, offsets), query, train, offsets)


def test_unknown_path_is_a_config_error():
    with pytest.raises(ConfigError, match=r"'sse9' does not exist.*available here: auto, "):
        NativeKernel(path="sse9")


@pytest.mark.parametrize("path", PATHS)
def test_path_this_cpu_lacks_is_a_config_error_naming_the_available(path):
    if path in supported_paths():
        pytest.skip(f"this CPU has the {path} path")
    expected = rf"'{path}' is not available on this CPU; available here: auto, "
    with pytest.raises(ConfigError, match=expected + ", ".join(supported_paths())):
        NativeKernel(path=path)


def test_environment_variable_with_a_bad_path_is_a_config_error(monkeypatch):
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "nope")
    with pytest.raises(ConfigError, match="'nope' \\(from CLOUDVSLAM_NATIVE_PATH\\)"):
        NativeKernel()


@pytest.mark.parametrize("path", PATHS)
@pytest.mark.parametrize(
    "sizes",
    [
        [37, 0, 5, 64, 1, 200, 3, 3, 90, 12],  # many segments: split by segments
        [700, 450],  # few segments: split by queries
    ],
)
def test_two_threads_equal_one(path, sizes):
    require_path(path)
    rng = np.random.default_rng(30)
    query = rng.integers(0, 256, size=(150, 32), dtype=np.uint8)
    train = rng.integers(0, 256, size=(sum(sizes), 32), dtype=np.uint8)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    one = NativeKernel(threads=1, path=path).knn2(query, train, offsets)
    two = NativeKernel(threads=2, path=path).knn2(query, train, offsets)
    for field in ("best_index", "best_distance", "second_distance"):
        np.testing.assert_array_equal(getattr(one, field), getattr(two, field))


def _raw_call(query, train, offsets, path="auto", window_rows=None, output_cells=None):
    cells = (len(offsets) - 1) * len(query) if output_cells is None else output_cells
    outputs = [np.empty(cells, np.int32) for _ in range(3)]
    extra = () if window_rows is None else (window_rows,)
    native_module._hamming.knn2(query, train, offsets, *outputs, 1, path, *extra)
    return [output.reshape(len(offsets) - 1, len(query)) for output in outputs]


@pytest.mark.parametrize("path", VECTOR_PATHS)
@pytest.mark.parametrize("window_rows", [1, 5, 64])
def test_key_windows_merge_exactly(path, window_rows, make_problem, reference):
    # The real windows (2**23 rows for AVX-512, 2048 for AVX2 and NEON) are too large for a
    # test; short windows take the same merge.
    require_path(path)
    for case in ("duplicates", "odd_sizes", "long_segments"):
        query, train, offsets = make_problem(case)
        actual = _raw_call(query, train, offsets, path, window_rows)
        for got, expected in zip(actual, reference(query, train, offsets), strict=True):
            np.testing.assert_array_equal(got, expected)


def test_extension_checks_buffer_sizes():
    query = np.zeros((3, 32), np.uint8)
    train = np.zeros((4, 32), np.uint8)
    offsets = np.array([0, 1, 4], np.int64)
    with pytest.raises(ValueError, match="S \\* Q"):
        _raw_call(query, train, offsets, output_cells=5)
    with pytest.raises(ValueError, match="non-decreasing"):
        _raw_call(query, train, np.array([0, 3, 2, 4], np.int64))
    with pytest.raises(ValueError, match="train row count"):
        _raw_call(query, train, np.array([0, 1, 3], np.int64))
    with pytest.raises(ValueError, match="32-byte"):
        _raw_call(np.zeros(33, np.uint8), train, offsets, output_cells=3)
    with pytest.raises(ValueError, match="window_rows"):
        _raw_call(query, train, offsets, window_rows=0)
    with pytest.raises(ValueError, match="unknown code path 'sse9'"):
        _raw_call(query, train, offsets, path="sse9")
