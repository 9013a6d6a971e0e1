"""The ROS 2 nodes in separate processes (rclpy from the wheels): `ros2 play` of 7-Scenes query
frames into `ros2 localize` (inline, and --backend ros2 with 3 worker nodes, one killed
midway); the poses an independent rclpy subscriber receives equal `cloudvslam localize`'s.
"""

from __future__ import annotations

import signal
import time

import numpy as np
import pytest
from ros2_helpers import read_records

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.geometry import quat_xyzw_from_rotation
from cloudvslam.pipeline import localize_dataset
from cloudvslam.types import Status

QUERIES = FrameSelection(500, 700, 4)  # 50 frames, 133 ms apart at rate 1
EXPECTED = len(QUERIES.indices(3000))
BACKEND = ("--backend", "ros2", "--workers", "3")


@pytest.fixture(scope="module")
def reference(seven_scenes, seven_scenes_db, tmp_path_factory):
    """What `cloudvslam localize --pose pnp` computes for the query frames (inline backend):
    the localizer node subscribes to colour images only, so its pose is the RGB one."""
    out = tmp_path_factory.mktemp("reference")
    config = make_settings(LocalizationConfig, {"pose": {"mode": "pnp"}})
    run = localize_dataset(seven_scenes, seven_scenes_db, out, config, QUERIES)
    return {result.timestamp_ns: result for result in run.record.results}


def statuses_of(records):
    return [record["status"] for record in records if record["kind"] == "status"]


def localize_over_ros2(nodes, tmp_path, seven_scenes, arguments, rate, on_status=None):
    """Start the localizer and a probe, play the frames; return what the probe received."""
    records_path = tmp_path / "probe.jsonl"
    probe = nodes.start("probe", "listen", str(records_path), probe=True)
    nodes.wait_for_line(probe, "listening")
    localizer = nodes.start("localize", "localize", "--image-qos", "reliable", *arguments)
    nodes.wait_for_line(localizer, "ready: ", timeout_s=180)
    nodes.wait_for_line(probe, "matched")
    player = nodes.start(
        "play",
        *("play", str(seven_scenes), "--frames", str(QUERIES), "--rate", str(rate)),
        *("--wait-subscribers", "1"),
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
    """Same frames, same outcome, same pose (to 1e-6) as `cloudvslam localize`."""
    statuses = statuses_of(records)
    assert len(statuses) == len(reference)
    assert not any(status["status"] == "dropped" for status in statuses)
    assert statuses[-1]["dropped_total"] == 0 and statuses[-1]["malformed_total"] == 0
    for status in statuses:
        want = reference[status["stamp_ns"]]
        assert status["index"] == want.frame_index
        got = (status["status"], status["stage"], status["best_landmark"], status["inliers"])
        assert got == (want.status.value, want.stage.value, want.best_landmark_id, want.inliers)
    localized = {stamp: result for stamp, result in reference.items() if result.localized}
    assert len(localized) > 0.8 * len(reference)
    poses = {record["stamp_ns"]: record for record in records if record["kind"] == "pose"}
    assert sorted(poses) == sorted(localized)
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
    records, log = localize_over_ros2(
        nodes, tmp_path, seven_scenes, ["--db", str(seven_scenes_db)], rate=0.5
    )
    assert_matches_reference(records, reference)
    assert "ready: backend inline" in log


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
    nodes, tmp_path, seven_scenes, seven_scenes_db, reference
):
    records_path = tmp_path / "probe.jsonl"
    probe = nodes.start("probe", "listen", str(records_path), probe=True)
    nodes.wait_for_line(probe, "listening")
    localizer = nodes.start(
        "localize", "localize", "--db", str(seven_scenes_db), "--image-qos", "reliable"
    )
    nodes.wait_for_line(localizer, "ready: ", timeout_s=180)
    nodes.wait_for_line(probe, "matched")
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
    want = reference[frame.timestamp_ns]  # the first query frame, searched without a prior
    assert want.status is Status.OK
    assert (statuses[4]["best_landmark"], statuses[4]["inliers"]) == (
        want.best_landmark_id,
        want.inliers,
    )
    assert "skipping a malformed image" in nodes.log(localizer)
