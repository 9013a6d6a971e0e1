"""The command line end to end on a small synthetic room, and its one-line errors."""

import json
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from cloudvslam.database.schema import SCHEMA_VERSION

CLI = [sys.executable, "-m", "cloudvslam.cli"]


def run(*arguments, expect=0):
    completed = subprocess.run(
        [*CLI, *map(str, arguments)], capture_output=True, text=True, timeout=600
    )
    assert completed.returncode == expect, completed.stdout + completed.stderr
    return completed


def test_build_info_localize_evaluate(small_room, small_room_lap, tmp_path):
    database = tmp_path / "map.db"
    built = run("build-db", small_room, "--out", database, "--frames", f"0:{small_room_lap}")
    assert "wrote 24 landmarks" in built.stdout
    info = json.loads(run("db", "info", database, "--json").stdout)
    assert (
        info["landmarks"] == 24
        and info["schema_version"] == str(SCHEMA_VERSION)
        and info["vocabulary_words"] > 0
    )
    run("build-db", small_room, "--out", database, expect=1)  # refuses to overwrite

    out = tmp_path / "run"
    localized = run(
        "localize", small_room, "--db", database, "--out", out, "--frames", f"{small_room_lap}::3"
    )
    assert "within 10cm, 10deg" in localized.stdout
    for name in ("trajectory.txt", "frames.csv", "metrics.json", "config.json", "trajectory.png"):
        assert (out / name).is_file(), name
    metrics = json.loads((out / "metrics.json").read_text())["evaluation"]
    assert metrics["queries"] == len(range(small_room_lap, 2 * small_room_lap, 3))
    assert metrics["success_of_queries"]["10cm_10deg"] > 0.9
    assert json.loads((out / "config.json").read_text())["run"]["backend"]["backend"] == "inline"
    # The config a run writes loads back as --config, and gives the same run.
    replayed = tmp_path / "replayed"
    run(
        "localize",
        small_room,
        "--db",
        database,
        "--out",
        replayed,
        "--frames",
        f"{small_room_lap}::3",
        "--config",
        out / "config.json",
    )
    assert (replayed / "trajectory.txt").read_bytes() == (out / "trajectory.txt").read_bytes()
    # One rule for every command that writes: an existing results folder needs --force.
    refused = run("localize", small_room, "--db", database, "--out", out, expect=1)
    assert "pass --force" in refused.stderr

    evaluated = run("evaluate", out, "--gt", small_room, "--json", tmp_path / "metrics.json")
    again = json.loads((tmp_path / "metrics.json").read_text())
    assert again["success_of_queries"] == metrics["success_of_queries"]
    assert "ATE RMSE" in evaluated.stdout
    # A bare TUM trajectory against the ground-truth file works too.
    run("evaluate", out / "trajectory.txt", "--gt", small_room / "groundtruth.txt")


def test_landmark_pose_mode_and_the_paper_output(
    small_room_db, small_room, small_room_lap, tmp_path
):
    out = tmp_path / "landmark"
    run(
        "localize",
        small_room,
        "--db",
        small_room_db,
        "--out",
        out,
        "--frames",
        f"{small_room_lap}::6",
        "--pose",
        "landmark",
    )
    log = (out / "frames.csv").read_text()
    assert ",landmark," in log and ",pnp," not in log


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (
            ["build-db", "/no/such/folder", "--out", "x.db"],
            "/no/such/folder: no such file or folder",
        ),
        (["db", "info", "/no/such.db"], "no such database file"),
        (["localize", ".", "--db", "missing.db", "--out", "o"], "not a known dataset layout"),
        (["build-db", ".", "--out", "x.db", "--frames", "1:2:0"], "--frames"),
    ],
)
def test_bad_input_is_one_clear_line(arguments, message, tmp_path):
    completed = subprocess.run(
        [*CLI, *arguments], capture_output=True, text=True, cwd=tmp_path, timeout=120
    )
    assert completed.returncode == 1
    assert message in completed.stderr
    assert "Traceback" not in completed.stderr


def test_corrupt_and_old_databases_are_refused(small_room, small_room_db, tmp_path):
    corrupt = tmp_path / "corrupt.db"
    corrupt.write_bytes(small_room_db.read_bytes()[:4096] + b"\xff" * 4096)
    completed = run("localize", small_room, "--db", corrupt, "--out", tmp_path / "o", expect=1)
    assert "corrupt.db" in completed.stderr and "Traceback" not in completed.stderr
    old = tmp_path / "old.db"
    shutil.copy(small_room_db, old)
    with sqlite3.connect(old) as connection:
        connection.execute("UPDATE metadata SET value = '1' WHERE key = 'schema_version'")
    completed = run("db", "info", old, expect=1)
    assert "schema version 1" in completed.stderr


def test_unreadable_and_featureless_frames_do_not_stop_a_run(
    small_room, small_room_db, small_room_lap, tmp_path
):
    copy = tmp_path / "scene"
    shutil.copytree(small_room, copy)
    frames = [
        line.split()[1]
        for line in (copy / "rgb.txt").read_text().splitlines()
        if not line.startswith("#")
    ]
    broken, black = copy / frames[small_room_lap + 2], copy / frames[small_room_lap + 4]
    broken.write_bytes(b"this is not a png")
    import cv2
    import numpy as np

    cv2.imwrite(str(black), np.zeros((240, 320, 3), np.uint8))
    out = tmp_path / "run"
    run(
        "localize",
        copy,
        "--db",
        small_room_db,
        "--out",
        out,
        "--frames",
        f"{small_room_lap}:{small_room_lap + 10}",
    )
    rows = [line.split(",") for line in (out / "frames.csv").read_text().splitlines()[1:]]
    statuses = [row[2] for row in rows]
    assert statuses[2] == "error" and statuses[4] == "no_features"
    assert statuses.count("ok") >= 7
    assert Path(broken).name in (out / "frames.csv").read_text()  # the message names the file


def test_pnp_needs_depth(small_room, tmp_path):
    colour_only = tmp_path / "colour_only"
    shutil.copytree(small_room, colour_only)
    (colour_only / "depth.txt").unlink()
    database = tmp_path / "no_depth.db"
    run("build-db", colour_only, "--out", database, "--frames", "0:60")
    completed = run(
        "localize",
        colour_only,
        "--db",
        database,
        "--out",
        tmp_path / "o",
        "--pose",
        "pnp",
        expect=1,
    )
    assert "needs landmarks with 3D points" in completed.stderr
    out = tmp_path / "auto"
    run("localize", colour_only, "--db", database, "--out", out, "--frames", "120:150:5")
    assert ",landmark," in (out / "frames.csv").read_text()  # auto falls back to the paper's pose


def test_a_recording_without_ground_truth_is_localized_and_reported(
    small_room, small_room_db, small_room_lap, tmp_path
):
    """A robot's own recording has no ground truth: the run is written and summarized."""
    recording = tmp_path / "recording"
    shutil.copytree(small_room, recording)
    (recording / "groundtruth.txt").unlink()
    out = tmp_path / "run"
    selection = f"{small_room_lap}:{small_room_lap + 12}:3"
    localized = run(
        "localize", recording, "--db", small_room_db, "--out", out, "--frames", selection
    )
    assert "has no ground truth; ok 4" in localized.stdout
    assert "ready in" in localized.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["evaluation"] is None and metrics["run"]["statuses"] == {"ok": 4}
    poses = [line for line in (out / "trajectory.txt").read_text().splitlines() if line[0] != "#"]
    assert len(poses) == 4
