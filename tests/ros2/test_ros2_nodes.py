"""The ROS 2 nodes in separate processes (rclpy from the wheels): `ros2 play` of 7-Scenes query
frames, colour and depth, into `ros2 localize` (inline, and --backend ros2 with 3 worker nodes,
one killed midway); the poses an independent rclpy subscriber receives equal `cloudvslam
localize`'s with its default (RGB-D) pose; a frame without depth gets the RGB pose; every
frame played at camera rate is accounted for.
"""

from __future__ import annotations

import importlib.util
import json
import signal
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from ros2_helpers import read_records
from testing import robot_tf
from testing.frame_counts import assert_every_frame_accounted
from testing.front_ends import assert_same_trajectory

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.geometry import pose_from_rt, quat_xyzw_from_rotation, rotation_from_quat_xyzw
from cloudvslam.pipeline import localize_dataset
from cloudvslam.types import Status

QUERIES = FrameSelection(500, 700, 4)  # 50 frames, 133 ms apart at rate 1
EXPECTED = len(QUERIES.indices(3000))
BACKEND = ("--backend", "ros2", "--workers", "3")


def localized_offline(dataset, database, out, pose_mode):
    config = make_settings(LocalizationConfig, {"pose": {"mode": pose_mode}})
    run = localize_dataset(dataset, database, out, config, QUERIES)
    return {result.timestamp_ns: result for result in run.record.results}


@pytest.fixture(scope="module")
def reference(seven_scenes, seven_scenes_db, tmp_path_factory):
    """What `cloudvslam localize` computes for the query frames (inline backend, its default
    pose: RGB-D, the frames having depth)."""
    out = tmp_path_factory.mktemp("reference")
    return localized_offline(seven_scenes, seven_scenes_db, out, "auto")


@pytest.fixture(scope="module")
def reference_rgb(seven_scenes, seven_scenes_db, tmp_path_factory):
    """... with `--pose pnp`: the pose of a frame without depth."""
    out = tmp_path_factory.mktemp("reference_rgb")
    return localized_offline(seven_scenes, seven_scenes_db, out, "pnp")


def statuses_of(records):
    return [record["status"] for record in records if record["kind"] == "status"]


def start_listened_localizer(nodes, tmp_path, *arguments: str):
    """A probe listening to the localizer's topics, then the localizer (reliable images) with
    ``arguments``, both ready: the probe's records file and the localizer."""
    records_path = tmp_path / "probe.jsonl"
    probe = nodes.start("probe", "listen", str(records_path), probe=True)
    nodes.wait_for_line(probe, "listening")
    localizer = nodes.start("localize", "localize", "--image-qos", "reliable", *arguments)
    nodes.wait_for_line(localizer, "ready: ", timeout_s=180)
    nodes.wait_for_line(probe, "matched")
    return records_path, localizer


def localize_over_ros2(
    nodes, tmp_path, seven_scenes, arguments, rate, on_status=None, play_arguments=()
):
    """Start the localizer and a probe, play the frames; return what the probe received."""
    records_path, localizer = start_listened_localizer(nodes, tmp_path, *arguments)
    player = nodes.start(
        "play",
        *("play", str(seven_scenes), "--frames", str(QUERIES), "--rate", str(rate)),
        *("--wait-subscribers", "1", *play_arguments),
    )
    give_up = time.monotonic() + 300
    while len(statuses_of(records := read_records(records_path))) < EXPECTED:
        if on_status is not None:
            on_status(len(statuses_of(records)))
        assert localizer.poll() is None, nodes.log(localizer)
        assert time.monotonic() < give_up, nodes.log(localizer) + nodes.log(player)
        time.sleep(0.05)
    assert player.wait(timeout=60) == 0, nodes.log(player)
    time.sleep(0.5)  # the last pose may trail its status
    nodes.stop(localizer)
    assert localizer.returncode == 0, nodes.log(localizer)
    return read_records(records_path), nodes.log(localizer)


