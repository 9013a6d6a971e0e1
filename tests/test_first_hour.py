"""A new user's first hour: whole option names and table values at any terminal width, files
only where the user (or a documented default) said, a map refused for a camera it was not built
from, setup messages that say what to do, a demo summary of one value per cell."""

from __future__ import annotations

import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import typer.main
from rich.console import Console
from typer.testing import CliRunner

from cloudvslam.assembly import CAMERA_FIT_SHARE, camera_offset_px, check_query_camera
from cloudvslam.cli import app
from cloudvslam.errors import ConfigError
from cloudvslam.types import Camera

REPOSITORY = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "cloudvslam.cli"]


def run_cli(*arguments: object, expect: int = 0, columns: int = 200) -> subprocess.CompletedProcess:
    completed = subprocess.run(
        [*CLI, *map(str, arguments)],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, COLUMNS=str(columns)),
    )
    assert completed.returncode == expect, completed.stdout + completed.stderr
    return completed


def commands_with_options() -> list[tuple[list[str], list[str]]]:
    """Every command's path and its long option names (``--depth-camera-info-topic``)."""
    found: list[tuple[list[str], list[str]]] = []

    def walk(command, path: list[str]) -> None:
        names = [
            name
            for parameter in command.params
            if not getattr(parameter, "hidden", False)  # not shown by design
            for name in (*parameter.opts, *parameter.secondary_opts)
            if name.startswith("--")
        ]
        found.append((path, names))
        for name, sub in sorted(getattr(command, "commands", {}).items()):
            walk(sub, [*path, name])

    walk(typer.main.get_command(app), [])
    return found


def missing_names(help_text: str, names: list[str]) -> list[str]:
    """The option names that do not appear whole (cut: ``--relocalization-to…``)."""
    return [
        name for name in names if not re.search(rf"(?<![\w-]){re.escape(name)}(?![\w-])", help_text)
    ]


@pytest.mark.parametrize("columns", [60, 80])
def test_help_shows_every_option_name_whole(columns):
    runner = CliRunner()
    commands = commands_with_options()
    assert {"localize", "db add", "ros2 localize"} <= {" ".join(path) for path, _ in commands}
    cut = {}
    for path, names in commands:
        result = runner.invoke(app, [*path, "--help"], env={"COLUMNS": str(columns)})
        assert result.exit_code == 0, (path, result.output)
        missing = missing_names(result.output, names)
        if missing:
            cut[" ".join(path) or "(top)"] = missing
    assert not cut, cut


@pytest.mark.parametrize("columns", [60, 80])
def test_localize_help_in_a_terminal_of_that_width(columns):
    localize = typer.main.get_command(app).commands["localize"]
    names = [name for parameter in localize.params for name in parameter.opts if "--" in name]
    assert "--depth-camera-info-topic" in names and "--relocalization-top-k" in names
    shown = run_cli("localize", "--help", columns=columns).stdout
    assert not missing_names(shown, names)


