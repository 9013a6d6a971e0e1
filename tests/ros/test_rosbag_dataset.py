"""ROS 1 bags as a dataset: bags written here with the rosbags writer (no ROS needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cloudvslam.building import build_database
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, Intrinsics, detect_format, open_dataset
from cloudvslam.datasets.rosbag import RosbagDataset, make_typestore
from cloudvslam.datasets.tum import write_tum_sequence
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import invert_pose, quat_xyzw_from_rotation
from cloudvslam.images import fill_compressed_message, fill_image_message
from cloudvslam.synth import SynthSettings, generate_frames

START_NS = 1_305_031_102_175_304_000  # a TUM-like epoch stamp
SETTINGS = SynthSettings(width=160, height=120, lap_seconds=4, laps=1, start_timestamp_ns=START_NS)
# The Kinect body's pose is what motion capture tracks; the optical frame sits a fixed offset
# from it, as in the TUM bags' /tf tree.
KINECT_FROM_OPTICAL = np.array(
    [[0, 0, 1, 0.02], [-1, 0, 0, -0.045], [0, -1, 0, 0.01], [0, 0, 0, 1]], dtype=np.float64
)


@pytest.fixture(scope="module")
def frames():
    return list(generate_frames(SETTINGS))


def _header(store, stamp_ns, frame_id="openni_rgb_optical_frame", seq=0):
    types = store.types
    return types["std_msgs/msg/Header"](
        seq=seq,
        stamp=types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        ),
        frame_id=frame_id,
    )


def _image(store, stamp_ns, array, encoding, padding=0):
    message = store.types["sensor_msgs/msg/Image"](
        header=_header(store, stamp_ns),
        height=0,
        width=0,
        encoding="",
        is_bigendian=0,
        step=0,
        data=np.zeros(0, np.uint8),
    )
    fill_image_message(message, array, encoding, row_padding=padding)
    message.data = np.frombuffer(message.data, dtype=np.uint8)
    return message


def _transform(store, stamp_ns, parent, child, pose):
    types = store.types
    x, y, z = pose[:3, 3]
    qx, qy, qz, qw = quat_xyzw_from_rotation(pose[:3, :3])
    return types["geometry_msgs/msg/TransformStamped"](
        header=_header(store, stamp_ns, frame_id=parent),
        child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def write_bag(path: Path, frames, *, truth="tf", compressed=False, camera_info=True) -> Path:
    """A TUM-style bag: rgb8 colour (rows padded), 32FC1 depth 5 ms later, camera info and
    ground truth as /tf (world -> kinect -> optical frame) or as a PoseStamped topic."""
    from rosbags.rosbag1 import Writer

    store = make_typestore()
    types = store.types
    with Writer(path) as writer:
        color_type = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
        color = writer.add_connection("/camera/rgb/image_color", color_type, typestore=store)
        depth = writer.add_connection(
            "/camera/depth/image", "sensor_msgs/msg/Image", typestore=store
        )
        info = writer.add_connection(
            "/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo", typestore=store
        )
        if truth == "tf":
            tf = writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store)
        else:
            pose_topic = writer.add_connection(
                "/ground_truth/pose", "geometry_msgs/msg/PoseStamped", typestore=store
            )

        def put(connection, stamp_ns, message, msgtype):
            # Bag record times lag the header stamps a little, as when recording live.
            writer.write(connection, stamp_ns + 3_000_000, store.serialize_ros1(message, msgtype))

        for frame in frames:
            stamp = frame.timestamp_ns
            camera = frame.camera
            if camera_info:
                message = types["sensor_msgs/msg/CameraInfo"](
                    header=_header(store, stamp),
                    height=camera.height,
                    width=camera.width,
                    distortion_model="plumb_bob",
                    D=np.zeros(5),
                    K=np.array([camera.fx, 0, camera.cx, 0, camera.fy, camera.cy, 0, 0, 1.0]),
                    R=np.eye(3).reshape(9),
                    P=np.zeros(12),
                    binning_x=0,
                    binning_y=0,
                    roi=types["sensor_msgs/msg/RegionOfInterest"](
                        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
                    ),
                )
                put(info, stamp, message, "sensor_msgs/msg/CameraInfo")
            if compressed:
                message = types["sensor_msgs/msg/CompressedImage"](
                    header=_header(store, stamp), format="", data=np.zeros(0, np.uint8)
                )
                fill_compressed_message(message, frame.color_bgr, "png")
                message.data = np.frombuffer(message.data, dtype=np.uint8)
                put(color, stamp, message, color_type)
            else:
                rgb = np.ascontiguousarray(frame.color_bgr[:, :, ::-1])
                put(color, stamp, _image(store, stamp, rgb, "rgb8", padding=4), color_type)
            depth_m = np.nan_to_num(frame.depth_m, nan=0.0).astype(np.float32)
            put(
                depth,
                stamp + 5_000_000,
                _image(store, stamp + 5_000_000, depth_m, "32FC1"),
                "sensor_msgs/msg/Image",
            )
            world_from_kinect = frame.world_from_cam @ invert_pose(KINECT_FROM_OPTICAL)
            if truth == "tf":
                transforms = [
                    _transform(store, stamp + 2_000_000, "/world", "/kinect", world_from_kinect),
                    _transform(
                        store,
                        stamp + 2_000_000,
                        "/kinect",
                        "/openni_rgb_optical_frame",
                        KINECT_FROM_OPTICAL,
                    ),
                ]
                put(
                    tf,
                    stamp,
                    types["tf2_msgs/msg/TFMessage"](transforms=transforms),
                    "tf2_msgs/msg/TFMessage",
                )
            else:
                pose = frame.world_from_cam
                qx, qy, qz, qw = quat_xyzw_from_rotation(pose[:3, :3])
                message = types["geometry_msgs/msg/PoseStamped"](
                    header=_header(store, stamp, frame_id="world"),
                    pose=types["geometry_msgs/msg/Pose"](
                        position=types["geometry_msgs/msg/Point"](
                            x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]
                        ),
                        orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                    ),
                )
                put(pose_topic, stamp, message, "geometry_msgs/msg/PoseStamped")
    return path


def test_a_bag_is_detected_and_reads_back_every_frame(tmp_path, frames):
    bag = write_bag(tmp_path / "room.bag", frames)
    assert detect_format(bag) == "rosbag"
    dataset = open_dataset(bag)
    assert isinstance(dataset, RosbagDataset)
    assert len(dataset) == len(frames) and dataset.has_depth
    assert dataset.camera == frames[0].camera
    for index in (0, 57, len(frames) - 1):
        frame = dataset.load_frame(index)
        source = frames[index]
        assert frame.timestamp_ns == source.timestamp_ns == dataset.timestamp_ns(index)
        np.testing.assert_array_equal(frame.color_bgr, source.color_bgr)
        np.testing.assert_array_equal(frame.depth_m, source.depth_m)  # NaN where invalid
        np.testing.assert_allclose(frame.world_from_cam, source.world_from_cam, atol=1e-9)
    assert dataset.load_frame(3, with_depth=False).depth_m is None
    dataset.close()


def test_ground_truth_from_a_pose_topic_and_compressed_colour(tmp_path, frames):
    bag = write_bag(tmp_path / "posed.bag", frames[:10], truth="pose", compressed=True)
    dataset = RosbagDataset(bag)
    for index in range(10):
        np.testing.assert_allclose(
            dataset.ground_truth(index), frames[index].world_from_cam, atol=1e-9
        )
    np.testing.assert_array_equal(dataset.load_frame(4).color_bgr, frames[4].color_bgr)


def test_a_bag_builds_the_same_database_as_the_tum_folder_of_its_frames(tmp_path, frames):
    bag = write_bag(tmp_path / "room.bag", frames)
    summary = build_database(open_dataset(bag), tmp_path / "bag.db")
    write_tum_sequence(tmp_path / "tum", frames)
    reference = build_database(open_dataset(tmp_path / "tum"), tmp_path / "tum.db")
    assert summary.landmarks == reference.landmarks == summary.keyframes == 8
    assert not summary.skipped
    with (
        LandmarkDatabase(tmp_path / "bag.db") as built,
        LandmarkDatabase(tmp_path / "tum.db") as tum,
    ):
        bag_ids, bag_poses = built.poses()
        tum_ids, tum_poses = tum.poses()
        np.testing.assert_array_equal(bag_ids, tum_ids)
        np.testing.assert_allclose(bag_poses, tum_poses, atol=1e-6)
        landmark = next(iter(built.iter_landmarks()))
        assert landmark.points_world is not None and np.isfinite(landmark.points_world).any()


def test_a_selection_of_the_bag_builds_a_database(tmp_path, frames):
    bag = write_bag(tmp_path / "room.bag", frames[:60])
    summary = build_database(
        open_dataset(bag), tmp_path / "map.db", selection=FrameSelection(0, 30)
    )
    assert summary.frames_considered == 30 and summary.landmarks == 2


def test_missing_topics_and_camera_are_reported(tmp_path, frames):
    bag = write_bag(tmp_path / "no_info.bag", frames[:3], camera_info=False)
    with pytest.raises(DatasetError, match="unknown camera"):
        RosbagDataset(bag)
    with_intrinsics = RosbagDataset(bag, Intrinsics(100.0, 100.0, 80.0, 60.0))
    assert len(with_intrinsics) == 3 and with_intrinsics.camera.fx == 100.0
    with pytest.raises(DatasetError, match="no colour topic /camera/image_raw"):
        RosbagDataset(bag, color_topic="/camera/image_raw")
    broken = tmp_path / "broken.bag"
    broken.write_bytes(b"#ROSBAG V2.0\nnot really")
    with pytest.raises(DatasetError, match="not a readable ROS 1 bag"):
        open_dataset(broken)


def test_bag_topics_and_pose_source_are_flags_of_build_db(tmp_path, frames):
    from typer.testing import CliRunner

    from cloudvslam.cli import app

    bag = write_bag(tmp_path / "posed.bag", frames[:30], truth="pose")
    runner = CliRunner()

    def build(*flags: str):
        out = tmp_path / f"map{len(list(tmp_path.glob('map*.db')))}.db"
        return out, runner.invoke(app, ["build-db", str(bag), "--out", str(out), *flags])

    # The pose topic named by flag, and required: a topic the bag lacks is an error.
    _, result = build("--bag-poses", "topic", "--pose-topic", "/elsewhere")
    assert isinstance(result.exception, DatasetError) and "no pose topic /elsewhere" in str(
        result.exception
    )
    out, result = build("--bag-poses", "topic", "--pose-topic", "/ground_truth/pose")
    assert result.exit_code == 0, result.output
    assert "poses: gt" in result.output
    with LandmarkDatabase(out) as database:
        _ids, poses = database.poses()
    np.testing.assert_allclose(poses[0], frames[0].world_from_cam, atol=1e-6)
    # The TF chain asked of a bag that has only the pose topic.
    _, result = build("--bag-poses", "tf")
    assert isinstance(result.exception, DatasetError) and "no /tf chain from world to" in str(
        result.exception
    )
    _, result = build("--color-topic", "/camera/image_raw")
    assert isinstance(
        result.exception, DatasetError
    ) and "no colour topic /camera/image_raw" in str(result.exception)
    # Bag options on a folder dataset are an error, not ignored.
    write_tum_sequence(tmp_path / "tum", frames[:5])
    result = runner.invoke(
        app,
        ["build-db", str(tmp_path / "tum"), "--out", str(tmp_path / "t.db"), "--tf-child", "x"],
    )
    assert isinstance(result.exception, DatasetError)
    assert "bag options (tf_child) apply to bags" in str(result.exception)
