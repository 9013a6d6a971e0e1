"""``cloudvslam view``: the commands of docs/viewer.md on a results folder and a map."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import urllib.request

import pytest
import typer
from testing.rrd_rows import at_frame, read_rows
from typer.testing import CliRunner

from cloudvslam.cli.view import view
from cloudvslam.errors import ConfigError, DatasetError
from cloudvslam.results import read_frame_log
from cloudvslam.viz.recording import MAP_LANDMARKS, EntityLayout

# The command as the CLI will have it (registered here until cli/__init__ registers it).
LAUNCH = (
    "from cloudvslam.cli import app, main\n"
    "from cloudvslam.cli.view import view\n"
    "if all(command.callback is not view for command in app.registered_commands):\n"
    "    app.command()(view)\n"
    "main()\n"
)
CLI = [sys.executable, "-c", LAUNCH]
ROBOT = EntityLayout("robot")


def cloudvslam(*arguments):
    """The command in this process (its argument parsing and output), as the CLI runs it."""
    app = typer.Typer()
    app.command()(view)
    app.command("other")(lambda: None)  # two commands: typer then expects the command's name
    completed = CliRunner().invoke(app, [str(argument) for argument in arguments])
    assert completed.exit_code == 0, completed.output + repr(completed.exception)
    return completed


def test_view_writes_a_run_as_rrd(results_folder, tmp_path):
    out = tmp_path / "run.rrd"
    printed = cloudvslam("view", results_folder, "--out", out)
    assert f"recording written to {out}" in printed.output
    rows = read_rows(out)
    for result in read_frame_log(results_folder / "frames.csv"):
        [rounds] = at_frame(rows, f"/{ROBOT.metric('rounds')}", result.frame_index)
        assert rounds["Scalars:scalars"] == [result.rounds]
        assert len(at_frame(rows, f"/{ROBOT.image}", result.frame_index)) == 1
    # Refused without --force, in one line, before any work; --force replaces a recording
    # only.
    with pytest.raises(ConfigError, match="exists") as refused:
        view(results_folder, web=False, out=out)
    assert "\n" not in str(refused.value)
    precious = tmp_path / "precious.txt"
    precious.write_text("the user's notes\n")
    with pytest.raises(ConfigError, match="not a Rerun recording"):
        view(results_folder, web=False, out=precious, force=True)
    assert precious.read_text() == "the user's notes\n"


def test_view_writes_a_map_as_rrd(small_room_db, tmp_path):
    out = tmp_path / "map.rrd"
    cloudvslam("view", small_room_db, "--out", out)
    rows = read_rows(out)
    assert f"/{MAP_LANDMARKS}" in rows
    assert not any(entity.startswith("/metrics") for entity in rows)


def test_view_refuses_what_it_cannot_show(tmp_path):
    with pytest.raises(DatasetError, match="no such results folder or map"):
        view(tmp_path / "missing", web=False, out=tmp_path / "x.rrd")
    with pytest.raises(ConfigError, match="choose one"):
        view(tmp_path, web=True, out=tmp_path / "x.rrd")
    with pytest.raises(DatasetError, match=r"frames\.csv"):
        view(tmp_path, web=False, out=tmp_path / "x.rrd")


def test_view_web_serves_the_viewer_on_loopback(results_folder):
    process = subprocess.Popen(
        [*CLI, "view", str(results_folder), "--web"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        line = ""
        assert process.stdout is not None
        while "viewer at" not in line:
            line = process.stdout.readline()
            assert line, process.stderr.read() if process.stderr else "no output"
        address = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
        assert address, line
        with urllib.request.urlopen(address.group(0), timeout=30) as response:
            assert response.status == 200
            assert b"<html" in response.read(4096).lower()
    finally:
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=30)
    assert process.returncode == 143  # stopped as the CLI stops on SIGTERM
