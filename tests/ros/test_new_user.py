"""What a new user following docs/ros.md ran into, one test per item, against a real roscore.

One run of the docs' recipe (module fixture): parameters left on the parameter server, the
localizer started without ROS_IP, the recipe waiting for its "ready" line, `ros play --stamp
now` into it with a monitor, then malformed frames and camera infos from a test publisher,
then SIGTERM. A second run (process backend, `--no-frame-info`) gives a results folder whose
stamps match no ground truth.
"""

from __future__ import annotations

import csv
import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from ros_helpers import Collector, wait_for_subscribers

from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.base import parse_timestamp_ns

pytestmark = pytest.mark.filterwarnings("ignore:notifyAll:DeprecationWarning")

COLOR_TOPIC = "/camera/rgb/image_color"
INFO_TOPIC = "/camera/rgb/camera_info"
NODE = "/cloudvslam_localizer"
FRAMES = FrameSelection(500, 540, 4)  # 10 frames
CLI = [sys.executable, "-m", "cloudvslam.cli"]


def wait_for_line(nodes, process, pattern: str, timeout_s: float = 120) -> str:
    """The docs' recipe: wait until the node's log has a line matching ``pattern``."""
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        text = nodes.log(process)
        if re.search(pattern, text, re.MULTILINE):
            return text
        assert process.poll() is None, text
        time.sleep(0.1)
    raise AssertionError(f"no line {pattern!r} within {timeout_s} s:\n{nodes.log(process)}")


@pytest.fixture(scope="module")
def kitchen_map(seven_scenes_db):
    return seven_scenes_db


def _listening_addresses(pid: int) -> list[str]:
    """Local addresses of the TCP sockets process ``pid`` listens on (``ss -ltnp``)."""
    output = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    return [line.split()[3] for line in output.splitlines() if f"pid={pid}," in line]


@pytest.fixture(scope="module")
def docs_run(roscore, module_nodes, seven_scenes, kitchen_map, tmp_path_factory):
    """The recipe of docs/ros.md, with the user's mistakes and malformed input."""
    from cloudvslam.ros.messages import camera_info_message, image_message
    from cloudvslam.ros.ros1 import CameraInfo, Image, String, rospy
    from cloudvslam.types import Camera

    if not rospy.core.is_initialized():
        rospy.init_node("cloudvslam_test", anonymous=True, disable_signals=True)
    folder = tmp_path_factory.mktemp("docs_run")
    # A leftover of an earlier roslaunch: it must be reported, not silently used.
    rospy.set_param(f"{NODE}/min_inliers", 25)
    env = dict(roscore.env)
    env.pop("ROS_IP", None)  # a user who never heard of ROS_IP
    started = module_nodes
    statuses = Collector(rospy, f"{NODE}/status", String)
    out = folder / "run"
    localizer = started.start(
        "localize",
        *("localize", "--db", str(kitchen_map), "--out", str(out), "--stats-period", "1"),
        env=env,
    )
    ready_log = wait_for_line(started, localizer, r"^ready: ")
    listening = _listening_addresses(localizer.pid)
    monitor = started.start(
        "monitor", "monitor", "--idle-exit", "4", "--every", "0.5", "--json", str(folder / "m.json")
    )
    wait_for_subscribers(COLOR_TOPIC, 2, process=monitor)  # the localizer and the monitor
    player = started.start(
        "play",
        "play",
        str(seven_scenes),
        "--frames",
        str(FRAMES),
        "--rate",
        "0.5",
        "--stamp",
        "now",
        "--wait-subscribers",
        "2",
    )
    assert player.wait(timeout=120) == 0, started.log(player)
    expected = len(FRAMES.indices(3000))
    assert statuses.wait_for(lambda m: len(m) >= expected, 60), started.log(localizer)

    # Malformed input from another publisher: a NaN camera, a 1x1 frame, a frame of another
    # size, then a good frame (which must still be answered).
    images = rospy.Publisher(COLOR_TOPIC, Image, queue_size=10)
    infos = rospy.Publisher(INFO_TOPIC, CameraInfo, queue_size=10)
    give_up = time.monotonic() + 30
    while time.monotonic() < give_up and (
        images.get_num_connections() < 2 or infos.get_num_connections() < 1
    ):
        time.sleep(0.05)
    bad_camera = camera_info_message(Camera(640, 480, 525.0, 525.0, 319.5, 239.5), 1, "camera")
    bad_camera.K = [float("nan"), 0, 319.5, 0, 525.0, 239.5, 0, 0, 1]
    # A connection counted by the publisher may not be read yet by the subscriber's thread
    # (CI at 11bb663 lost the one message): publish until the localizer has logged it.
    give_up = time.monotonic() + 20
    while "ignoring an invalid camera" not in started.log(localizer) and time.monotonic() < give_up:
        infos.publish(bad_camera)
        time.sleep(0.3)
    frame = open_dataset(seven_scenes).load_frame(540, with_depth=False)
    rgb = np.ascontiguousarray(frame.color_bgr[:, :, ::-1])
    for message in (
        image_message(np.zeros((1, 1, 3), np.uint8), "rgb8", time.time_ns(), "camera"),
        image_message(np.ascontiguousarray(rgb[::2, ::2]), "rgb8", time.time_ns(), "camera"),
        image_message(rgb, "rgb8", time.time_ns(), "camera"),
    ):
        images.publish(message)
        time.sleep(0.7)
    assert statuses.wait_for(lambda m: len(m) >= expected + 3, 30), started.log(localizer)
    time.sleep(4.5)  # the monitor's idle exit
    monitor_status = monitor.wait(timeout=30)
    started.stop(localizer, signal.SIGTERM)
    images.unregister()
    infos.unregister()
    statuses.close()
    rospy.delete_param(f"{NODE}/min_inliers")
    yield {
        "nodes": started,
        "localizer_log": started.log(localizer),
        "ready_log": ready_log,
        "returncode": localizer.returncode,
        "statuses": [json.loads(message.data) for message in statuses.messages],
        "expected": expected,
        "out": out,
        "monitor_out": started.log(monitor),
        "monitor_status": monitor_status,
        "monitor_json": folder / "m.json",
        "listening": listening,
        "player_log": started.log(player),
    }


