"""The native kernel's code paths, threads and C-level checks."""

import numpy as np
import pytest

from cloudvslam.errors import ConfigError
from cloudvslam.kernels import NativeKernel, supported_paths
from cloudvslam.kernels import native as native_module


@pytest.fixture(autouse=True)
def native_built(kernel_available):
    """Every test here needs the extension: skip without it, fail under CI=true."""
    kernel_available("native")


PATH_CASES = [
    "no_queries",
    "no_train_rows",
    "empty_segments",
    "single_row_segments",
    "odd_sizes",
    "one_query",
    "duplicates",
    "extremes",
    "long_segments",
    "large",
]


def test_scalar_path_is_always_supported():
    assert "scalar" in supported_paths()


@pytest.mark.parametrize("case", PATH_CASES)
@pytest.mark.parametrize("path", ["avx512", "popcnt", "scalar"])
def test_each_path_equals_reference(path, case, make_problem, check_result):
    if path not in supported_paths():
        pytest.skip(f"this CPU has no {path} path")
    query, train, offsets = make_problem(case)
    check_result(NativeKernel(path=path).knn2(query, train, offsets), query, train, offsets)


def test_environment_variable_forces_the_path(monkeypatch, make_problem, check_result):
    monkeypatch.setenv(native_module.PATH_ENVIRONMENT_VARIABLE, "scalar")
    kernel = NativeKernel()
    assert kernel.path == "scalar"
    query, train, offsets = make_problem("odd_sizes")
    check_result(kernel.knn2(query, train, offsets), query, train, offsets)


def test_unknown_path_is_a_config_error():
    with pytest.raises(ConfigError, match="'sse9'"):
        NativeKernel(path="sse9")


@pytest.mark.parametrize("path", ["avx512", "popcnt", "scalar"])
@pytest.mark.parametrize(
    "sizes",
    [
        [37, 0, 5, 64, 1, 200, 3, 3, 90, 12],  # many segments: split by segments
        [700, 450],  # few segments: split by queries
    ],
)
def test_two_threads_equal_one(path, sizes):
    if path not in supported_paths():
        pytest.skip(f"this CPU has no {path} path")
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


@pytest.mark.skipif("avx512" not in supported_paths(), reason="no AVX-512 VPOPCNTDQ")
@pytest.mark.parametrize("window_rows", [1, 5, 64])
def test_avx512_key_windows_merge_exactly(window_rows, make_problem, reference):
    # The real window (2**23 rows) is too large for a test; short windows take the same merge.
    for case in ("duplicates", "odd_sizes", "long_segments"):
        query, train, offsets = make_problem(case)
        actual = _raw_call(query, train, offsets, "avx512", window_rows)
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
