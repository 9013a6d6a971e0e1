"""``localize --viz``: the commands of docs/viewer.md that record a run."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import urllib.request

from small_run import frames_of
from testing.rrd_rows import read_rows

from cloudvslam.results import read_frame_log
from cloudvslam.viz.recording import EntityLayout

CLI = [sys.executable, "-m", "cloudvslam.cli"]
ROBOT = EntityLayout("robot")


def test_localize_viz_rrd_writes_the_recording_into_the_results(
    small_room, small_room_db, small_room_lap, tmp_path
):
    out = tmp_path / "run"
    frames = frames_of(small_room_lap)
    completed = subprocess.run(
        [
            *CLI,
            "localize",
            small_room,
            "--db",
            small_room_db,
            "--out",
            out,
            "--frames",
            f"{frames.start}:{frames.stop}:{frames.step}",
            "--viz",
            "rrd",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert completed.returncode == 0, completed.stdout + completed.stderr
    assert f"recording in {out / 'recording.rrd'}" in completed.stdout
    rows = read_rows(out / "recording.rrd")
    logged = read_frame_log(out / "frames.csv")
    assert [values["Scalars:scalars"] for _, values in rows[f"/{ROBOT.metric('rounds')}"]] == [
        [result.rounds] for result in logged
    ]
    assert not [path for path in tmp_path.iterdir() if path.name != "run"]  # no staging left


def test_localize_viz_live_serves_the_viewer(small_room, small_room_db, small_room_lap, tmp_path):
    frames = frames_of(small_room_lap)
    process = subprocess.Popen(
        [
            *CLI,
            "localize",
            str(small_room),
            "--db",
            str(small_room_db),
            "--out",
            str(tmp_path / "run"),
            "--frames",
            f"{frames.start}:{frames.stop}:{frames.step}",
            "--viz",
            "live",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        lines = []
        while not any("(Ctrl-C stops)" in line for line in lines):
            line = process.stdout.readline()
            assert line, "".join(lines) + process.stderr.read()
            lines.append(line)
        address = re.search(r"http://127\.0\.0\.1:(\d+)/", lines[-1])
        with urllib.request.urlopen(address.group(0), timeout=30) as response:
            assert response.status == 200
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    assert (tmp_path / "run" / "frames.csv").is_file()
