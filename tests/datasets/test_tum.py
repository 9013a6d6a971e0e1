from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.base import format_timestamp, parse_timestamp_ns
from cloudvslam.datasets.tum import (
    PUBLISHED_INTRINSICS,
    TumDataset,
    associate_one_to_one,
    read_trajectory,
    write_tum_sequence,
)
from cloudvslam.errors import DatasetError, FrameError
from cloudvslam.geometry import pose_from_rt
from cloudvslam.types import Camera, Frame


def write_small_tum(folder: Path, name_hint: str = "") -> Path:
    """Three colour frames, depth 5 ms and 30 ms off, ground truth at 100 Hz, by hand."""
    folder.mkdir(parents=True)
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    rng = np.random.default_rng(0)
    rgb_lines = [f"# color images\n# file: '{name_hint}'\n# timestamp filename"]
    depth_lines = ["# depth maps"]
    for i, stamp in enumerate(["100.000000", "100.033333", "100.066667"]):
        cv2.imwrite(
            str(folder / "rgb" / f"{stamp}.png"), rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
        )
        rgb_lines.append(f"{stamp} rgb/{stamp}.png")
        depth = np.full((24, 32), 5000 * (i + 1), dtype=np.uint16)
        depth[0, 0] = 0
        # frame 1's depth is 30 ms away: beyond the 20 ms association limit
        depth_stamp = f"{float(stamp) + (0.030 if i == 1 else 0.005):.6f}"
        cv2.imwrite(str(folder / "depth" / f"{depth_stamp}.png"), depth)
        depth_lines.append(f"{depth_stamp} depth/{depth_stamp}.png")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    truth = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(8):
        truth.append(f"{100 + k * 0.01:.4f} {k} 0 0 0 0 0 1")
    (folder / "groundtruth.txt").write_text("\n".join(truth) + "\n")
    return folder


def test_reads_frames_with_association_and_published_intrinsics(tmp_path):
    folder = write_small_tum(tmp_path / "rgbd_dataset_freiburg3_desk")
    dataset = open_dataset(folder)
    assert isinstance(dataset, TumDataset)
    assert len(dataset) == 3
    expected = PUBLISHED_INTRINSICS["freiburg3"]
    assert (dataset.camera.fx, dataset.camera.cy) == (expected.fx, expected.cy)
    assert (dataset.camera.width, dataset.camera.height) == (32, 24)
    frame0 = dataset.load_frame(0)
    assert frame0.timestamp_ns == 100_000_000_000
    assert frame0.depth_m is not None and np.isnan(frame0.depth_m[0, 0])
    assert frame0.depth_m[1, 1] == pytest.approx(1.0)
    assert dataset.load_frame(1).depth_m is None  # its depth is 30 ms away
    # Ground truth at 100 Hz: frame 1 (100.0333) is nearest to 100.03 -> tx = 3.
    assert dataset.ground_truth(1)[0, 3] == pytest.approx(3.0)
    assert dataset.load_frame(2, with_depth=False).depth_m is None


def test_intrinsics_from_the_file_header(tmp_path):
    folder = write_small_tum(tmp_path / "plain", name_hint="rgbd_dataset_freiburg3_long_office.bag")
    assert open_dataset(folder).camera.fx == PUBLISHED_INTRINSICS["freiburg3"].fx


def test_unknown_camera_names_the_path_and_the_remedies(tmp_path):
    folder = write_small_tum(tmp_path / "plain")
    with pytest.raises(DatasetError, match=r"plain.*--intrinsics"):
        open_dataset(folder)


def test_malformed_lines_name_file_and_line(tmp_path):
    folder = write_small_tum(tmp_path / "fr1")
    lines = (folder / "groundtruth.txt").read_text().splitlines()
    lines[3] = "100.02 1 2 3 0 0 0"  # 7 fields
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(
        DatasetError, match=r"groundtruth.txt:4: expected 'timestamp tx ty tz qx qy qz qw'"
    ):
        open_dataset(folder)
    lines[3] = "100.02 1 2 3 0 0 0 0"  # zero quaternion
    (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"groundtruth.txt:4: quaternion"):
        open_dataset(folder)
    (folder / "groundtruth.txt").unlink()
    rgb = (folder / "rgb.txt").read_text().splitlines()
    rgb[4] = "not-a-time rgb/x.png"
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    with pytest.raises(DatasetError, match=r"rgb.txt:5: 'not-a-time' is not a timestamp"):
        open_dataset(folder)