def test_the_localizer_says_when_it_is_ready_and_prints_statistics(docs_run):
    ready = re.search(r"^ready: .*$", docs_run["ready_log"], re.MULTILINE).group(0)
    assert "backend inline" in ready and "live" in ready and COLOR_TOPIC in ready
    assert f"{NODE}/pose" in ready and f"{NODE}/status" in ready
    stats_line = r"^stats: \d+ images sent: \d+ received"
    assert re.search(stats_line, docs_run["localizer_log"], re.MULTILINE)
    # Waiting for the ready line (and --wait-subscribers): no frame of the player was missed.
    played = [s for s in docs_run["statuses"] if s["index"] in FRAMES.indices(3000)]
    assert len(played) == docs_run["expected"]
    assert not any(status["status"] == "dropped" for status in played)


def test_a_parameter_left_on_the_server_is_reported(docs_run):
    log = docs_run["localizer_log"]
    assert "min_inliers = 25 comes from the parameter server" in log
    assert f"{NODE}/min_inliers" in log
    assert "min_inliers=25 (parameter server)" in log  # the settings line at start


def test_sigterm_writes_the_results_folder(docs_run):
    out = docs_run["out"]
    assert docs_run["returncode"] == 0, docs_run["localizer_log"]
    assert (out / "frames.csv").is_file() and (out / "trajectory.txt").is_file()
    config = json.loads((out / "config.json").read_text())
    assert config["settings"]["min_inliers"] == {"value": 25, "source": "parameter server"}


