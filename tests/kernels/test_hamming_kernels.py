"""Every available kernel against the independent reference, and the registry."""

import numpy as np
import pytest
from hamming_cases import CASES

from cloudvslam.errors import ConfigError
from cloudvslam.kernels import (
    KERNELS,
    NativeKernel,
    OpencvKernel,
    auto_kernel_name,
    available_kernels,
    make_kernel,
    supported_paths,
)
from cloudvslam.kernels import native as native_module


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("name", list(KERNELS))
def test_kernel_equals_reference(name, case, make_problem, check_result, kernel_available):
    kernel_available(name)
    query, train, offsets = make_problem(case)
    check_result(make_kernel(name).knn2(query, train, offsets), query, train, offsets)


def test_all_kernels_agree_on_tie_heavy_data():
    rng = np.random.default_rng(20)
    pool = rng.integers(0, 256, size=(3, 32), dtype=np.uint8)
    train = pool[rng.integers(0, 3, size=600)]
    query = np.concatenate([pool, rng.integers(0, 256, size=(40, 32), dtype=np.uint8)])
    offsets = np.array([0, 17, 17, 250, 251, 600])
    results = [make_kernel(name).knn2(query, train, offsets) for name in available_kernels()]
    for result in results[1:]:
        for field in ("best_index", "best_distance", "second_distance"):
            np.testing.assert_array_equal(getattr(result, field), getattr(results[0], field))


def test_extremes_have_distance_256(make_problem):
    query, train, offsets = make_problem("extremes")
    result = make_kernel("numpy").knn2(query, train, offsets)
    # Query 0 is all zeros; segment 0 is (all ones, all zeros): best 0 at row 1, second 256.
    assert result.best_index[0, 0] == 1
    assert result.best_distance[0, 0] == 0
    assert result.second_distance[0, 0] == 256
    # Segment 2 is (all ones, all ones): query 0 is 256 away from both, the lower row wins.
    assert result.best_index[2, 0] == 3
    assert result.best_distance[2, 0] == result.second_distance[2, 0] == 256
    # Segment 1 has a single row: no second distance.
    assert result.second_distance[1, 0] == 257


@pytest.mark.parametrize("name", list(KERNELS))
def test_non_contiguous_inputs(name, make_problem, check_result, kernel_available):
    kernel_available(name)
    query, train, offsets = make_problem("odd_sizes")
    strided_query = np.repeat(query, 2, axis=0)[::2]
    fortran_train = np.asfortranarray(train)
    assert not strided_query.flags.c_contiguous and not fortran_train.flags.c_contiguous
    result = make_kernel(name).knn2(strided_query, fortran_train, offsets.astype(np.int32))
    check_result(result, query, train, offsets)


def _bad_inputs():
    good_query = np.zeros((3, 32), np.uint8)
    good_train = np.zeros((4, 32), np.uint8)
    good_offsets = np.array([0, 1, 4])
    return [
        ("query dtype", good_query.astype(np.int16), good_train, good_offsets),
        ("train dtype", good_query, good_train.astype(np.float32), good_offsets),
        ("query width", np.zeros((3, 31), np.uint8), good_train, good_offsets),
        ("train 1-D", good_query, np.zeros(128, np.uint8), good_offsets),
        ("offsets float", good_query, good_train, good_offsets.astype(float)),
        ("offsets 2-D", good_query, good_train, good_offsets[None, :]),
        ("offsets empty", good_query, good_train, np.zeros(0, np.int64)),
        ("offsets start", good_query, good_train, np.array([1, 4])),
        ("offsets end", good_query, good_train, np.array([0, 3])),
        ("offsets decreasing", good_query, good_train, np.array([0, 3, 2, 4])),
    ]


@pytest.mark.parametrize(("label", "query", "train", "offsets"), _bad_inputs())
@pytest.mark.parametrize("name", list(KERNELS))
def test_bad_input_raises_value_error(name, label, query, train, offsets, kernel_available):
    kernel_available(name)
    with pytest.raises(ValueError):
        make_kernel(name).knn2(query, train, offsets)


def test_unknown_kernel_is_a_config_error():
    with pytest.raises(ConfigError, match=r"'nope'.*numpy.*native"):
        make_kernel("nope")


def test_bad_thread_count_is_a_config_error():
    with pytest.raises(ConfigError):
        make_kernel("numpy", threads=0)


def test_registry_and_auto():
    assert list(KERNELS) == ["numpy", "faiss", "opencv", "native"]
    assert "numpy" in available_kernels()
    auto = make_kernel("auto")
    assert auto.exact
    assert auto.name == auto_kernel_name()
    if NativeKernel.is_available() and supported_paths()[0] in ("avx512", "avx2", "neon"):
        assert auto.name == "native"
    elif "faiss" in available_kernels():
        assert auto.name == "faiss"
    else:
        assert auto.name == "numpy"


def test_auto_skips_native_without_a_vector_path(monkeypatch, kernel_available):
    kernel_available("native")
    monkeypatch.setattr(native_module._hamming, "supported_paths", lambda: ("popcnt", "scalar"))
    assert auto_kernel_name() == ("faiss" if "faiss" in available_kernels() else "numpy")
    monkeypatch.setattr(native_module._hamming, "supported_paths", lambda: ("neon", "scalar"))
    assert auto_kernel_name() == "native"


def test_opencv_splits_long_segments(make_problem, check_result, kernel_available):
    kernel_available("opencv")
    query, train, offsets = make_problem("odd_sizes")
    kernel = OpencvKernel(max_train_rows=7)
    check_result(kernel.knn2(query, train, offsets), query, train, offsets)


@pytest.mark.parametrize("name", list(KERNELS))
def test_threads_do_not_change_results(name, make_problem, kernel_available):
    kernel_available(name)
    query, train, offsets = make_problem("odd_sizes")
    one = make_kernel(name, threads=1).knn2(query, train, offsets)
    two = make_kernel(name, threads=2).knn2(query, train, offsets)
    for field in ("best_index", "best_distance", "second_distance"):
        np.testing.assert_array_equal(getattr(one, field), getattr(two, field))