def test_a_timestamp_repeated_in_the_image_list_names_both_lines(tmp_path):
    folder = write_small_tum(tmp_path / "fr1")
    rgb = (folder / "rgb.txt").read_text().splitlines()
    assert rgb[4].startswith("100.033333 ")
    rgb[5] = "100.0333330 rgb/100.066667.png"  # the same instant, written otherwise
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    with pytest.raises(DatasetError, match=r"rgb.txt:6: timestamp 100.0333330 repeats line 5$"):
        open_dataset(folder)


def test_an_unreadable_image_is_a_frame_error_naming_the_file(tmp_path):
    folder = write_small_tum(tmp_path / "freiburg1")
    broken = sorted((folder / "rgb").iterdir())[1]
    broken.write_bytes(b"not a png")
    dataset = open_dataset(folder)
    dataset.load_frame(0)
    with pytest.raises(FrameError, match=broken.name):
        dataset.load_frame(1)


def test_timestamps_survive_a_round_trip_exactly():
    for text in ("1305031102.175304", "0.033333333", "12", "1.5e2"):
        stamp = parse_timestamp_ns(text)
        assert parse_timestamp_ns(format_timestamp(stamp)) == stamp
    assert parse_timestamp_ns("1305031102.175304") == 1305031102175304000
    assert format_timestamp(33_333_333) == "0.033333333"


def test_one_to_one_association_uses_each_partner_once():
    first = np.array([0, 10, 20]) * 1_000_000
    second = np.array([1, 11, 12]) * 1_000_000
    # 10 ms pairs with 11 ms (closest); 20 ms then takes 12 ms (8 ms away), 0 takes 1.
    assert associate_one_to_one(first, second, 20_000_000).tolist() == [0, 1, 2]
    assert associate_one_to_one(first, second, 1_500_000).tolist() == [0, 1, -1]


def test_write_and_read_back_a_sequence(tmp_path):
    camera = Camera(40, 30, 50.0, 51.0, 19.5, 14.5)
    rng = np.random.default_rng(5)
    frames = []
    for i in range(4):
        depth = rng.uniform(0.5, 4.0, (30, 40)).astype(np.float32)
        depth[0, :3] = np.nan
        frames.append(
            Frame(
                index=i,
                timestamp_ns=1_000_000_000 + i * 33_333_333,
                color_bgr=rng.integers(0, 255, (30, 40, 3), dtype=np.uint8),
                camera=camera,
                depth_m=depth,
                world_from_cam=pose_from_rt(np.eye(3), [i * 0.1, 0.0, 1.0]),
            )
        )
    assert write_tum_sequence(tmp_path / "seq", frames) == 4
    dataset = open_dataset(tmp_path / "seq")
    assert dataset.camera == camera
    for original in frames:
        loaded = dataset.load_frame(original.index)
        assert loaded.timestamp_ns == original.timestamp_ns
        np.testing.assert_array_equal(loaded.color_bgr, original.color_bgr)
        valid = np.isfinite(original.depth_m)
        np.testing.assert_allclose(loaded.depth_m[valid], original.depth_m[valid], atol=1.0 / 5000)
        assert np.all(np.isnan(loaded.depth_m[~valid]))
        np.testing.assert_allclose(loaded.world_from_cam, original.world_from_cam, atol=1e-9)
    stamps, _ = read_trajectory(tmp_path / "seq" / "groundtruth.txt")
    assert stamps.tolist() == [frame.timestamp_ns for frame in frames]
    selected = [index for index in FrameSelection.parse("1:4:2").indices(len(dataset))]
    assert selected == [1, 3]