def test_cluster_status_table_shows_whole_addresses(monkeypatch):
    from cloudvslam.backends.ray import status as status_module
    from cloudvslam.backends.ray.cli import app as cluster_app

    nodes = [
        status_module.NodeStatus(
            node_id=f"{index:02d}c0ffee0123456789",
            ip=f"127.0.0.{index + 2}",
            alive=True,
            head=index == 0,
            cpus=1.0,
            memory_bytes=2.0 * 2**30,
            object_store_bytes=2**29,
            custom_resources={"cloudvslam_node_127.0.0.2": 1.0},
            workers=1,
        )
        for index in range(2)
    ]
    workers = [
        status_module.WorkerStatus(
            name=f"cloudvslam-run1234abcd-node-{node.ip}",
            run="run1234abcd",
            answered=True,
            node_ip=node.ip,
            threads=1,
            landmarks=34,
            bytes=2**22,
            shared_map=True,
            kernel="native-avx2",
            tasks_served=120,
            task_ms={"p50": 3.25, "p95": 7.5},
            call_ms={"p50": 4.0, "p95": 9.0},
            memory={"rss": 2**28, "uss": 2**27},
        )
        for node in nodes
    ]
    cluster = status_module.ClusterStatus("127.0.0.2:6379", nodes, workers, [])
    monkeypatch.setattr(status_module, "collect_status", lambda address, timeout: cluster)
    result = CliRunner().invoke(cluster_app, ["status"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output
    for value in ("127.0.0.2", "127.0.0.3", "127.0.0.2:6379", "run1234abcd", "native-avx2"):
        assert value in result.output, value


def test_db_info_cuts_no_value_in_a_narrow_terminal(small_room, small_room_db):
    result = CliRunner().invoke(app, ["db", "info", str(small_room_db)], env={"COLUMNS": "60"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output
    values = [line.split("│")[2] for line in result.output.splitlines() if line.count("│") == 3]
    text = " ".join(" ".join(values).split())
    assert "320x240 fx 262.5 fy 262.5 cx 159.5 cy 119.5" in text  # the camera it was built from
    assert f"dataset={small_room}," in "".join(text.split())  # a long path, folded but whole


def test_where_commands_write_is_in_their_help_and_ignored_by_git():
    runner = CliRunner()
    demo = runner.invoke(app, ["demo", "--help"], env={"COLUMNS": "100"}).output
    assert "cloudvslam-demo in the current folder" in " ".join(demo.split())
    for path, beside in ((["build-db"], "map.map.png"), (["db", "add"], "map.add.map.png")):
        text = " ".join(
            runner.invoke(app, [*path, "--help"], env={"COLUMNS": "100"}).output.split()
        )
        assert f"map.db -> {beside}" in text, path
    demo_command = typer.main.get_command(app).commands["demo"]
    default_out = next(p.default for p in demo_command.params if p.name == "out")
    checked = subprocess.run(
        ["git", "check-ignore", f"{default_out}/", "maps/map.map.png", "map.add.map.png"],
        cwd=REPOSITORY,
        capture_output=True,
        text=True,
    )
    assert checked.returncode == 0 and len(checked.stdout.split()) == 3, checked


def invoke(*arguments: object):
    """The command in this process (the CLI's errors come back as ``result.exception``)."""
    return CliRunner().invoke(app, [str(argument) for argument in arguments])


def test_build_db_plot_follows_the_output_rule(small_room, tmp_path):
    database = tmp_path / "map.db"
    build = ("build-db", small_room, "--frames", "0:20", "--poses", "slam", "--out", database)
    beside = tmp_path / "map.map.png"
    beside.write_text("the user's own file")
    refused = invoke(*build)
    assert isinstance(refused.exception, ConfigError)
    assert str(refused.exception) == f"{beside}: exists; pass --force to replace it"
    assert not database.exists() and beside.read_text() == "the user's own file"

    plot = tmp_path / "plots" / "kitchen.png"
    refused = invoke(*build, "--plot", plot)
    assert str(refused.exception) == f"{plot.parent}: no such folder"
    assert not database.exists()

    plot.parent.mkdir()
    built = invoke(*build, "--plot", plot)
    assert built.exit_code == 0, built.output
    assert f"plot: {plot}" in built.output
    assert plot.read_bytes().startswith(b"\x89PNG") and beside.read_text() == "the user's own file"
    assert sorted(p.name for p in plot.parent.iterdir()) == ["kitchen.png"]  # no partial file

    added_beside = tmp_path / "map.add.map.png"
    added_beside.write_text("another file of the user's")
    refused = invoke("db", "add", database, small_room, "--frames", "20:30", "--poses", "slam")
    assert str(refused.exception) == f"{added_beside}: exists; pass --force to replace it"


def test_camera_offset_of_two_pinholes_is_the_focal_ratio_at_the_far_corner():
    query = Camera(320, 240, 262.5, 262.5, 159.5, 119.5)
    reference = Camera(320, 240, 262.5 * 1.1, 262.5 * 1.1, 159.5, 119.5)
    # A pixel u maps to cx + (u - cx) * 1.1: the far corner moves the most.
    corner = float(((319 - 159.5) ** 2 + (239 - 119.5) ** 2) ** 0.5)
    assert camera_offset_px(query, reference) == pytest.approx(corner * 0.1, rel=1e-6)
    assert camera_offset_px(query, query) == pytest.approx(0.0, abs=1e-6)


def test_check_query_camera_names_both_cameras_on_one_line():
    mine = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
    check_query_camera(mine, Camera(640, 480, 526.0, 524.0, 320.0, 240.0), "scene", "map.db")
    with pytest.raises(ConfigError) as other_size:
        check_query_camera(mine, Camera(320, 240, 262.5, 262.5, 159.5, 119.5), "scene", "map.db")
    message = str(other_size.value)
    assert "\n" not in message and "another image size" in message and "--any-camera" in message
    assert "640x480 fx 525.0" in message and "320x240 fx 262.5" in message
    # A lens the map's camera does not have: its corners move by more than the bound.
    lens = Camera(640, 480, 525.0, 525.0, 319.5, 239.5, k1=-0.2, k2=0.1)
    assert camera_offset_px(lens, mine) > CAMERA_FIT_SHARE * 800
    with pytest.raises(ConfigError, match=r"k1 -0\.2 k2 0\.1\).*px away"):
        check_query_camera(lens, mine, "scene", "map.db")


def test_localize_refuses_a_camera_the_map_was_not_built_from(
    small_room, small_room_db, small_room_lap, tmp_path
):
    other = "315.0,315.0,159.5,119.5"  # the room's camera with a 20 % longer focal length
    refused = run_cli(
        "localize", small_room, "--db", small_room_db, "--out", tmp_path / "refused",
        "--intrinsics", other, "--frames", f"{small_room_lap}:{small_room_lap + 6}", expect=1,
    )  # fmt: skip
    lines = [line for line in refused.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, refused.stderr
    assert "fx 315.0" in lines[0] and "fx 262.5" in lines[0] and str(small_room_db) in lines[0]
    assert not (tmp_path / "refused").exists()

    out = tmp_path / "anyway"
    run_cli(
        "localize", small_room, "--db", small_room_db, "--out", out, "--intrinsics", other,
        "--frames", f"{small_room_lap}:{small_room_lap + 6}", "--any-camera",
    )  # fmt: skip
    assert (out / "trajectory.txt").is_file()


def test_the_summary_holds_one_value_per_cell(
    small_room, small_room_db, small_room_lap, tmp_path, monkeypatch
):
    from cloudvslam.cli import run

    out = tmp_path / "run"
    localized = run_cli(
        "localize", small_room, "--db", small_room_db, "--out", out,
        "--frames", f"{small_room_lap}:{small_room_lap + 30}:3",
    )  # fmt: skip
    for name in ("median translation (m)", "median rotation (deg)", "frame pairs"):
        row = next(
            line for line in localized.stdout.splitlines() if f"RPE per frame: {name}" in line
        )
        value = row.split("│")[-2].strip()
        assert re.fullmatch(r"[0-9.]+|-", value), row

    config = json.loads((out / "config.json").read_text())
    buffer = io.StringIO()
    monkeypatch.setattr(run, "console", Console(file=buffer, width=80))
    run.print_demo_settings(config)
    rows = {
        cells[1].strip(): cells[2].strip()
        for line in buffer.getvalue().splitlines()
        if len(cells := line.split("│")) == 4
    }
    assert rows == {
        "backend": config["backend"]["name"],
        "workers": str(config["backend"]["workers"]),
        "pose model": config["run"]["pose_mode"],
        "playback rate": "every frame",
    }


def test_setup_says_what_a_too_old_python_means_and_what_to_do(tmp_path):
    old_python = tmp_path / "python3.9"
    old_python.write_text('#!/bin/sh\n[ "$1" = --version ] && echo "Python 3.9.2"\nexit 1\n')
    old_python.chmod(0o755)
    completed = subprocess.run(
        ["bash", str(REPOSITORY / "scripts" / "setup.sh")],
        env=dict(os.environ, PYTHON=str(old_python)),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert completed.returncode == 1
    message = " ".join(completed.stderr.split())
    assert "needs Python >= 3.11" in message and "Python 3.9.2" in message
    assert "nothing was installed" in message and "PYTHON=python3.11 scripts/setup.sh" in message
    wrong = subprocess.run(
        ["bash", str(REPOSITORY / "scripts" / "setup.sh"), "--tests"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert wrong.returncode == 2
    assert "unknown option --tests; nothing was installed" in wrong.stderr
