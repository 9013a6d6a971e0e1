"""Examples the fuzzing found or the issue named, kept as plain tests: frames OpenCV's ORB
cannot take, and results files read back."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from cloudvslam.errors import ConfigError, DatabaseError, DatasetError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.results import read_frame_log, read_run, write_frame_log, write_json
from cloudvslam.types import LocalizationResult, Status

TINY_AND_ODD = [
    (1, 1),
    (5, 5),
    (30, 30),
    (1, 640),
    (480, 1),
    (2, 2, 3),
    (3, 3, 4),
    (10, 10, 1),
    (4, 4),
    (7, 700, 3),
]


@pytest.mark.parametrize("shape", TINY_AND_ODD)
@pytest.mark.parametrize(
    "settings",
    [{}, {"scale_factor": 2.0}, {"downscale": 0.1}, {"n_levels": 1}, {"edge_threshold": 1}],
)
def test_tiny_and_odd_frames_never_raise_cv2_error(shape, settings):
    image = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    try:
        features = FeatureExtractor(**settings).extract(image, source="frame 7")
    except FrameError as error:
        assert "frame 7" in str(error)
    except cv2.error as error:  # what OpenCV raised before
        pytest.fail(f"cv2.error for {shape} {settings}: {error}")
    else:
        assert features.descriptors.shape[1:] == (32,)


def test_a_frame_too_small_for_the_pyramid_says_what_it_needs():
    with pytest.raises(
        FrameError, match=r"frame 3: a 30x30 image is too small for ORB with 8 levels at scale 2"
    ):
        FeatureExtractor(scale_factor=2.0).extract(np.zeros((30, 30), np.uint8), source="frame 3")


@pytest.mark.parametrize(
    "settings",
    [
        {"n_features": 2**40},
        {"n_levels": 10**6},
        {"scale_factor": float("nan")},
        {"downscale": 0.0},
        {"downscale": 2.2250738585e-313},  # found by bench_fuzz: OverflowError before
        {"edge_threshold": -1},
    ],
)
def test_orb_settings_out_of_range_are_config_errors(settings):
    with pytest.raises(ConfigError, match="ORB settings out of range"):
        FeatureExtractor(**settings)


def test_json_holds_null_where_python_would_write_nan(tmp_path):
    path = tmp_path / "metrics.json"
    write_json(
        path, {"ate": float("nan"), "values": np.array([1.0, np.inf]), "n": np.float32("-inf")}
    )
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"ate": None, "values": [1.0, None], "n": None}


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (b'{"evaluation": ', r"metrics\.json:1: not JSON"),
        (b"[1, 2]", r"metrics\.json: expected a JSON object"),
        (b"\xff\xfe{}", r"metrics\.json:1: not UTF-8"),
        (b"[" * 100_000, r"metrics\.json"),
    ],
)
def test_a_malformed_metrics_file_is_a_dataset_error(tmp_path, content, pattern):
    (tmp_path / "trajectory.txt").write_text("1.0 0 0 0 0 0 0 1\n")
    (tmp_path / "metrics.json").write_bytes(content)
    with pytest.raises(DatasetError, match=pattern):
        read_run(tmp_path)


def frame_log(tmp_path):
    path = tmp_path / "frames.csv"
    write_frame_log(
        path, [LocalizationResult(0, 1_000, Status.LOST), LocalizationResult(1, 2_000, Status.LOST)]
    )
    return path


@pytest.mark.parametrize(
    ("edit", "pattern"),
    [
        (lambda text: text.encode() + b"\xff\n", r"frames\.csv:4: not UTF-8"),
        (lambda text: text.replace("2000", "2\x00000").encode(), r"frames\.csv:3: malformed row"),
        (lambda text: (text + "x" * 200_000 + "\n").encode(), r"frames\.csv:4: not CSV"),
        (lambda text: (text + "5,1.0,lost\n").encode(), r"frames\.csv:4: malformed row"),
        (
            lambda text: text.replace("1,0.0000020", "1e400,0.0000020").encode(),
            r"frames\.csv:3: malformed",
        ),
        (
            lambda text: text.replace("0.000001000", "1" * 5000).encode(),
            r"frames\.csv:2: malformed row",
        ),
        (lambda text: text.replace("0.000001000", "nan").encode(), r"frames\.csv:2: malformed row"),
    ],
)
def test_a_malformed_frame_log_names_the_line(tmp_path, edit, pattern):
    path = frame_log(tmp_path)
    path.write_bytes(edit(path.read_text()))
    with pytest.raises(DatasetError, match=pattern):
        read_frame_log(path)


def test_a_corrupt_page_that_repeats_rows_ends_the_read_instead_of_filling_memory():
    """Found by bench_fuzz: one overwritten page made ``WHERE id > 3`` return ids 2 and 3
    again, and iter_landmarks read the same batch forever (16 GB in a minute)."""
    import importlib.util
    import sys
    from pathlib import Path

    name = "cloudvslam_fuzz_targets"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("targets.py"))
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    targets = sys.modules[name]
    patch = b"\xeb\xc8\x9c\x148\x14\x0e\xce#^\x8f\xa0\x9d;\x08\x91S]\xcc\xac$\x86"
    # The patch ends a page and overwrites the next one's b-tree header: at 131071 in the base
    # database of schema 2, at 24575 in that of schema 3 (found again by scanning every offset).
    # Once an endless read (16 GB a minute); now an error (bench_fuzz times every input).
    with pytest.raises(DatabaseError, match=r"map\.db: table landmarks: row \d+ returned again"):
        targets.check_database_file([("overwrite", 24575, patch)])
