"""The ROS nodes against a real roscore: `ros play` of 7-Scenes query frames into
`ros localize` (inline and --backend ros with 3 worker nodes, one killed midway); the poses
on the topic, read by a test subscriber and by `rostopic echo`, equal `cloudvslam localize`.
"""

from __future__ import annotations

import csv
import io
import json
import signal
import time

import numpy as np
import pytest
from ros_helpers import ROS_CLI, Collector, wait_for_subscribers
from testing import robot_tf
from testing.bad_arguments import (
    BAD_ARGUMENTS,
    ROS2_ONLY,
    check_bad_argument,
    run_bad_arguments,
)
from testing.frame_counts import assert_every_frame_accounted
from testing.front_ends import assert_same_trajectory

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.geometry import quat_xyzw_from_rotation
from cloudvslam.pipeline import localize_dataset
from cloudvslam.types import Status

pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")

QUERIES = FrameSelection(500, 700, 4)  # 50 frames, 133 ms apart at rate 1
COLOR_TOPIC = "/camera/rgb/image_color"
NODE = "/cloudvslam_localizer"
PLAYER_CAMERA_FRAME = "openni_rgb_optical_frame"  # the player's default --camera-frame


@pytest.fixture(scope="module")
def kitchen_map(seven_scenes_db):
    """The core issue's map (7-Scenes 0:500), built once for the session."""
    return seven_scenes_db


def localized_offline(dataset, database, out, pose_mode):
    config = make_settings(LocalizationConfig, {"pose": {"mode": pose_mode}})
    run = localize_dataset(dataset, database, out, config, QUERIES)
    return {result.timestamp_ns: result for result in run.record.results}


@pytest.fixture(scope="module")
def reference(seven_scenes, kitchen_map, tmp_path_factory):
    """What `cloudvslam localize` computes for the query frames (inline backend, its default
    pose: RGB-D, the frames having depth)."""
    return localized_offline(seven_scenes, kitchen_map, tmp_path_factory.mktemp("ref"), "auto")


@pytest.fixture(scope="module")
def reference_rgb(seven_scenes, kitchen_map, tmp_path_factory):
    """... with `--pose pnp`: the pose of a frame without depth."""
    return localized_offline(seven_scenes, kitchen_map, tmp_path_factory.mktemp("rgb"), "pnp")


def localize_over_ros(
    nodes,
    test_node,
    seven_scenes,
    localize_arguments,
    rate,
    on_image=None,
    frames=QUERIES,
    play_arguments=(),
):
    """Start the localizer node, `rostopic echo` its poses, play the frames; return what came
    (statuses, the pose and image collectors, the echo, the poses with covariance)."""
    from cloudvslam.ros.ros1 import Image, PoseStamped, PoseWithCovarianceStamped, String

    statuses = Collector(test_node, f"{NODE}/status", String)
    poses = Collector(test_node, f"{NODE}/pose", PoseStamped)
    with_covariance = Collector(
        test_node, f"{NODE}/pose_with_covariance", PoseWithCovarianceStamped
    )
    images = Collector(test_node, COLOR_TOPIC, Image, on_message=on_image)
    localizer = nodes.start("localize", "localize", *localize_arguments)
    wait_for_subscribers(COLOR_TOPIC, 2, timeout_s=120, process=localizer)
    echo = nodes.start("echo", "echo", "-p", f"{NODE}/pose", command=["rostopic"])
    wait_for_subscribers(f"{NODE}/pose", 2, process=echo)
    expected = len(frames.indices(3000))
    player = nodes.start(
        "play",
        "play",
        str(seven_scenes),
        "--frames",
        str(frames),
        "--rate",
        str(rate),
        "--wait-subscribers",
        "2",
        *play_arguments,
    )
    assert player.wait(timeout=300) == 0, nodes.log(player)
    arrived = statuses.wait_for(lambda messages: len(messages) >= expected, timeout_s=60)
    assert arrived, f"{len(statuses.messages)} statuses of {expected}:\n{nodes.log(localizer)}"
    time.sleep(0.5)  # the last pose may trail its status
    assert localizer.poll() is None, nodes.log(localizer)
    nodes.stop(echo, signal.SIGINT)
    nodes.stop(localizer)
    for collector in (statuses, poses, images, with_covariance):
        collector.close()
    return (
        [json.loads(message.data) for message in statuses.messages],
        poses,
        images,
        nodes.log(echo),
        with_covariance.messages,
    )


