from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudvslam.datasets import open_dataset
from cloudvslam.datasets.seven_scenes import SevenScenesDataset
from cloudvslam.errors import DatasetError


def write_frames(folder: Path, count: int = 3) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(count):
        stem = folder / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.png", rng.integers(0, 255, (12, 16, 3), dtype=np.uint8))
        depth = np.full((12, 16), 1500, dtype=np.uint16)
        depth[0, 0], depth[0, 1] = 0, 65535
        cv2.imwrite(f"{stem}.depth.png", depth)
        pose = np.eye(4)
        pose[:3, 3] = [i, 0, 0]
        np.savetxt(f"{stem}.pose.txt", pose)
    return folder


def test_reads_the_per_frame_layout(tmp_path):
    dataset = open_dataset(write_frames(tmp_path / "seq-01"))
    assert isinstance(dataset, SevenScenesDataset)
    assert len(dataset) == 3
    assert dataset.timestamp_ns(2) == round(2 * 1e9 / 30)
    assert (dataset.camera.fx, dataset.camera.cx, dataset.camera.cy) == (585.0, 320.0, 240.0)
    frame = dataset.load_frame(1)
    assert np.isnan(frame.depth_m[0, 0]) and np.isnan(frame.depth_m[0, 1])  # 0 and 65535
    assert frame.depth_m[5, 5] == pytest.approx(1.5)
    assert frame.world_from_cam[0, 3] == 1.0


def test_bad_pose_files_name_file_and_line(tmp_path):
    folder = write_frames(tmp_path / "seq")
    (folder / "frame-000001.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n")
    dataset = open_dataset(folder)
    with pytest.raises(DatasetError, match=r"frame-000001.pose.txt:3: expected 4 numbers"):
        dataset.ground_truth(1)
    (folder / "frame-000002.pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"frame-000002.pose.txt: not a rigid"):
        dataset.ground_truth(2)


def test_missing_depth_gives_frames_without_depth(tmp_path):
    folder = write_frames(tmp_path / "seq", count=2)
    for path in folder.glob("*.depth.png"):
        path.unlink()
    dataset = open_dataset(folder)
    assert not dataset.has_depth
    assert dataset.load_frame(0).depth_m is None


def test_the_shared_redkitchen_sequence(seven_scenes):
    dataset = open_dataset(seven_scenes)
    assert len(dataset) == 1000
    frame = dataset.load_frame(0)
    assert frame.color_bgr.shape == (480, 640, 3)
    assert frame.depth_m.shape == (480, 640)
    expected = np.loadtxt(seven_scenes / "frame-000000.pose.txt")
    np.testing.assert_array_equal(frame.world_from_cam, expected)
    assert dataset.timestamp_ns(15) - dataset.timestamp_ns(0) == 500_000_000