def assert_matches_reference(records, reference):
    """Same frames, same outcome, same pose (to 1e-6) as `cloudvslam localize`, every frame
    with its depth."""
    statuses = statuses_of(records)
    assert len(statuses) == len(reference)
    assert not any(status["status"] == "dropped" for status in statuses)
    assert statuses[-1]["dropped_total"] == 0 and statuses[-1]["malformed_total"] == 0
    assert statuses[-1]["lost_total"] == 0
    assert {status["depth"] for status in statuses} == {"paired"}
    assert {status["pose"] for status in statuses if status["status"] == "ok"} == {"rgbd"}
    for status in statuses:
        want = reference[status["stamp_ns"]]
        assert status["index"] == want.frame_index
        got = (status["status"], status["stage"], status["best_landmark"], status["inliers"])
        assert got == (want.status.value, want.stage.value, want.best_landmark_id, want.inliers)
    localized = {stamp: result for stamp, result in reference.items() if result.localized}
    assert len(localized) > 0.8 * len(reference)
    poses = {record["stamp_ns"]: record for record in records if record["kind"] == "pose"}
    assert sorted(poses) == sorted(localized)
    # The pose with its covariance (reliable, transient local, depth 1: the newest is kept,
    # so a slow reader may miss one), as `cloudvslam localize` computed it.
    with_covariance = {
        record["stamp_ns"]: record for record in records if record["kind"] == "pose_covariance"
    }
    assert len(with_covariance) >= 0.9 * len(localized) and set(with_covariance) <= set(localized)
    for stamp, record in with_covariance.items():
        assert record["frame_id"] == "map"
        np.testing.assert_allclose(record["position"], localized[stamp].world_from_cam[:3, 3])
        np.testing.assert_allclose(
            np.reshape(record["covariance"], (6, 6)),
            localized[stamp].world_covariance,
            rtol=1e-9,
            atol=1e-15,
        )
    for stamp, record in poses.items():
        want = localized[stamp].world_from_cam
        assert record["frame_id"] == "map"
        np.testing.assert_allclose(record["position"], want[:3, 3], atol=1e-6)
        np.testing.assert_allclose(
            record["orientation"], quat_xyzw_from_rotation(want[:3, :3]), atol=1e-6
        )


def test_play_into_localize_gives_the_poses_of_cloudvslam_localize(
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference
):
    out = tmp_path / "run"
    arguments = ["--db", str(seven_scenes_db), "--out", str(out)]
    records, log = localize_over_ros2(nodes, tmp_path, seven_scenes, arguments, rate=0.5)
    assert_matches_reference(records, reference)
    assert "ready: backend inline" in log
    # Its results folder (colour-camera poses: the node knows no rig) is localize's, as
    # `evaluate` reads it in the ground truth's convention (7-Scenes: the depth camera's).
    assert_same_trajectory(out, reference.values(), seven_scenes)


def test_the_viewer_records_every_frame_the_node_localized(
    nodes, tmp_path, seven_scenes, seven_scenes_db
):
    """``--viz rrd``: the node's recording (read back with the Rerun SDK) holds the map and
    every frame of its results folder, with its search rounds and its image as received."""
    from testing.rrd_rows import assert_node_recording

    out = tmp_path / "run"
    records_path, localizer = start_listened_localizer(
        nodes, tmp_path, "--db", str(seven_scenes_db), "--out", str(out), "--viz", "rrd"
    )
    player = nodes.start(
        "play", "play", str(seven_scenes), "--frames", "500:560:4", "--rate", "0.5",
        "--wait-subscribers", "1",
    )  # fmt: skip
    assert player.wait(timeout=120) == 0, nodes.log(player)
    give_up = time.monotonic() + 60
    while len(statuses_of(read_records(records_path))) < 15 and time.monotonic() < give_up:
        time.sleep(0.05)
    nodes.stop(localizer)
    assert localizer.returncode == 0, nodes.log(localizer)
    assert f"recording in {out / 'recording.rrd'}" in nodes.log(localizer)
    # 15 played, at half speed: one may come while one is busy.
    assert assert_node_recording(out) >= 10


def start_workers(nodes, database, count=3):
    workers = [
        nodes.start(f"worker{k}", "worker", "--id", str(k), "--db", str(database))
        for k in range(count)
    ]
    for worker in workers:
        nodes.wait_for_line(worker, "ready with")
    return workers


