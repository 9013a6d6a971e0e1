from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudvslam.datasets import open_dataset, write_rig_file
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.datasets.seven_scenes import (
    COLOR_CAMERA,
    COLOR_FROM_DEPTH,
    DEFAULT_RIG,
    DEPTH_CAMERA,
    SevenScenesDataset,
)
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import invert_pose, is_rigid, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.types import Camera, CameraRig


def write_frames(folder: Path, count: int = 3, size=(16, 12)) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    width, height = size
    for i in range(count):
        stem = folder / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.png", rng.integers(0, 255, (height, width, 3), dtype=np.uint8))
        depth = np.full((height, width), 1500, dtype=np.uint16)
        depth[0, 0], depth[0, 1] = 0, 65535
        cv2.imwrite(f"{stem}.depth.png", depth)
        pose = np.eye(4)
        pose[:3, 3] = [i, 0, 0]
        np.savetxt(f"{stem}.pose.txt", pose)
    return folder


def registered_rig(width=16, height=12) -> CameraRig:
    """One pinhole camera, depth registered, poses of that camera (no conversion)."""
    return CameraRig.registered(Camera(width, height, 10.0, 10.0, 7.5, 5.5))


def test_reads_the_per_frame_layout(tmp_path):
    dataset = open_dataset(write_frames(tmp_path / "seq-01"), rig=registered_rig())
    assert isinstance(dataset, SevenScenesDataset)
    assert len(dataset) == 3
    assert dataset.timestamp_ns(2) == round(2 * 1e9 / 30)
    frame = dataset.load_frame(1)
    assert np.isnan(frame.depth_m[0, 0]) and np.isnan(frame.depth_m[0, 1])  # 0 and 65535
    assert frame.depth_m[5, 5] == pytest.approx(1.5)
    assert frame.world_from_cam[0, 3] == 1.0


def test_the_default_rig_is_the_kinect_of_seven_scenes(tmp_path):
    """Depth camera as published (Shotton et al. 2013), the LIRIS extrinsic DSAC*/ACE use,
    the colour camera calibrated on redkitchen 0:500, poses of the depth camera."""
    dataset = open_dataset(write_frames(tmp_path / "seq", size=(640, 480)))
    rig = dataset.rig
    assert rig is DEFAULT_RIG
    assert dataset.camera == rig.color == COLOR_CAMERA
    assert (rig.depth.fx, rig.depth.fy, rig.depth.cx, rig.depth.cy) == (585.0, 585.0, 320.0, 240.0)
    assert rig.depth == DEPTH_CAMERA
    assert (COLOR_CAMERA.fx, COLOR_CAMERA.fy, COLOR_CAMERA.cx, COLOR_CAMERA.cy) == (
        532.4,
        532.8,
        319.8,
        240.0,
    )
    assert (COLOR_CAMERA.k1, COLOR_CAMERA.k2) == (-0.133, 0.088)
    assert rig.poses_of == "depth"
    np.testing.assert_array_equal(rig.color_from_depth, COLOR_FROM_DEPTH)
    assert is_rigid(COLOR_FROM_DEPTH, 1e-9)
    # The depth camera sits 2.56 cm to the colour camera's left (x, seen from behind).
    assert COLOR_FROM_DEPTH[0, 3] == pytest.approx(-0.02556, abs=1e-5)
    assert np.linalg.norm(COLOR_FROM_DEPTH[:3, 3]) == pytest.approx(0.02564, abs=1e-5)


def test_frames_are_in_the_colour_cameras_convention(tmp_path):
    dataset = open_dataset(write_frames(tmp_path / "seq", size=(640, 480)))
    published = np.loadtxt(tmp_path / "seq" / "frame-000002.pose.txt")
    np.testing.assert_allclose(dataset.ground_truth(2), published, atol=1e-12)
    frame = dataset.load_frame(2)
    # world_from_color = world_from_depth @ depth_from_color
    np.testing.assert_allclose(
        frame.world_from_cam, published @ invert_pose(COLOR_FROM_DEPTH), atol=1e-12
    )
    np.testing.assert_allclose(
        dataset.rig.dataset_pose(frame.world_from_cam), published, atol=1e-12
    )
    # Depth is registered into the colour image: a flat 1.5 m wall ahead of the depth camera
    # is seen by the colour camera at 1.5 m + its offset along z, with no depth where the
    # depth camera does not see (the colour camera's left edge, 2.6 cm to its right).
    valid = np.isfinite(frame.depth_m)
    assert 0.8 < valid.mean() < 1.0
    assert np.nanmedian(frame.depth_m) == pytest.approx(1.5 + COLOR_FROM_DEPTH[2, 3], abs=0.02)


