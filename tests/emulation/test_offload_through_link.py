"""A robot under a CPU budget, behind the shaped link, offloading to a master in the cloud
namespace: its traffic crosses the link, it is throttled, and its results equal the
unconstrained run's (every frame, no deadline: the same trajectory, byte for byte)."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_emulate_robot import missing_system_part
from testing.requirements import skip_or_fail

from cloudvslam.emulation import EmulationSettings, RobotEmulation

CLI = [sys.executable, "-m", "cloudvslam.cli"]


@pytest.fixture
def emulation(request):
    reason = missing_system_part()
    if reason:
        skip_or_fail(reason)
    settings = EmulationSettings(budget=0.5, prefix=f"cvo{os.getpid()}{secrets.token_hex(2)}")
    with RobotEmulation(settings) as emulated:
        yield emulated


def test_offloaded_robot_crosses_the_link_and_answers_as_unconstrained(
    emulation, small_room, small_room_db, small_room_lap, tmp_path
):
    frames = f"{small_room_lap}::4"
    reference = tmp_path / "unconstrained"
    subprocess.run(
        [
            *CLI,
            "localize",
            str(small_room),
            "--db",
            str(small_room_db),
            "--frames",
            frames,
            "--out",
            str(reference),
        ],
        check=True,
        timeout=300,
    )
    address = f"{emulation.cloud_address}:7447"
    log = tmp_path / "serve.log"
    with open(log, "w") as output:
        master = subprocess.Popen(
            emulation.command(
                "cloud",
                [*CLI, "serve", "--db", str(small_room_db), "--listen", address, "--insecure"],
            ),
            stdout=output,
            stderr=subprocess.STDOUT,
        )
    try:
        give_up = time.monotonic() + 120
        while "ready:" not in log.read_text():
            assert master.poll() is None and time.monotonic() < give_up, log.read_text()
            time.sleep(0.2)
        link_before, throttled_before = emulation.link_counters(), emulation.throttling()
        offloaded = tmp_path / "offloaded"
        subprocess.run(
            emulation.command(
                "robot",
                [
                    *CLI,
                    "localize",
                    str(small_room),
                    "--frames",
                    frames,
                    "--out",
                    str(offloaded),
                    "--backend",
                    "remote",
                    "--address",
                    address,
                    "--extract-on",
                    "robot",
                ],
            ),
            check=True,
            timeout=600,
        )
        link, throttled = emulation.link_counters(), emulation.throttling()
    finally:
        master.terminate()
        master.wait(timeout=60)
    assert (offloaded / "trajectory.txt").read_bytes() == (
        reference / "trajectory.txt"
    ).read_bytes()
    # The features went over the emulated link (about 40 bytes per feature and frame), and the
    # robot ran out of its budget at times (it computed ORB under a 0.5-core quota).
    frame_count = len(range(small_room_lap, 2 * small_room_lap, 4))
    sent = link.robot_to_cloud.bytes - link_before.robot_to_cloud.bytes
    assert sent > frame_count * 100 * 40
    assert throttled.throttled_periods > throttled_before.throttled_periods
    assert Path(offloaded / "frames.csv").read_text().count("\n") == frame_count + 1
