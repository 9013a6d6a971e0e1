"""ROS 2 bags (rosbag2 folders, sqlite3 and mcap) as a dataset: bags written here with the
rosbags writer (no ROS needed); they build a database and localize like the TUM folder of
their frames, through the library and the CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, detect_format, open_dataset
from cloudvslam.datasets.rosbag2 import Rosbag2Dataset
from cloudvslam.datasets.tum import write_tum_sequence
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import invert_pose, quat_xyzw_from_rotation
from cloudvslam.images import fill_image_message
from cloudvslam.pipeline import localize_dataset
from cloudvslam.synth import SynthSettings, generate_frames

START_NS = 1_305_031_102_175_304_000
SETTINGS = SynthSettings(
    width=320,
    height=240,
    fx=262.5,
    fy=262.5,
    cx=159.5,
    cy=119.5,
    lap_seconds=4,
    laps=2,
    start_timestamp_ns=START_NS,
)
LAP = int(SETTINGS.fps * SETTINGS.lap_seconds)
KINECT_FROM_OPTICAL = np.array(
    [[0, 0, 1, 0.02], [-1, 0, 0, -0.045], [0, -1, 0, 0.01], [0, 0, 0, 1]], dtype=np.float64
)
# A depth camera 2.5 cm beside the colour one (an unregistered RGB-D sensor).
COLOR_FROM_DEPTH = np.array(
    [[1, 0, 0, -0.025], [0, 1, 0, 0.0], [0, 0, 1, 0.0], [0, 0, 0, 1]], dtype=np.float64
)


@pytest.fixture(scope="module")
def frames():
    return list(generate_frames(SETTINGS))


def _store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_KILTED)


def _header(types, stamp_ns, frame_id="openni_rgb_optical_frame"):
    return types["std_msgs/msg/Header"](
        stamp=types["builtin_interfaces/msg/Time"](
            sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000
        ),
        frame_id=frame_id,
    )


def _image(types, stamp_ns, array, encoding, frame_id="openni_rgb_optical_frame"):
    message = types["sensor_msgs/msg/Image"](
        header=_header(types, stamp_ns, frame_id),
        height=0,
        width=0,
        encoding="",
        is_bigendian=0,
        step=0,
        data=np.zeros(0, np.uint8),
    )
    fill_image_message(message, array, encoding, row_padding=2)
    message.data = np.frombuffer(message.data, dtype=np.uint8)
    return message


def _camera_info(types, stamp_ns, camera, frame_id):
    return types["sensor_msgs/msg/CameraInfo"](
        header=_header(types, stamp_ns, frame_id),
        height=camera.height,
        width=camera.width,
        distortion_model="plumb_bob",
        d=np.zeros(5),
        k=np.array([camera.fx, 0, camera.cx, 0, camera.fy, camera.cy, 0, 0, 1.0]),
        r=np.eye(3).reshape(9),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=types["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _transform(types, stamp_ns, parent, child, pose):
    x, y, z = pose[:3, 3]
    qx, qy, qz, qw = quat_xyzw_from_rotation(pose[:3, :3])
    return types["geometry_msgs/msg/TransformStamped"](
        header=_header(types, stamp_ns, parent),
        child_frame_id=child,
        transform=types["geometry_msgs/msg/Transform"](
            translation=types["geometry_msgs/msg/Vector3"](x=x, y=y, z=z),
            rotation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
        ),
    )


def write_bag2(path: Path, frames, storage: str = "sqlite3", truth: str = "tf", rig=False):
    """A TUM-style ROS 2 bag: rgb8 colour, 32FC1 depth 5 ms later, camera info, ground truth
    as /tf (world -> kinect -> optical frame) or a PoseStamped topic; with ``rig``, a depth
    camera info in its own frame and a static TF between the cameras."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    store = _store()
    types = store.types
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as writer:

        def topic(name, msgtype):
            return writer.add_connection(name, msgtype, typestore=store)

        color = topic("/camera/rgb/image_color", "sensor_msgs/msg/Image")
        depth = topic("/camera/depth/image", "sensor_msgs/msg/Image")
        info = topic("/camera/rgb/camera_info", "sensor_msgs/msg/CameraInfo")
        depth_info = topic("/camera/depth/camera_info", "sensor_msgs/msg/CameraInfo")
        tf = topic("/tf", "tf2_msgs/msg/TFMessage")
        tf_static = topic("/tf_static", "tf2_msgs/msg/TFMessage")
        pose_topic = topic("/ground_truth/pose", "geometry_msgs/msg/PoseStamped")

        def put(connection, stamp_ns, message, msgtype):
            writer.write(connection, stamp_ns + 3_000_000, store.serialize_cdr(message, msgtype))

        depth_frame = "openni_depth_optical_frame" if rig else "openni_rgb_optical_frame"
        if rig:
            edge = _transform(
                types, START_NS, "openni_rgb_optical_frame", depth_frame, COLOR_FROM_DEPTH
            )
            put(tf_static, START_NS, types["tf2_msgs/msg/TFMessage"](transforms=[edge]), tf.msgtype)
        for frame in frames:
            stamp, camera = frame.timestamp_ns, frame.camera
            put(
                info,
                stamp,
                _camera_info(types, stamp, camera, "openni_rgb_optical_frame"),
                info.msgtype,
            )
            if rig:
                put(
                    depth_info, stamp, _camera_info(types, stamp, camera, depth_frame), info.msgtype
                )
            rgb = np.ascontiguousarray(frame.color_bgr[:, :, ::-1])
            put(color, stamp, _image(types, stamp, rgb, "rgb8"), color.msgtype)
            depth_m = np.nan_to_num(frame.depth_m, nan=0.0).astype(np.float32)
            depth_stamp = stamp + 5_000_000
            put(
                depth,
                depth_stamp,
                _image(types, depth_stamp, depth_m, "32FC1", depth_frame),
                depth.msgtype,
            )
            if truth == "tf":
                world_from_kinect = frame.world_from_cam @ invert_pose(KINECT_FROM_OPTICAL)
                transforms = [
                    _transform(types, stamp + 2_000_000, "world", "kinect", world_from_kinect),
                    _transform(
                        types,
                        stamp + 2_000_000,
                        "kinect",
                        "openni_rgb_optical_frame",
                        KINECT_FROM_OPTICAL,
                    ),
                ]
                put(tf, stamp, types["tf2_msgs/msg/TFMessage"](transforms=transforms), tf.msgtype)
            else:
                pose = frame.world_from_cam
                qx, qy, qz, qw = quat_xyzw_from_rotation(pose[:3, :3])
                message = types["geometry_msgs/msg/PoseStamped"](
                    header=_header(types, stamp, "world"),
                    pose=types["geometry_msgs/msg/Pose"](
                        position=types["geometry_msgs/msg/Point"](
                            x=pose[0, 3], y=pose[1, 3], z=pose[2, 3]
                        ),
                        orientation=types["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw),
                    ),
                )
                put(pose_topic, stamp, message, pose_topic.msgtype)
    return path


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_a_ros2_bag_builds_a_database_and_localizes_like_its_tum_folder(tmp_path, frames, storage):
    bag = write_bag2(tmp_path / f"room_{storage}", frames, storage)
    assert detect_format(bag) == "rosbag2"
    dataset = open_dataset(bag)
    assert isinstance(dataset, Rosbag2Dataset) and len(dataset) == len(frames)
    assert dataset.camera == frames[0].camera and dataset.rig.depth is None
    for index in (0, 57):
        frame = dataset.load_frame(index)
        np.testing.assert_array_equal(frame.color_bgr, frames[index].color_bgr)
        np.testing.assert_array_equal(frame.depth_m, frames[index].depth_m)
        np.testing.assert_allclose(frame.world_from_cam, frames[index].world_from_cam, atol=1e-9)
    dataset.close()

    first_lap = FrameSelection(0, LAP)
    summary = build_database(open_dataset(bag), tmp_path / "bag.db", selection=first_lap)
    write_tum_sequence(tmp_path / "tum", frames)
    reference = build_database(
        open_dataset(tmp_path / "tum"), tmp_path / "tum.db", selection=first_lap
    )
    assert summary.landmarks == reference.landmarks > 0
    with (
        LandmarkDatabase(tmp_path / "bag.db") as built,
        LandmarkDatabase(tmp_path / "tum.db") as tum,
    ):
        np.testing.assert_allclose(built.poses()[1], tum.poses()[1], atol=1e-6)

    queries = FrameSelection(LAP, LAP + 40, 4)
    config = LocalizationConfig()
    run = localize_dataset(bag, tmp_path / "bag.db", tmp_path / "run", config, queries)
    want = localize_dataset(
        tmp_path / "tum", tmp_path / "tum.db", tmp_path / "want", config, queries
    )
    got = [(r.status, r.best_landmark_id, r.inliers) for r in run.record.results]
    assert got == [(r.status, r.best_landmark_id, r.inliers) for r in want.record.results]
    assert sum(r.localized for r in run.record.results) >= 8


def test_the_cli_builds_and_localizes_from_a_ros2_bag(tmp_path, frames):
    bag = write_bag2(tmp_path / "room", frames, "mcap", truth="pose")
    cli = [sys.executable, "-m", "cloudvslam.cli"]
    database = tmp_path / "map.db"
    built = subprocess.run(
        [*cli, "build-db", str(bag), "--frames", f"0:{LAP}", "-o", str(database)],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stderr
    ran = subprocess.run(
        [
            *cli,
            "localize",
            str(bag),
            "--db",
            str(database),
            "--frames",
            f"{LAP}:{LAP + 20}:4",
            "-o",
            str(tmp_path / "run"),
            "--force",
        ],
        capture_output=True,
        text=True,
    )
    assert ran.returncode == 0, ran.stderr
    assert (tmp_path / "run" / "trajectory.txt").read_text().count("\n") >= 3


def test_the_pose_source_and_topics_are_options(tmp_path, frames):
    bag = write_bag2(tmp_path / "both", frames[:12], truth="pose")
    from_topic = Rosbag2Dataset(bag, pose_source="topic")
    np.testing.assert_allclose(from_topic.ground_truth(5), frames[5].world_from_cam, atol=1e-9)
    with pytest.raises(DatasetError, match="no /tf chain from world"):
        Rosbag2Dataset(bag, pose_source="tf")
    with pytest.raises(DatasetError, match="no colour topic /camera/image_raw"):
        Rosbag2Dataset(bag, color_topic="/camera/image_raw")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 99}\n")
    with pytest.raises(DatasetError, match="not a readable ROS 2 bag"):
        open_dataset(broken)


def test_a_bag_with_a_depth_camera_fills_the_rig_and_registers_depth(tmp_path, frames):
    bag = write_bag2(tmp_path / "rig", frames[:6], rig=True)
    dataset = Rosbag2Dataset(bag)
    rig = dataset.rig
    assert rig.depth == frames[0].camera
    np.testing.assert_allclose(rig.color_from_depth, COLOR_FROM_DEPTH, atol=1e-12)
    frame = dataset.load_frame(2)
    assert frame.depth_m.shape == (SETTINGS.height, SETTINGS.width)
    # Registered: moved by the extrinsic, so not the raw depth image any more.
    assert not np.array_equal(np.nan_to_num(frame.depth_m), np.nan_to_num(frames[2].depth_m))
    registered = Rosbag2Dataset(write_bag2(tmp_path / "registered", frames[:3]))
    assert registered.rig.depth is None and registered.rig.color_from_depth is None