def assert_matches_reference(statuses, poses, echo_text, reference):
    """Same frames, same outcome, same pose (to 1e-6) as `cloudvslam localize`."""
    assert len(statuses) == len(reference)
    assert [status["status"] for status in statuses].count("dropped") == 0
    assert statuses[-1]["dropped_total"] == 0 and statuses[-1]["malformed_total"] == 0
    assert statuses[-1]["lost_total"] == 0
    assert {status["depth"] for status in statuses} == {"paired"}
    assert {status["pose"] for status in statuses if status["status"] == "ok"} == {"rgbd"}
    for status in statuses:
        want = reference[status["stamp_ns"]]
        assert (status["status"], status["stage"], status["best_landmark"], status["inliers"]) == (
            want.status.value,
            want.stage.value,
            want.best_landmark_id,
            want.inliers,
        ), status
    localized = {stamp: result for stamp, result in reference.items() if result.localized}
    assert len(localized) > 0.8 * len(reference)
    received = {}
    for message in poses.messages:
        stamp = message.header.stamp.to_nsec()
        position, orientation = message.pose.position, message.pose.orientation
        received[stamp] = (
            np.array([position.x, position.y, position.z]),
            np.array([orientation.x, orientation.y, orientation.z, orientation.w]),
        )
        assert message.header.frame_id == "map"
    assert sorted(received) == sorted(localized)
    for stamp, (position, quat) in received.items():
        want = localized[stamp].world_from_cam
        np.testing.assert_allclose(position, want[:3, 3], atol=1e-6)
        np.testing.assert_allclose(quat, quat_xyzw_from_rotation(want[:3, :3]), atol=1e-6)

    rows = list(csv.DictReader(io.StringIO(echo_text)))
    echoed = {int(row["field.header.stamp"]): row for row in rows}
    assert sorted(echoed) == sorted(localized)
    for stamp, row in echoed.items():
        want = localized[stamp].world_from_cam[:3, 3]
        got = [float(row[f"field.pose.position.{axis}"]) for axis in "xyz"]
        np.testing.assert_allclose(got, want, atol=1e-6)


def latencies_ms(poses, images) -> np.ndarray:
    """Image arrival at the test subscriber (about the publish time) -> pose arrival."""
    image_arrival = {
        message.header.stamp.to_nsec(): arrival
        for message, arrival in zip(images.messages, images.arrivals, strict=True)
    }
    return np.array(
        [
            (arrival - image_arrival[message.header.stamp.to_nsec()]) * 1e3
            for message, arrival in zip(poses.messages, poses.arrivals, strict=True)
        ]
    )


def test_play_into_localize_gives_the_poses_of_cloudvslam_localize(
    nodes, test_node, seven_scenes, kitchen_map, reference, tmp_path
):
    out = tmp_path / "run"
    statuses, poses, images, echo_text, with_covariance = localize_over_ros(
        nodes, test_node, seven_scenes, ["--db", str(kitchen_map), "--out", str(out)], rate=0.5
    )
    assert_matches_reference(statuses, poses, echo_text, reference)
    # Its results folder, as `evaluate` reads it (the node writes colour-camera poses).
    assert_same_trajectory(out, reference.values(), seven_scenes)
    # ~pose_with_covariance (latched, as amcl_pose): every localized frame's, as offline.
    localized = {stamp: result for stamp, result in reference.items() if result.localized}
    assert sorted(message.header.stamp.to_nsec() for message in with_covariance) == sorted(
        localized
    )
    for message in with_covariance:
        want = localized[message.header.stamp.to_nsec()]
        assert message.header.frame_id == "map"
        np.testing.assert_allclose(
            np.reshape(message.pose.covariance, (6, 6)), want.world_covariance, rtol=1e-9
        )
    latency = latencies_ms(poses, images)
    print(
        f"inline: publish -> pose received p50 {np.median(latency):.1f} ms, "
        f"p95 {np.percentile(latency, 95):.1f} ms, max {latency.max():.1f} ms"
    )
    assert np.median(latency) < 1000


