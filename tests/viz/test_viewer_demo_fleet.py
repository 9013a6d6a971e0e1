"""``demo --viz`` and ``fleet --viz``: their recordings read back with the Rerun SDK, frame by
frame against each run's frames.csv."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from testing.rrd_rows import frames_and_rounds, read_rows
from typer.testing import CliRunner

from cloudvslam.cli import app
from cloudvslam.errors import ConfigError
from cloudvslam.results import read_frame_log
from cloudvslam.viz.recording import DECODED_IMAGE_SCALE, MAP_LANDMARKS, EntityLayout

# The fleet's robots: (name, frames, camera scale); the second sees through a smaller camera.
ROBOTS = (("alpha", "120:200:16", 1.0), ("beta", "130:190:20", 0.5))


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    """Two laps of 2 s at 10 Hz, 320 x 240: the demo builds its map from the first (40 frames)."""
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings.at_size(320, 240, scene="room", fps=10.0, lap_seconds=2.0, laps=2)
    folder = tmp_path_factory.mktemp("tiny") / "scene"
    synthesize(folder, settings, workers=1)
    return folder


def cloudvslam(*arguments) -> str:
    """The command run in this process (its option parsing, its output)."""
    completed = CliRunner().invoke(app, [str(argument) for argument in arguments])
    assert completed.exit_code == 0, completed.output + repr(completed.exception)
    return completed.output


def test_demo_viz_rrd_records_every_query(tiny_scene, tmp_path):
    out = tmp_path / "demo"
    printed = cloudvslam(
        "demo", "--dataset", tiny_scene, "--out", out, "--backend", "inline", "--no-realtime",
        "--viz", "rrd",
    )  # fmt: skip
    recording = out / "run" / "recording.rrd"
    assert f"recording in {recording}" in re.sub(r"\s*\n\s*", "", printed)
    rows = read_rows(recording)
    logged = read_frame_log(out / "run" / "frames.csv")
    robot = EntityLayout("robot")
    assert len(logged) == 20  # the second lap
    assert frames_and_rounds(rows, robot) == [(row.frame_index, row.rounds) for row in logged]
    assert [at for at, _ in rows[f"/{robot.image}"]] == [row.frame_index for row in logged]
    assert f"/{MAP_LANDMARKS}" in rows  # the demo's map
    assert not [path for path in out.iterdir() if ".viz-" in path.name]  # no staging left


def test_fleet_viz_rrd_has_one_tree_per_robot(small_room, small_room_db, tmp_path):
    robots = tmp_path / "robots.toml"
    robots.write_text(
        "".join(
            f'[[robot]]\nname = "{name}"\ndataset = "{small_room}"\nframes = "{frames}"\n'
            f"scale = {scale}\nrealtime = false\n\n"
            for name, frames, scale in ROBOTS
        )
    )
    out = tmp_path / "fleet"
    printed = cloudvslam(
        "fleet", "--robots", robots, "--db", small_room_db, "--out", out, "--backend", "inline",
        "--viz", "rrd",
    )  # fmt: skip
    assert f"recording in {out / 'recording.rrd'}" in re.sub(r"\s*\n\s*", "", printed)
    rows = read_rows(out / "recording.rrd")
    trees = {entity.split("/")[3] for entity in rows if entity.startswith("/world/robots/")}
    assert trees == {name for name, _, _ in ROBOTS}
    assert len(rows[f"/{MAP_LANDMARKS}"]) == 1  # the map once, for every robot
    for name, _, scale in ROBOTS:
        layout = EntityLayout(name)
        logged = read_frame_log(out / name / "frames.csv")
        assert frames_and_rounds(rows, layout) == [(row.frame_index, row.rounds) for row in logged]
        images = rows[f"/{layout.image}"]
        assert [at for at, _ in images] == [row.frame_index for row in logged]
        # Each robot's images are as its camera sees them (the small camera's are smaller):
        # the dataset's own files as they are, or, resized by the fleet (decoded), at the
        # viewer's scale of decoded images.
        shown = scale * (1.0 if scale == 1.0 else DECODED_IMAGE_SCALE)
        jpeg = np.asarray(images[0][1]["EncodedImage:blob"][0], dtype=np.uint8)
        assert cv2.imdecode(jpeg, cv2.IMREAD_COLOR).shape[:2] == (240 * shown, 320 * shown)


def test_a_fleet_that_fails_leaves_no_recording(small_room, small_room_db, tmp_path):
    robots = tmp_path / "robots.toml"
    robots.write_text(f'[[robot]]\nname = "alpha"\ndataset = "{small_room}"\nframes = "5:5"\n')
    completed = CliRunner().invoke(
        app, ["fleet", "--robots", str(robots), "--db", str(small_room_db), "--out",
              str(tmp_path / "fleet"), "--backend", "inline", "--viz", "rrd"],
    )  # fmt: skip
    assert isinstance(completed.exception, ConfigError)  # cli.main reports it in one line
    assert "select no frame" in str(completed.exception)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["robots.toml"]