@pytest.mark.slow
def test_ros2_backend_with_three_worker_nodes_gives_the_same_poses(
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference
):
    workers = start_workers(nodes, seven_scenes_db)
    records, log = localize_over_ros2(
        nodes,
        tmp_path,
        seven_scenes,
        ["--db", str(seven_scenes_db), *BACKEND, "--deadline-ms", "20000"],
        # 1.07 s apart: 3 workers, the localizer and the player share 2 cores; at 533 ms a
        # frame was dropped in 2 of 5 runs on a busy machine (the poses were the same).
        rate=0.125,
    )
    assert_matches_reference(records, reference)
    assert "ready: backend ros2 (3 workers live)" in log
    statuses = statuses_of(records)
    used = {entry.split(":")[1].split("@")[0] for s in statuses for entry in s["workers"].split()}
    assert used == {"ros2-0", "ros2-1", "ros2-2"}
    assert not any(status["partial"] for status in statuses)
    assert all(worker.poll() is None for worker in workers)


@pytest.mark.slow
def test_a_worker_killed_midway_costs_no_frame(
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference
):
    workers = start_workers(nodes, seven_scenes_db)
    events = {}

    def kill_midway(answered: int) -> None:
        # Frames come every 0.53 s; a silent worker is dead after 0.8 s (DDS has no
        # connection that closes): its parts go to the others, within two frame periods.
        if answered >= 15 and "killed" not in events:
            workers[0].send_signal(signal.SIGKILL)
            events["killed"] = answered

    records, _ = localize_over_ros2(
        nodes,
        tmp_path,
        seven_scenes,
        [
            "--db",
            str(seven_scenes_db),
            *BACKEND,
            "--deadline-ms",
            "20000",
            "--heartbeat-timeout",
            "0.8",
        ],
        rate=0.25,
        on_status=kill_midway,
    )
    assert workers[0].wait(5) == -signal.SIGKILL
    assert_matches_reference(records, reference)
    statuses = statuses_of(records)
    after = statuses[events["killed"] + 3 :]
    assert after and not any("ros2-0@" in status["workers"] for status in after)
    assert all(worker.poll() is None for worker in workers[1:])


def test_malformed_images_are_reported_and_skipped(
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference_rgb
):
    database = ("--db", str(seven_scenes_db))
    records_path, localizer = start_listened_localizer(nodes, tmp_path, *database)
    frame = open_dataset(seven_scenes).load_frame(500, with_depth=False)
    np.save(tmp_path / "frame.npy", np.ascontiguousarray(frame.color_bgr[:, :, ::-1]))
    publisher = nodes.start(
        "malformed",
        *("malformed", str(tmp_path / "frame.npy"), str(frame.timestamp_ns)),
        probe=True,
    )
    assert publisher.wait(timeout=120) == 0, nodes.log(publisher)
    give_up = time.monotonic() + 30
    while len(statuses_of(read_records(records_path))) < 5 and time.monotonic() < give_up:
        time.sleep(0.1)
    assert localizer.poll() is None, nodes.log(localizer)
    statuses = statuses_of(read_records(records_path))
    assert [status["status"] for status in statuses] == ["error"] * 4 + ["ok"]
    assert "data bytes" in statuses[0]["message"] and "yuv422" in statuses[1]["message"]
    assert "1x1" in statuses[2]["message"] and "320x240" in statuses[3]["message"]
    assert statuses[4]["malformed_total"] == 4
    # The first query frame, searched without a prior; published without depth, it gets the
    # RGB pose, and its status says why.
    want = reference_rgb[frame.timestamp_ns]
    assert want.status is Status.OK
    assert (statuses[4]["best_landmark"], statuses[4]["inliers"]) == (
        want.best_landmark_id,
        want.inliers,
    )
    assert (statuses[4]["depth"], statuses[4]["pose"]) == ("missing", "pnp")
    assert "no depth on /camera/depth/image within 15 ms" in statuses[4]["message"]
    assert "skipping a malformed image" in nodes.log(localizer)