def test_malformed_images_are_reported_and_skipped(
    nodes, test_node, seven_scenes, kitchen_map, reference_rgb
):
    from cloudvslam.ros.messages import image_message
    from cloudvslam.ros.ros1 import Image, String

    statuses = Collector(test_node, f"{NODE}/status", String)
    localizer = nodes.start("localize", "localize", "--db", str(kitchen_map))
    wait_for_subscribers(COLOR_TOPIC, 1, timeout_s=120, process=localizer)
    publisher = test_node.Publisher(COLOR_TOPIC, Image, queue_size=10)
    give_up = time.monotonic() + 30
    while publisher.get_num_connections() < 1 and time.monotonic() < give_up:
        time.sleep(0.05)

    frame = open_dataset(seven_scenes).load_frame(500, with_depth=False)
    good = image_message(
        np.ascontiguousarray(frame.color_bgr[:, :, ::-1]), "rgb8", frame.timestamp_ns, "camera", 8
    )
    truncated = image_message(frame.color_bgr, "bgr8", 1, "camera")
    truncated.data = truncated.data[:-100]
    unknown = image_message(frame.color_bgr, "bgr8", 2, "camera")
    unknown.encoding = "yuv422"
    for message in (truncated, unknown, good):
        publisher.publish(message)
        time.sleep(0.5)
    arrived = statuses.wait_for(lambda messages: len(messages) >= 3, timeout_s=30)
    assert arrived, nodes.log(localizer)
    assert localizer.poll() is None, nodes.log(localizer)
    reported = [json.loads(message.data) for message in statuses.messages]
    assert [status["status"] for status in reported] == ["error", "error", "ok"]
    assert "data bytes" in reported[0]["message"] and "yuv422" in reported[1]["message"]
    assert reported[2]["malformed_total"] == 2
    # The first query frame, searched without a prior; published without depth, it gets the
    # RGB pose, and its status says why.
    want = reference_rgb[frame.timestamp_ns]
    assert want.status is Status.OK
    assert (reported[2]["best_landmark"], reported[2]["inliers"]) == (
        want.best_landmark_id,
        want.inliers,
    )
    assert (reported[2]["depth"], reported[2]["pose"]) == ("missing", "pnp")
    assert "no depth on /camera/depth/image within 15 ms" in reported[2]["message"]
    assert "skipping a malformed image" in nodes.log(localizer)
    publisher.unregister()
    statuses.close()


def start_workers(nodes, kitchen_map, count=3):
    return [
        nodes.start(f"worker{index}", "worker", "--id", str(index), "--db", str(kitchen_map))
        for index in range(count)
    ]


@pytest.mark.slow
def test_ros_backend_with_three_worker_nodes_gives_the_same_results(
    nodes, test_node, seven_scenes, kitchen_map, reference
):
    workers = start_workers(nodes, kitchen_map)
    statuses, poses, images, echo_text, _ = localize_over_ros(
        nodes,
        test_node,
        seven_scenes,
        ["--db", str(kitchen_map), "--backend", "ros", "--workers", "3", "--deadline-ms", "20000"],
        rate=0.5,
    )
    assert_matches_reference(statuses, poses, echo_text, reference)
    used = {entry.split(":")[1].split("@")[0] for s in statuses for entry in s["workers"].split()}
    assert used == {"ros-0", "ros-1", "ros-2"}
    assert not any(status["partial"] for status in statuses)
    assert all(worker.poll() is None for worker in workers)
    latency = latencies_ms(poses, images)
    print(
        f"ros, 3 workers: publish -> pose received p50 {np.median(latency):.1f} ms, "
        f"p95 {np.percentile(latency, 95):.1f} ms"
    )