def test_the_results_folder_names_the_dataset_frames_and_evaluates(docs_run, seven_scenes):
    out = docs_run["out"]
    rows = list(csv.DictReader((out / "frames.csv").open()))
    played = [row for row in rows if int(row["frame_index"]) >= 500]
    assert [int(row["frame_index"]) for row in played] == list(FRAMES.indices(3000))
    assert all(row["end_to_end_ms"] for row in played)
    dataset = open_dataset(seven_scenes)
    assert [parse_timestamp_ns(row["timestamp"]) for row in played] == [
        dataset.timestamp_ns(index) for index in FRAMES.indices(3000)
    ]
    result = subprocess.run(
        [*CLI, "evaluate", str(out), "--gt", str(seven_scenes)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert "within" in result.stdout


def test_the_monitor_prints_a_summary_for_people(docs_run):
    text = docs_run["monitor_out"]
    assert docs_run["monitor_status"] == 0, text
    assert re.search(r"^\d+ images, \d+ answered \(\d+ ok", text, re.MULTILINE)  # live lines
    assert "images seen" in text and "image stamp -> answer here" in text
    summary = json.loads(docs_run["monitor_json"].read_text())
    assert summary["statuses"]["ok"] >= docs_run["expected"] - 1


def test_frames_too_small_or_of_another_size_are_statuses(docs_run):
    crafted = docs_run["statuses"][docs_run["expected"] :]
    assert [status["status"] for status in crafted] == ["error", "error", "ok"]
    assert "1x1" in crafted[0]["message"] and "640x480" in crafted[0]["message"]
    assert "320x240" in crafted[1]["message"]
    assert "skipping a malformed image" in docs_run["localizer_log"]


def test_a_camera_info_with_nan_is_rejected(docs_run):
    log = docs_run["localizer_log"]
    assert "ignoring an invalid camera" in log and "must be finite" in log


def test_nodes_listen_on_loopback_only_by_default(docs_run):
    listening = docs_run["listening"]
    assert listening, "the localizer listens on nothing?"
    assert all(address.startswith("127.0.0.1:") for address in listening), listening


def test_evaluate_says_when_no_stamp_matches(nodes, seven_scenes, kitchen_map, tmp_path):
    """A run stamped with the publish time and without the player's frame ids (a live camera):
    the results folder says so, and `evaluate` says no stamp matched instead of printing 0 %.
    SIGTERM writes the folder with the process backend too."""
    out = tmp_path / "run"
    localizer = nodes.start(
        "localize",
        "localize",
        *("--db", str(kitchen_map), "--backend", "process", "--workers", "2", "--out", str(out)),
    )
    wait_for_line(nodes, localizer, r"^ready: backend process \(2 workers live\)")
    player = nodes.start(
        "play",
        "play",
        *(str(seven_scenes), "--frames", "500:520:4", "--stamp", "now", "--no-frame-info"),
        "--wait-subscribers",
        "1",
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    wait_for_line(nodes, localizer, r"^stats: \d+ images sent: 5 received", 30)
    nodes.stop(localizer, signal.SIGTERM)
    assert localizer.returncode == 0, nodes.log(localizer)
    config = json.loads((out / "config.json").read_text())
    assert config["stamps"].startswith("header")
    result = subprocess.run(
        [*CLI, "evaluate", str(out), "--gt", str(seven_scenes)], capture_output=True, text=True
    )
    assert result.returncode == 1
    assert "none of the" in result.stderr and "ground-truth pose within" in result.stderr


@pytest.mark.slow
def test_the_ray_backend_takes_every_backend_option_and_sigterm_writes_results(
    nodes, seven_scenes, kitchen_map, tmp_path
):
    out = tmp_path / "run"
    localizer = nodes.start(
        "localize",
        "localize",
        *("--db", str(kitchen_map), "--backend", "ray", "--workers", "2"),
        *("--map-mode", "path", "--out", str(out)),
    )
    wait_for_line(nodes, localizer, r"^ready: backend ray", 240)
    player = nodes.start(
        "play", "play", str(seven_scenes), "--frames", "500:512:4", "--wait-subscribers", "1"
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    wait_for_line(nodes, localizer, r"^stats: \d+ images sent: 3 received", 60)
    # SIGTERM to the node alone, as `kill` and roslaunch send it. (To its whole process group,
    # Ray's raylet dies with it, and Ray's driver may then exit the process before the results
    # are written: seen in CI at 226233b; see docs/ros.md.)
    localizer.send_signal(signal.SIGTERM)
    localizer.wait(timeout=60)
    assert (out / "frames.csv").is_file(), nodes.log(localizer)
    config = json.loads((out / "config.json").read_text())
    assert config["localization"]["backend"]["name"] == "ray"
    assert config["settings"]["map_mode"] == {"value": "path", "source": "flag"}


def test_every_ros_command_answers_help():
    for command in ("play", "localize", "worker", "monitor"):
        result = subprocess.run(
            [sys.executable, "-m", "cloudvslam.ros.cli", command, "--help"],
            capture_output=True,
            text=True,
        )
        assert result.returncode == 0 and "Usage" in result.stdout, result.stderr
    help_text = subprocess.run(
        [sys.executable, "-m", "cloudvslam.ros.cli", "localize", "--help"],
        capture_output=True,
        text=True,
    ).stdout
    for option in ("--address", "--map-mode", "--node-resource", "--retrieval", "--radius"):
        assert option in help_text


def test_the_rviz_config_shows_the_localizer_topics():
    from pathlib import Path

    import yaml

    repository = Path(__file__).resolve().parents[2]
    config = yaml.safe_load((repository / "share" / "rviz" / "cloudvslam.rviz").read_text())
    topics = {
        display.get("Topic")
        for display in config["Visualization Manager"]["Displays"]
        if isinstance(display, dict)
    }
    assert {f"{NODE}/pose", f"{NODE}/path"} <= topics