def write_tum_640(folder: Path, depth_raw: np.ndarray) -> Path:
    """One 640 x 480 frame (colour noise, the given raw depth in 5000 units per metre)."""
    folder.mkdir(parents=True)
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    rng = np.random.default_rng(1)
    cv2.imwrite(str(folder / "rgb" / "1.0.png"), rng.integers(0, 255, (480, 640, 3), np.uint8))
    cv2.imwrite(str(folder / "depth" / "1.0.png"), depth_raw)
    (folder / "rgb.txt").write_text("1.0 rgb/1.0.png\n")
    (folder / "depth.txt").write_text("1.0 depth/1.0.png\n")
    (folder / "groundtruth.txt").write_text("1.0 1 2 3 0 0 0 1\n")
    return folder


@pytest.mark.parametrize("kinect", ["freiburg1", "freiburg2", "freiburg3"])
def test_the_rig_is_one_registered_camera_with_the_published_calibration(tmp_path, kinect):
    """TUM: colour and depth registered by the OpenNI driver, ground truth of the colour
    camera, the published intrinsics and distortion d0..d4 of each Kinect."""
    folder = write_small_tum(tmp_path / f"rgbd_dataset_{kinect}_xyz")
    dataset = open_dataset(folder)
    rig = dataset.rig
    assert rig.depth is None and rig.color_from_depth is None and rig.poses_of == "color"
    assert rig.color is dataset.camera
    published = {
        "freiburg1": (517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633),
        "freiburg2": (520.9, 521.0, 325.1, 249.7, 0.2312, -0.7849, -0.0033, -0.0001, 0.9172),
        "freiburg3": (535.4, 539.2, 320.1, 247.6, 0.0, 0.0, 0.0, 0.0, 0.0),
    }[kinect]
    camera = dataset.camera
    assert (camera.fx, camera.fy, camera.cx, camera.cy, *camera.distortion) == published
    # Registered: a frame's pose is the file's, unchanged.
    np.testing.assert_array_equal(dataset.load_frame(0).world_from_cam, dataset.ground_truth(0))


def test_depth_registered_to_the_raw_image_moves_into_the_undistorted_image(tmp_path):
    # Depth that encodes its raw pixel: 1 m + column / 1000 m + row / 100000 m (in 1/5000 m).
    rows, columns = np.mgrid[0:480, 0:640]
    raw = np.round((1.0 + columns / 1000 + rows / 100000) * 5000).astype(np.uint16)
    dataset = open_dataset(write_tum_640(tmp_path / "rgbd_dataset_freiburg1_desk", raw))
    camera = dataset.camera
    assert camera.has_distortion
    depth = dataset.load_frame(0).depth_m
    from cloudvslam.features import distort_points

    # A pixel of the undistorted image holds the depth of the raw pixel the lens put it on.
    for u, v in ((20, 20), (320, 240), (600, 450), (100, 400)):
        raw_u, raw_v = np.rint(distort_points(np.array([[u, v]], float), camera)[0]).astype(int)
        if 0 <= raw_u < 640 and 0 <= raw_v < 480:
            assert depth[v, u] == pytest.approx(raw[raw_v, raw_u] / 5000, abs=1e-6)
    # fr1's barrel distortion: the undistorted corners lie outside the raw image.
    assert np.isnan(depth[0, 0]) and np.isfinite(depth[240, 320])


def test_camera_file_gives_a_pinhole_rig_and_a_rig_file_wins(tmp_path):
    from cloudvslam.datasets import write_rig_file
    from cloudvslam.datasets.intrinsics import write_camera_file
    from cloudvslam.types import CameraRig

    folder = write_small_tum(tmp_path / "freiburg1")
    camera = Camera(32, 24, 30.0, 30.0, 15.5, 11.5)
    write_camera_file(folder, camera)
    dataset = open_dataset(folder)
    assert dataset.rig == CameraRig.registered(camera)
    distorted = Camera(32, 24, 30.0, 30.0, 15.5, 11.5, k1=-0.1, k2=0.02)
    write_camera_file(folder, distorted)
    assert open_dataset(folder).camera == distorted
    rig = CameraRig(camera, Camera(32, 24, 33.0, 33.0, 16.0, 12.0), np.eye(4), "depth")
    write_rig_file(folder / "rig.json", rig)
    assert open_dataset(folder).rig == rig