@pytest.mark.slow
def test_a_worker_that_hangs_then_dies_costs_no_frame(
    nodes, test_node, seven_scenes, kitchen_map, reference
):
    workers = start_workers(nodes, kitchen_map)
    events = {}

    def fail_midway(images_seen: int, image) -> None:
        # Frames come every 0.53 s and a silent worker is dead after 0.8 s: the round after
        # worker 0 hangs still gives it a part (the first part goes to the lowest id), which
        # is re-sent when its heartbeats stop. The stall is shorter than two frame periods,
        # so no frame is dropped. A killed worker's connections close at once: the master
        # stops using it without waiting for the heartbeats.
        if images_seen == 12:
            workers[0].send_signal(signal.SIGSTOP)
            events["hung"] = images_seen
        elif images_seen == 30:
            workers[0].send_signal(signal.SIGKILL)
            events["killed"] = images_seen

    statuses, poses, _, echo_text, _ = localize_over_ros(
        nodes,
        test_node,
        seven_scenes,
        [
            "--db",
            str(kitchen_map),
            "--backend",
            "ros",
            "--workers",
            "3",
            "--deadline-ms",
            "20000",
            "--heartbeat-timeout",
            "0.8",
        ],
        rate=0.25,
        on_image=fail_midway,
    )
    assert workers[0].wait(5) == -signal.SIGKILL
    # Every frame got its answer, the same as without the failure.
    assert_matches_reference(statuses, poses, echo_text, reference)
    assert sum(status["retries"] for status in statuses) >= 1
    after = statuses[events["hung"] + 3 :]
    assert after and not any("ros-0@" in status["workers"] for status in after)
    assert all("ros-1@" in status["workers"] for status in after)
    assert all(worker.poll() is None for worker in workers[1:])


ROS1_CASES = sorted(set(BAD_ARGUMENTS) - ROS2_ONLY)


