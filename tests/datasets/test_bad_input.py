"""Bad input in dataset files: a one-line DatasetError naming file and line, quickly.

Also the frame-size rule every reader applies: a frame must have its camera's size.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudvslam.datasets import Intrinsics, open_dataset, seven_scenes
from cloudvslam.datasets.base import parse_timestamp_ns
from cloudvslam.datasets.intrinsics import read_camera_file
from cloudvslam.datasets.rosbag import RosbagDataset, make_typestore
from cloudvslam.datasets.tum import read_file_list, read_trajectory
from cloudvslam.errors import DatasetError, FrameError

EDGE_TIMESTAMPS = [
    "1e308",
    "9e18",
    "nan",
    "inf",
    "-inf",
    "1" * 5000,
    "1e999999999",
    "1e9999999999999999999999",
    "9" * 30,
    "0x1p3",
]


def assert_quick_dataset_error(function, pattern: str) -> None:
    """A one-line DatasetError (how long it takes is bench_fuzz's business, not a test's)."""
    with pytest.raises(DatasetError, match=pattern) as caught:
        function()
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize("stamp", EDGE_TIMESTAMPS)
def test_edge_timestamps_in_a_file_list(tmp_path, stamp):
    path = tmp_path / "rgb.txt"
    path.write_text(f"# colour\n1.0 rgb/a.png\n{stamp} rgb/b.png\n")
    assert_quick_dataset_error(lambda: read_file_list(path), r"rgb\.txt:3: ")


@pytest.mark.parametrize("stamp", EDGE_TIMESTAMPS)
def test_edge_timestamps_in_a_trajectory(tmp_path, stamp):
    path = tmp_path / "groundtruth.txt"
    path.write_text(f"1.0 0 0 0 0 0 0 1\n{stamp} 0 0 0 0 0 0 1\n")
    assert_quick_dataset_error(lambda: read_trajectory(path), r"groundtruth\.txt:2: ")


def test_timestamps_at_the_int64_edge_are_bounded():
    assert parse_timestamp_ns("9000000000") == 9_000_000_000_000_000_000  # fits int64
    assert parse_timestamp_ns("-9e9") == -9_000_000_000_000_000_000
    assert parse_timestamp_ns("1e-400") == 0  # below a nanosecond: rounds to 0
    with pytest.raises(ValueError, match="out of range"):
        parse_timestamp_ns("9000000001")


@pytest.mark.parametrize(
    "values",
    [
        "1e308 0 0 0 0 0 1",
        "0 0 0 1e308 1e308 0 0",
        "nan 0 0 0 0 0 1",
        "0 0 0 " + "9" * 400 + " 0 0 1",
    ],
)
def test_huge_or_non_finite_poses_in_a_trajectory(tmp_path, values):
    path = tmp_path / "groundtruth.txt"
    path.write_text(f"1.0 {values}\n")
    assert_quick_dataset_error(lambda: read_trajectory(path), r"groundtruth\.txt:1: ")


@pytest.mark.parametrize(
    ("fields", "pattern"),
    [
        ({"fx": float("nan")}, "finite"),
        ({"fx": float("inf")}, "finite"),
        ({"fy": -5.0}, "positive"),
        ({"fy": 0}, "positive"),
        ({"cx": 1e300}, "beyond"),
        ({"width": 1e400}, "width"),
        ({"width": 10**5000}, "expected JSON"),
        ({"height": -1}, "height"),
        ({"height": True}, "height"),
        ({"width": "640"}, "width"),
        ({"fx": "585"}, "fx .* not a number"),
        ({"fx": [1, 2]}, "fx .* not a number"),
        ({"fx": None}, "fx .* not a number"),
    ],
)
def test_camera_file_values_at_the_edge(tmp_path, fields, pattern):
    camera = {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}
    camera.update(fields)
    path = tmp_path / "camera.json"
    if fields.get("width") == 10**5000:
        path.write_text(
            json.dumps({**camera, "width": 1}).replace('"width": 1', '"width": ' + "9" * 5000)
        )
    else:
        path.write_text(json.dumps(camera))  # NaN/Infinity written bare, as Python does
    assert_quick_dataset_error(lambda: read_camera_file(path), rf"camera\.json: .*{pattern}")


@pytest.mark.parametrize(
    "text", ["[" * 100_000, "[1, 2]", '"camera"', "", "{", "\ufeff{}", '{"width": 1e400}']
)
def test_camera_files_that_are_not_the_object(tmp_path, text):
    path = tmp_path / "camera.json"
    path.write_text(text)
    assert_quick_dataset_error(lambda: read_camera_file(path), r"camera\.json")


@pytest.mark.parametrize(
    "text",
    ["nan,1,2,3", "1,inf,2,3", "1,1,nan,3", "1,1,2,-inf", "-1,1,2,3", "0,1,2,3", "1e400,1,1,1"],
)
def test_non_finite_or_non_positive_intrinsics_are_rejected(text):
    with pytest.raises(ValueError, match="intrinsics"):
        Intrinsics.parse(text)


def write_non_utf8(path: Path, good: str) -> None:
    path.write_bytes(good.encode() + b"\xff\xfe bad bytes \x80\n")


@pytest.mark.parametrize(
    ("name", "read"),
    [
        ("rgb.txt", read_file_list),
        ("groundtruth.txt", read_trajectory),
        ("camera.json", read_camera_file),
        ("frame-000000.pose.txt", lambda path: seven_scenes.read_pose_file(path)),
    ],
)
def test_non_utf8_files_are_dataset_errors_naming_the_line(tmp_path, name, read):
    path = tmp_path / name
    write_non_utf8(path, "# a comment line\n")
    assert_quick_dataset_error(lambda: read(path), rf"{name}:2: not UTF-8 text \(byte 0xff")


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n0 0 0 1\n", "expected a 4x4 matrix"),
        ("1 0 0 1e400\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ":1: values must be finite"),
        ("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ":1: values must be finite"),
        ("1 0 0 1e300\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ":1: values must be finite"),
    ],
)
def test_seven_scenes_pose_files_at_the_edge(tmp_path, text, pattern):
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text(text)
    assert_quick_dataset_error(lambda: seven_scenes.read_pose_file(path), pattern)


# The frame-size rule, for every reader.


def write_tum(folder: Path, sizes: list[tuple[int, int]]) -> Path:
    (folder / "rgb").mkdir(parents=True)
    rng = np.random.default_rng(0)
    lines = []
    for i, (width, height) in enumerate(sizes):
        cv2.imwrite(
            str(folder / "rgb" / f"{i}.png"), rng.integers(0, 255, (height, width, 3), np.uint8)
        )
        lines.append(f"{i}.0 rgb/{i}.png")
    (folder / "rgb.txt").write_text("\n".join(lines) + "\n")
    return folder


def test_tum_rejects_a_frame_of_another_size(tmp_path):
    dataset = open_dataset(write_tum(tmp_path / "fr1", [(64, 48), (128, 96), (64, 48)]))
    assert (dataset.camera.width, dataset.camera.height) == (64, 48)
    dataset.load_frame(0)
    with pytest.raises(FrameError, match=r"rgb/1\.png: image is 128x96, but the camera .* 64x48"):
        dataset.load_frame(1)
    dataset.load_frame(2)


def test_tum_rejects_frames_that_do_not_match_camera_json(tmp_path):
    folder = write_tum(tmp_path / "seq", [(64, 48)])
    camera = {"width": 640, "height": 480, "fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0}
    (folder / "camera.json").write_text(json.dumps(camera))
    with pytest.raises(
        FrameError, match=r"image is 64x48, but the camera of this sequence is 640x480"
    ):
        open_dataset(folder).load_frame(0)


def test_seven_scenes_rejects_a_frame_of_another_size(tmp_path):
    rng = np.random.default_rng(0)
    for i, (height, width) in enumerate([(48, 64), (96, 128)]):
        cv2.imwrite(
            str(tmp_path / f"frame-{i:06d}.color.png"),
            rng.integers(0, 255, (height, width, 3), np.uint8),
        )
    dataset = open_dataset(tmp_path)
    dataset.load_frame(0)
    with pytest.raises(FrameError, match=r"frame-000001\.color\.png: image is 128x96.*64x48"):
        dataset.load_frame(1)


def write_bag(path: Path, sizes: list[tuple[int, int]], k: list[float] | None = None) -> Path:
    from rosbags.rosbag1 import Writer

    store = make_typestore()
    types = store.types
    rng = np.random.default_rng(0)

    def header(stamp_ns):
        return types["std_msgs/msg/Header"](
            seq=0,
            stamp=types["builtin_interfaces/msg/Time"](
                sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9
            ),
            frame_id="camera",
        )

    with Writer(path) as writer:
        color = writer.add_connection(
            "/camera/rgb/image_color", "sensor_msgs/msg/Image", typestore=store
        )
        info = writer.add_connection(
            "/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store
        )
        for i, (width, height) in enumerate(sizes):
            stamp = 10**9 + i * 33_333_333
            if k is not None:
                message = types["sensor_msgs/msg/CameraInfo"](
                    header=header(stamp),
                    height=height,
                    width=width,
                    distortion_model="plumb_bob",
                    D=np.zeros(5),
                    K=np.array(k, dtype=np.float64),
                    R=np.eye(3).reshape(9),
                    P=np.zeros(12),
                    binning_x=0,
                    binning_y=0,
                    roi=types["sensor_msgs/msg/RegionOfInterest"](
                        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                    ),
                )
                writer.write(
                    info, stamp, store.serialize_ros1(message, "sensor_msgs/msg/CameraInfo")
                )
            image = types["sensor_msgs/msg/Image"](
                header=header(stamp),
                height=height,
                width=width,
                encoding="rgb8",
                is_bigendian=0,
                step=width * 3,
                data=rng.integers(0, 255, height * width * 3, dtype=np.uint8),
            )
            writer.write(color, stamp, store.serialize_ros1(image, "sensor_msgs/msg/Image"))
    return path


K_OK = [50.0, 0, 31.5, 0, 50.0, 23.5, 0, 0, 1]


def test_rosbag_rejects_a_frame_of_another_size(tmp_path):
    dataset = RosbagDataset(write_bag(tmp_path / "seq.bag", [(64, 48), (128, 96)], K_OK))
    dataset.load_frame(0)
    with pytest.raises(FrameError, match=r"seq\.bag: .*image is 128x96, but the camera .* 64x48"):
        dataset.load_frame(1)
    dataset.close()


@pytest.mark.parametrize(
    ("k", "pattern"),
    [
        ([float("nan"), 0, 31.5, 0, 50.0, 23.5, 0, 0, 1], "finite"),
        ([50.0, 0, float("inf"), 0, 50.0, 23.5, 0, 0, 1], "finite"),
        ([-50.0, 0, 31.5, 0, 50.0, 23.5, 0, 0, 1], "positive"),
        ([50.0, 0, 31.5, 0, 0.0, 23.5, 0, 0, 1], "positive"),
    ],
)
def test_rosbag_rejects_an_unusable_camera_info(tmp_path, k, pattern):
    bag = write_bag(tmp_path / "seq.bag", [(64, 48)], k)
    with pytest.raises(
        DatasetError, match=rf"seq\.bag: /camera/rgb/camera_info CameraInfo K .*{pattern}"
    ):
        RosbagDataset(bag)


def test_rosbag_with_an_uncalibrated_camera_info_needs_intrinsics(tmp_path):
    bag = write_bag(tmp_path / "seq.bag", [(64, 48)], [0.0] * 9)  # ROS: all zero = uncalibrated
    with pytest.raises(DatasetError, match="unknown camera"):
        RosbagDataset(bag)
    dataset = RosbagDataset(bag, Intrinsics(50.0, 50.0, 31.5, 23.5))
    assert dataset.camera.fx == 50.0
    dataset.close()
