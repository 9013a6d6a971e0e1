"""Every `cloudvslam ros2` command answers --help, and stops on a bad argument with one error
line and exit code 1; a ROS 2 node keeps to loopback by default (every socket on 127.0.0.1),
takes its settings from a parameters file, and logs where each came from."""

from __future__ import annotations

import ipaddress
import subprocess

import pytest
from testing.bad_arguments import BAD_ARGUMENTS, check_bad_argument, run_bad_arguments


@pytest.mark.parametrize("command", ["play", "localize", "worker", "monitor"])
def test_every_ros2_command_answers_help(ros2, command):
    result = subprocess.run(
        [*ros2.cli, command, "--help"], capture_output=True, text=True, env=ros2.env, timeout=120
    )
    assert result.returncode == 0 and "Usage" in result.stdout, result.stderr
    if command == "localize":
        for option in ("--address", "--image-qos", "--backend", "--map-mode", "--config"):
            assert option in result.stdout


@pytest.fixture(scope="module")
def bad_argument_runs(ros2, small_room_db, tmp_path_factory):
    folder = tmp_path_factory.mktemp("bad_arguments")
    return run_bad_arguments(ros2.cli, ros2.env, list(BAD_ARGUMENTS), small_room_db, folder)


@pytest.mark.parametrize("case", list(BAD_ARGUMENTS))
def test_a_bad_argument_is_one_error_line_and_exit_1(bad_argument_runs, case):
    check_bad_argument(case, bad_argument_runs[case])


def _bound_addresses(pid: int) -> list[str]:
    """Local addresses of the UDP sockets and listening TCP sockets of process ``pid``."""
    output = (
        subprocess.run(["ss", "-uanpH"], capture_output=True, text=True, check=True).stdout
        + subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    )
    return [line.split()[3] for line in output.splitlines() if f"pid={pid}," in line]


def test_a_node_discovers_on_this_machine_and_reads_a_parameters_file(
    nodes, tmp_path, seven_scenes_db
):
    parameters = tmp_path / "params.yaml"
    parameters.write_text(
        "cloudvslam_localizer:\n  ros__parameters:\n"
        f"    db: {seven_scenes_db}\n    min_inliers: 25\n    stats_period: 1.0\n"
    )
    localizer = nodes.start("localize", "localize", "--ros-args", "--params-file", str(parameters))
    nodes.wait_for_line(localizer, "ready: ", timeout_s=180)
    log = nodes.log(localizer)
    assert "Fast DDS on loopback only (cloudvslam's default profile)" in log
    sockets = _bound_addresses(localizer.pid)
    assert any(address.startswith("127.0.0.1:") for address in sockets), sockets
    # Unicast on 127.0.0.1 only; DDS's discovery multicast group (joined on lo) aside.
    assert all(
        address.startswith("127.0.0.1:") or ipaddress.ip_address(address.split(":")[0]).is_multicast
        for address in sockets
    ), sockets
    assert "min_inliers = 25 comes from the ROS parameter" in log
    assert "db=" in log and "(ROS parameter)" in log


def test_record_writes_a_bag_that_is_a_dataset(nodes, tmp_path, seven_scenes):
    from cloudvslam.datasets import open_dataset

    bag = tmp_path / "run_bag"
    recorder = nodes.start("record", "record", "--out", str(bag), "--duration", "20")
    nodes.wait_for_line(recorder, "ROS 2 node")
    player = nodes.start(
        "play",
        *("play", str(seven_scenes), "--frames", "500:530:3", "--rate", "0.25"),
        *("--wait-subscribers", "1"),
    )
    assert player.wait(timeout=120) == 0, nodes.log(player)
    assert recorder.wait(timeout=60) == 0, nodes.log(recorder)
    assert "recording /camera/rgb/image_color" in nodes.log(recorder)
    dataset = open_dataset(bag)
    assert dataset.format_name == "rosbag2" and len(dataset) == 10
    truth = open_dataset(seven_scenes)
    assert dataset.camera == truth.camera
    frame = dataset.load_frame(9)
    assert frame.color_bgr.shape == (480, 640, 3)
    # Ground truth came too (its topic may be subscribed a moment after the images').
    assert dataset.ground_truth(9) is not None
    dataset.close()


def test_record_started_in_the_background_stops_on_sigint(ros2, tmp_path):
    """A background job (`cloudvslam ros2 record -o bag ... &` in a script) inherits SIGINT
    ignored; the recorder takes it all the same, and writes its bag."""
    import signal
    import time

    log = tmp_path / "record.log"
    with open(log, "w") as output:
        recorder = subprocess.Popen(
            [*ros2.cli, "record", "--out", str(tmp_path / "bag")],
            env=ros2.env,
            stdout=output,
            stderr=subprocess.STDOUT,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )
    try:
        give_up = time.monotonic() + 120
        while "recording into" not in log.read_text():
            assert recorder.poll() is None and time.monotonic() < give_up, log.read_text()
            time.sleep(0.1)
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(timeout=30) == 0, log.read_text()
        assert f"wrote {tmp_path / 'bag'}" in log.read_text()
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()


def test_play_says_what_it_waits_for(ros2, small_room):
    """`play --wait-subscribers N` waited up to a minute in silence when N was not reached
    (the monitor the docs call optional counts as one)."""
    result = subprocess.run(
        [
            *(*ros2.cli, "play", str(small_room), "--frames", "0:2"),
            *("--wait-subscribers", "2", "--wait-timeout", "1"),
        ],
        capture_output=True,
        text=True,
        env=ros2.env,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    waiting = "waiting for 2 subscriber(s) of /camera/rgb/image_color"
    assert waiting in result.stderr and "at most 1 s" in result.stderr
    assert "only 0 of 2 subscribers after 1 s" in result.stderr