@pytest.fixture(scope="module")
def bad_argument_runs(roscore, small_room_db, tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_arguments")
    return run_bad_arguments(ROS_CLI, roscore.env, ROS1_CASES, small_room_db, folder)


@pytest.mark.parametrize("case", ROS1_CASES)
def test_a_bad_argument_is_one_error_line_and_exit_1(bad_argument_runs, case):
    check_bad_argument(case, bad_argument_runs[case])


def test_every_frame_played_at_camera_rate_is_accounted_for(
    nodes, test_node, seven_scenes, kitchen_map
):
    """150 frames at their recorded 30 Hz: whatever the node could not keep up with is dropped
    while busy or lost in rospy's queue of 1 (a gap in the player's count), never
    unaccounted."""
    from cloudvslam.ros.ros1 import String

    statuses = Collector(test_node, f"{NODE}/status", String)
    localizer = nodes.start("localize", "localize", "--db", str(kitchen_map))
    wait_for_subscribers(COLOR_TOPIC, 1, timeout_s=120, process=localizer)
    player = nodes.start(
        "play", "play", str(seven_scenes), "--frames", "500:650", "--wait-subscribers", "1"
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    assert "published 150 frames" in nodes.log(player)
    time.sleep(2.0)  # the last frame's status
    nodes.stop(localizer)
    statuses.close()
    reported = [json.loads(message.data) for message in statuses.messages]
    counts = assert_every_frame_accounted(nodes.log(localizer), reported, played=150)
    assert counts.malformed == 0


def test_map_to_odom_on_tf_composes_to_the_published_pose(
    nodes, test_node, seven_scenes, kitchen_map
):
    """REP 105: with the robot's odometry on TF (published here at every image's stamp, made
    from the ground truth with a known drift) and the camera's mounting on /tf_static, the
    localizer publishes map -> odom, post-dated by the transform tolerance; a listener
    composing map -> odom -> base_link -> camera gets the published pose, and map -> odom is the
    drift the test put in."""
    from cloudvslam.ros.common.messages import fill_transform, pose_of, transform_of
    from cloudvslam.ros.ros1 import TFMessage, TransformStamped

    frames = FrameSelection(500, 600, 4)
    dataset = open_dataset(seven_scenes)
    truth = {
        dataset.timestamp_ns(index): dataset.rig.color_pose(dataset.ground_truth(index))
        for index in frames.indices(len(dataset))
    }
    odometry = {stamp: robot_tf.odometry_at(pose) for stamp, pose in truth.items()}
    tf = test_node.Publisher("/tf", TFMessage, queue_size=100)
    mount = test_node.Publisher("/tf_static", TFMessage, queue_size=1, latch=True)

    def transform(parent: str, child: str, stamp_ns: int, parent_from_child) -> TFMessage:
        message = TransformStamped()
        message.header.frame_id, message.child_frame_id = parent, child
        message.header.stamp = test_node.Time(0, stamp_ns)
        fill_transform(message.transform, parent_from_child)
        return TFMessage(transforms=[message])

    mount.publish(transform(robot_tf.BASE_FRAME, PLAYER_CAMERA_FRAME, 0, robot_tf.BASE_FROM_CAMERA))
    heard = Collector(test_node, "/tf", TFMessage)

    stamps = sorted(odometry)

    def odometry_of(count: int, image) -> None:
        # The odometry at this image's stamp and the next one's: a robot's odometry runs ahead
        # of its camera's images (only the first image's may come after it).
        at = stamps.index(image.header.stamp.to_nsec())
        for ahead in stamps[at : at + 2]:
            tf.publish(transform(robot_tf.ODOM_FRAME, robot_tf.BASE_FRAME, ahead, odometry[ahead]))

    statuses, poses, _, _, _ = localize_over_ros(
        nodes,
        test_node,
        seven_scenes,
        ["--db", str(kitchen_map), "--tf", "odom", "--transform-tolerance", "0.25"],
        rate=0.5,
        on_image=odometry_of,
        frames=frames,
    )
    heard.close()
    corrections = {
        entry.header.stamp.to_nsec(): transform_of(entry.transform)
        for message in heard.messages
        for entry in message.transforms
        if (entry.header.frame_id, entry.child_frame_id) == ("map", "odom")
    }
    published = {
        message.header.stamp.to_nsec(): pose_of(message.pose) for message in poses.messages
    }
    assert {status["tf"] for status in statuses if status["status"] == "ok"} == {"published"}
    errors = robot_tf.assert_map_to_odom_composes(corrections, published, odometry, 250_000_000)
    assert len(published) >= 0.8 * len(truth)
    print(f"map -> odom against the true drift: median {np.median(errors) * 100:.1f} cm")
    assert np.median(errors) < 0.10


def test_unregistered_depth_is_registered_in_the_node_as_offline(
    nodes, test_node, seven_scenes, kitchen_map, reference
):
    """The depth camera's own images, its CameraInfo and the extrinsic on /tf_static (as
    `ros2`'s test, over rospy): the node registers depth as `cloudvslam localize` does, and
    gives its poses to 1e-6."""
    statuses, poses, _, echo_text, _ = localize_over_ros(
        nodes,
        test_node,
        seven_scenes,
        ["--db", str(kitchen_map), "--depth-camera-info-topic", "/camera/depth/camera_info"],
        rate=0.5,
        play_arguments=["--depth-unregistered"],
    )
    assert_matches_reference(statuses, poses, echo_text, reference)