def test_intrinsics_replace_the_colour_camera_only(tmp_path):
    dataset = open_dataset(
        write_frames(tmp_path / "seq", size=(640, 480)), Intrinsics(525.0, 525.0, 320.0, 240.0)
    )
    assert dataset.camera == Camera(640, 480, 525.0, 525.0, 320.0, 240.0)
    assert not dataset.camera.has_distortion
    assert dataset.rig.depth == DEPTH_CAMERA and dataset.rig.poses_of == "depth"
    np.testing.assert_array_equal(dataset.rig.color_from_depth, COLOR_FROM_DEPTH)


def test_a_rig_file_in_the_folder_replaces_the_default(tmp_path):
    folder = write_frames(tmp_path / "seq")
    color = Camera(16, 12, 11.0, 12.0, 7.0, 5.0, k1=0.01)
    depth = Camera(16, 12, 13.0, 13.0, 7.5, 5.5)
    transform = pose_from_rt(rotation_from_quat_xyzw(np.array([0, 0, 0.01, 1.0])), [0.05, 0, 0])
    rig = CameraRig(color, depth, transform, "depth")
    write_rig_file(folder / "rig.json", rig)
    dataset = open_dataset(folder)
    assert dataset.rig == rig and dataset.camera == color
    # An explicit rig wins over the file; a rig file given by path too.
    assert open_dataset(folder, rig=registered_rig()).rig == registered_rig()
    other = tmp_path / "other.json"
    write_rig_file(other, registered_rig())
    assert open_dataset(folder, rig=other).rig == registered_rig()


def test_a_rig_of_another_image_size_is_an_error(tmp_path):
    folder = write_frames(tmp_path / "seq")
    with pytest.raises(
        DatasetError, match=r"colour camera is 20x12, but the colour images are 16x12"
    ):
        open_dataset(folder, rig=registered_rig(width=20))


def test_the_default_rig_scales_to_a_resized_copy(tmp_path):
    dataset = open_dataset(write_frames(tmp_path / "seq", size=(320, 240)))
    assert dataset.camera == COLOR_CAMERA.scaled(0.5)
    assert dataset.rig.depth == DEPTH_CAMERA.scaled(0.5)
    assert dataset.load_frame(0).depth_m.shape == (240, 320)


def test_ground_truth_rotations_are_projected_onto_so3(tmp_path):
    folder = write_frames(tmp_path / "seq", count=1, size=(640, 480))
    # Written with 4 decimals, like rotations that are orthonormal only to ~1e-4.
    rotation = rotation_from_quat_xyzw(np.array([0.1, 0.2, 0.3, 0.9]))
    pose = pose_from_rt(rotation, [1, 2, 3])
    np.savetxt(folder / "frame-000000.pose.txt", pose, fmt="%.4f")
    written = np.loadtxt(folder / "frame-000000.pose.txt")[:3, :3]
    assert np.abs(written.T @ written - np.eye(3)).max() > 1e-5
    truth = open_dataset(folder).ground_truth(0)
    assert np.abs(truth[:3, :3].T @ truth[:3, :3] - np.eye(3)).max() < 1e-12
    assert np.linalg.det(truth[:3, :3]) == pytest.approx(1.0, abs=1e-12)
    assert np.abs(truth[:3, :3] - rotation).max() < 1e-4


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
    # The published rotations are orthonormal to ~4e-4 only; the reader projects them.
    np.testing.assert_allclose(dataset.ground_truth(0), expected, atol=1e-3)
    np.testing.assert_allclose(
        frame.world_from_cam, dataset.ground_truth(0) @ invert_pose(COLOR_FROM_DEPTH), atol=1e-12
    )
    assert dataset.timestamp_ns(15) - dataset.timestamp_ns(0) == 500_000_000