def test_every_frame_played_at_camera_rate_is_accounted_for(
    nodes, tmp_path, seven_scenes, seven_scenes_db
):
    """150 frames at their recorded 30 Hz: whatever the node could not keep up with is dropped
    while busy or lost in DDS's queue (a gap in the player's count), never unaccounted; the
    monitor (raw image subscription, stamps read from the serialized header) sees the same."""
    records_path, localizer = start_listened_localizer(
        nodes,
        tmp_path,
        *("--db", str(seven_scenes_db), "--path-length", "20", "--path-period", "1.5"),
    )
    summary_path = tmp_path / "monitor.json"
    monitor = nodes.start("monitor", "monitor", "--idle-exit", "3", "--json", str(summary_path))
    player = nodes.start(
        "play", "play", str(seven_scenes), "--frames", "500:650", "--wait-subscribers", "2"
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    assert "published 150 frames" in nodes.log(player)
    assert monitor.wait(timeout=60) == 0, nodes.log(monitor)
    nodes.stop(localizer)
    statuses = statuses_of(read_records(records_path))
    counts = assert_every_frame_accounted(nodes.log(localizer), statuses, played=150)
    assert counts.malformed == 0
    localized, dropped, lost = counts.localized, counts.dropped, counts.lost
    # The path: the newest 20 poses, published at most every 1.5 s, not once per frame.
    paths = [record for record in read_records(records_path) if record["kind"] == "path"]
    assert 1 <= len(paths) <= 5  # 5 s of frames: the first pose, then every 1.5 s
    assert sum(status["status"] == "ok" for status in statuses) >= 40
    assert max(path["poses"] for path in paths) == 20
    # /diagnostics, once a second: the counts so far, the map, the live workers.
    reports = [record for record in read_records(records_path) if record["kind"] == "diagnostics"]
    assert len(reports) >= 4 and {report["level"] for report in reports} <= {0, 1}
    assert reports[-1]["name"] == "cloudvslam_localizer: localization"
    last = reports[-1]["values"]
    assert (last["map"], last["live workers"]) == (seven_scenes_db.name, "1")
    assert int(last["images received"]) == counts.received
    assert int(last["dropped while busy"]) == dropped and int(last["lost before the node"]) == lost
    summary = json.loads(summary_path.read_text())
    assert (summary["dropped"], summary["lost"]) == (dropped, lost)
    assert summary["images"] >= 0.9 * 150
    # Every answered frame whose image the monitor saw is matched by its stamp.
    assert summary["end_to_end_ms"]["count"] >= 0.9 * localized, summary


def test_relocalize_and_initialpose_steer_the_next_frames_search(
    nodes, tmp_path, seven_scenes, seven_scenes_db
):
    """~/relocalize: the next frame searches the whole database; /initialpose far from the
    map: the next frame's first neighbourhood holds nothing, so its search widens; an initial
    pose in another frame than the map's is ignored with a warning."""
    database = ("--db", str(seven_scenes_db))
    records_path, localizer = start_listened_localizer(nodes, tmp_path, *database)
    player = nodes.start(
        "play",
        *("play", str(seven_scenes), "--frames", "500:700:2", "--rate", "0.25"),
        *("--wait-subscribers", "1"),
    )

    def stages_since(count: int, more: int = 3) -> list[str]:
        """The stages of the statuses from ``count`` on, once ``more`` came after now."""
        goal = len(statuses_of(read_records(records_path))) + more
        give_up = time.monotonic() + 60
        while len(statuses := statuses_of(read_records(records_path))) < goal:
            assert time.monotonic() < give_up and localizer.poll() is None, nodes.log(localizer)
            time.sleep(0.05)
        return [status["stage"] for status in statuses[count:]]

    stages_since(0, 6)
    before = len(statuses_of(read_records(records_path)))
    answer = nodes.start("relocalize", "relocalize", "-", probe=True)
    assert answer.wait(timeout=60) == 0, nodes.log(answer)
    assert "success=True message=the next frame searches the whole database" in nodes.log(answer)
    # The frames localized while the probe ran keep their prior; the next one has none.
    stages = stages_since(before)
    assert stages.count("full") == 1, stages
    ignored = nodes.start("odom-pose", "initialpose", "odom", "1,2,0", probe=True)
    assert ignored.wait(timeout=60) == 0, nodes.log(ignored)
    before = len(statuses_of(read_records(records_path)))
    far = nodes.start("far-pose", "initialpose", "map", "500,500,0", probe=True)
    assert far.wait(timeout=60) == 0, nodes.log(far)
    widened = stages_since(before)
    assert [stage for stage in widened if stage != "neighbourhood"] in (["expanded"], ["full"])
    assert player.wait(timeout=120) == 0, nodes.log(player)
    nodes.stop(localizer)
    log = nodes.log(localizer)
    assert "ignoring an initial pose in frame 'odom': the map frame is 'map'" in log
    everything = statuses_of(read_records(records_path))
    assert sum(status["stage"] == "neighbourhood" for status in everything) >= 0.7 * len(everything)


def test_every_setting_is_a_declared_read_only_parameter_with_a_description(
    nodes, tmp_path, seven_scenes_db
):
    """`ros2 param describe` of the localizer: each setting is declared with its type, its
    description (the option's help) and its effective value, whether it came from a flag, the
    parameters file or the default; a setting is read once, so each is read-only."""
    params = tmp_path / "params.yaml"
    params.write_text(
        "cloudvslam_localizer:\n  ros__parameters:\n    deadline_ms: 250.0\n    tf: base\n"
    )
    localizer = nodes.start(
        "localize",
        *("localize", "--db", str(seven_scenes_db), "--path-length", "77"),
        *("--ros-args", "--params-file", str(params)),
    )
    nodes.wait_for_line(localizer, "ready: ", timeout_s=180)
    described = nodes.start("parameters", "parameters", "-", probe=True)
    assert described.wait(timeout=60) == 0, nodes.log(described)
    nodes.stop(localizer)
    records = {
        record["name"]: record
        for record in map(json.loads, nodes.log(described).splitlines())
        if record["name"] not in ("use_sim_time", "start_type_description_service")
    }
    double, integer, string = 3, 2, 4  # rcl_interfaces/ParameterType
    assert (records["deadline_ms"]["type"], records["deadline_ms"]["value"]) == (double, 250.0)
    assert (records["path_length"]["type"], records["path_length"]["value"]) == (integer, 77)
    assert (records["tf"]["type"], records["tf"]["value"]) == (string, "base")
    assert records["map_frame"]["value"] == "map"
    assert records["db"]["value"] == str(seven_scenes_db)
    assert "post-dated" in records["transform_tolerance"]["description"]
    for name in ("image_topic", "depth_slop_ms", "backend", "pose", "workers"):
        assert name in records, sorted(records)
    undescribed = [name for name, record in records.items() if not record["description"]]
    assert undescribed == []
    assert all(record["read_only"] for record in records.values())


def test_map_to_odom_on_tf_composes_to_the_published_pose(
    nodes, tmp_path, seven_scenes, seven_scenes_db
):
    """REP 105 over rclpy (tf2_msgs built from its definition by the setup): a probe plays the
    robot, its odometry at every image's stamp (the ground truth with a known drift) and the
    camera's mounting on /tf_static; the localizer publishes map -> odom, post-dated by the
    tolerance. Composed in the test, map -> odom -> base_link -> camera equals the published
    pose, and map -> odom the drift put in."""
    frames = FrameSelection(500, 600, 4)
    dataset = open_dataset(seven_scenes)
    odometry = {
        dataset.timestamp_ns(index): robot_tf.odometry_at(
            dataset.rig.color_pose(dataset.ground_truth(index))
        )
        for index in frames.indices(len(dataset))
    }
    robot_path, heard_path = tmp_path / "robot.json", tmp_path / "tf.jsonl"
    robot_path.write_text(
        json.dumps(
            {
                "camera": "openni_rgb_optical_frame",  # the player's default --camera-frame
                "mount": robot_tf.BASE_FROM_CAMERA.tolist(),
                "odometry": {str(stamp): pose.tolist() for stamp, pose in odometry.items()},
            }
        )
    )
    robot = nodes.start("robot", "robot", str(robot_path), str(heard_path), probe=True)
    nodes.wait_for_line(robot, "listening")
    records_path, localizer = start_listened_localizer(
        nodes,
        tmp_path,
        *("--db", str(seven_scenes_db), "--tf", "odom", "--transform-tolerance", "0.25"),
    )
    player = nodes.start(
        "play",
        *("play", str(seven_scenes), "--frames", str(frames), "--rate", "0.5"),
        *("--wait-subscribers", "2"),
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    expected = len(odometry)
    give_up = time.monotonic() + 60
    while len(statuses_of(read_records(records_path))) < expected:
        assert time.monotonic() < give_up, nodes.log(localizer)
        time.sleep(0.05)
    time.sleep(0.5)  # the last transform may trail its status
    nodes.stop(localizer)
    records = read_records(records_path)
    statuses = statuses_of(records)
    assert {status["tf"] for status in statuses if status["status"] == "ok"} == {"published"}
    corrections = {
        record["stamp_ns"]: np.array(record["matrix"]) for record in read_records(heard_path)
    }
    published = {
        record["stamp_ns"]: pose_from_rt(
            rotation_from_quat_xyzw(np.array(record["orientation"])),
            np.array(record["position"]),
        )
        for record in records
        if record["kind"] == "pose"
    }
    assert len(published) >= 0.8 * expected
    errors = robot_tf.assert_map_to_odom_composes(corrections, published, odometry, 250_000_000)
    print(f"map -> odom against the true drift: median {np.median(errors) * 100:.1f} cm")
    assert np.median(errors) < 0.10


def lifecycle_transition(nodes, name: str) -> str:
    """A lifecycle transition of the localizer, as Nav2's lifecycle manager asks for it (a
    probe calling ~/change_state); the state after it ("state LABEL")."""
    probe = nodes.start(f"lifecycle-{name}", "lifecycle", name, probe=True)
    assert probe.wait(timeout=120) == 0, nodes.log(probe)
    log = nodes.log(probe)
    assert name == "get" or "changed success=True" in log, log
    return log.strip().splitlines()[-1]


def test_the_lifecycle_localizer_follows_its_transitions(
    nodes, tmp_path, seven_scenes, seven_scenes_db
):
    """`--lifecycle`, as Nav2's lifecycle manager drives it: unconfigured at start (nothing
    loaded, nothing published); configure loads the map; activate subscribes and frames are
    localized; deactivate stops them while the player still plays; cleanup frees the map;
    shutdown ends the process, with exit code 0."""

    def transition(name: str) -> str:
        return lifecycle_transition(nodes, name)

    records_path = tmp_path / "probe.jsonl"
    listener = nodes.start("probe", "listen", str(records_path), probe=True)
    nodes.wait_for_line(listener, "listening")
    localizer = nodes.start("localize", "localize", "--db", str(seven_scenes_db), "--lifecycle")
    nodes.wait_for_line(localizer, "unconfigured: waiting", timeout_s=60)
    assert transition("get") == "state unconfigured"
    assert transition("configure") == "state inactive"
    assert "configured: map" in nodes.log(localizer)
    nodes.wait_for_line(listener, "matched")
    player = nodes.start(
        "play", *("play", str(seven_scenes), "--frames", "500:1000:2", "--rate", "0.5")
    )
    time.sleep(2.0)
    assert statuses_of(read_records(records_path)) == []  # inactive: not subscribed
    assert transition("activate") == "state active"

    def statuses_after(seconds: float) -> int:
        time.sleep(seconds)
        return len(statuses_of(read_records(records_path)))

    assert statuses_after(3.0) >= 5, nodes.log(localizer)
    assert transition("deactivate") == "state inactive"
    settled = statuses_after(0.5)
    assert statuses_after(2.0) == settled  # the player plays on; nothing is localized
    assert player.poll() is None, "the player ended before the deactivation was checked"
    assert transition("cleanup") == "state unconfigured"
    assert "unconfigured: backend stopped, map freed" in nodes.log(localizer)
    assert transition("shutdown") == "changed success=True"  # finalized: the process ends
    assert localizer.wait(timeout=30) == 0, nodes.log(localizer)
    localized = [status for status in statuses_of(read_records(records_path))]
    assert sum(status["status"] == "ok" for status in localized) >= 0.8 * len(localized)


def load_launch_file(path: Path):
    """The launch file's module, with stand-ins for ``launch`` and ``launch_ros`` (ROS 2's
    launch is not a wheel): each action records its arguments."""

    class Action:
        def __init__(self, *arguments, **fields):
            self.arguments, self.fields = arguments, fields

    class LaunchConfiguration:
        def __init__(self, name: str):
            self.name = name

        def perform(self, context) -> str:
            return context[self.name]

    stand_ins = {
        "launch": {"LaunchDescription": Action},
        "launch.actions": {
            name: type(name, (Action,), {})
            for name in ("DeclareLaunchArgument", "ExecuteProcess", "OpaqueFunction")
        },
        "launch.substitutions": {"LaunchConfiguration": LaunchConfiguration},
        "launch_ros.actions": {"Node": type("Node", (Action,), {})},
    }
    with pytest.MonkeyPatch.context() as patch:
        for name, members in stand_ins.items():
            patch.setitem(sys.modules, name, types.SimpleNamespace(**members))
        spec = importlib.util.spec_from_file_location("cloudvslam_launch", path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


def test_the_nav2_launch_file_and_parameters_run_the_managed_localizer(
    nodes, tmp_path, seven_scenes_db
):
    """share/launch/cloudvslam_localization.launch.py (Nav2's lifecycle manager with the
    localizer) and share/nav2/cloudvslam_localizer.yaml: the command the launch file builds
    starts the managed localizer with the sample parameters, and the manager's transitions
    (configure, activate) bring it up on the parameters' topics."""
    root = Path(__file__).resolve().parents[2]
    launch = load_launch_file(root / "share" / "launch" / "cloudvslam_localization.launch.py")
    description = launch.generate_launch_description()
    arguments = {action.arguments[0]: action for action in description.arguments[0][:-1]}
    params = arguments["params"].fields["default_value"]
    assert Path(params) == root / "share" / "nav2" / "cloudvslam_localizer.yaml"
    context = {"map_db": str(seven_scenes_db), "params": params, "occupancy_map": ""}
    localizer, manager = description.arguments[0][-1].fields["function"](context)
    command = localizer.fields["cmd"]
    assert command[:3] == ["cloudvslam", "ros2", "localize"]
    managed = manager.fields["parameters"][0]
    assert managed["node_names"] == ["cloudvslam_localizer"] and managed["autostart"]
    process = nodes.start("localize", *command[2:])
    nodes.wait_for_line(process, "unconfigured: waiting", timeout_s=60)
    assert lifecycle_transition(nodes, "configure") == "state inactive"
    assert lifecycle_transition(nodes, "activate") == "state active"
    nodes.wait_for_line(process, "ready: ")
    assert "subscribed to /camera/camera/color/image_raw and " in nodes.log(process)
    described = nodes.start("parameters", "parameters", "-", probe=True)
    assert described.wait(timeout=60) == 0, nodes.log(described)
    values = {
        record["name"]: record["value"]
        for record in map(json.loads, nodes.log(described).splitlines())
    }
    assert (values["tf"], values["base_frame"], values["db"]) == (
        "odom",
        "base_link",
        str(seven_scenes_db),
    )
    assert lifecycle_transition(nodes, "deactivate") == "state inactive"
    assert lifecycle_transition(nodes, "cleanup") == "state unconfigured"
    assert lifecycle_transition(nodes, "shutdown") == "changed success=True"  # the process ends
    assert process.wait(timeout=30) == 0, nodes.log(process)


def test_unregistered_depth_is_registered_in_the_node_as_offline(
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference
):
    """The depth camera's own images (7-Scenes' Kinect: a camera 2.6 cm beside the colour
    one, another focal length), its CameraInfo, and the extrinsic on /tf_static: the node
    registers depth as `cloudvslam localize` does, and gives its RGB-D poses to 1e-6 (a rig
    file's extrinsic instead: tests/ros/test_depth_registrar.py)."""
    arguments = ["--db", str(seven_scenes_db)]
    arguments += ["--depth-camera-info-topic", "/camera/depth/camera_info"]
    records, _ = localize_over_ros2(
        nodes, tmp_path, seven_scenes, arguments, rate=0.5, play_arguments=["--depth-unregistered"]
    )
    assert_matches_reference(records, reference)
