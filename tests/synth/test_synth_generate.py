"""synthesize: determinism, the written TUM sequence, ground-truth consistency, bad settings."""

import dataclasses
import hashlib
import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import typer.main

from cloudvslam.cli import app
from cloudvslam.datasets import open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.synth import (
    SynthSettings,
    make_scene,
    make_trajectory,
    read_synth_info,
    read_synth_settings,
    synthesize,
)
from cloudvslam.synth.generate import render_frame

# Small and short: 160 x 120 (the 640 x 480 camera scaled by 1/4), 1 s laps at 12 Hz.
SMALL = SynthSettings(
    width=160,
    height=120,
    fx=131.25,
    fy=131.25,
    cx=79.625,
    cy=59.625,
    fps=12.0,
    lap_seconds=1.0,
    pixels_per_metre=100.0,
)


def folder_bytes(folder: Path) -> dict[str, str]:
    """Each file's SHA-256 by its path: equal digests are equal bytes, and a failed
    comparison prints names and digests (pytest's diff of megabytes of image bytes takes
    hours)."""
    return {
        str(path.relative_to(folder)): hashlib.sha256(path.read_bytes()).hexdigest()
        for path in sorted(folder.rglob("*"))
        if path.is_file()
    }


def test_same_settings_give_identical_files_and_another_seed_other_images(tmp_path):
    first = synthesize(tmp_path / "a", SMALL, workers=1)
    synthesize(tmp_path / "b", SMALL, workers=1)
    synthesize(tmp_path / "c", replace(SMALL, seed=1), workers=1)
    files_a, files_b = folder_bytes(tmp_path / "a"), folder_bytes(tmp_path / "b")
    files_c = folder_bytes(tmp_path / "c")
    assert files_a == files_b
    assert first.frames == 24 and len([name for name in files_a if name.startswith("rgb/")]) == 24
    images = [name for name in files_a if name.startswith("rgb/")]
    assert all(files_a[name] != files_c[name] for name in images)


def test_worker_processes_write_the_same_bytes(tmp_path):
    synthesize(tmp_path / "one", SMALL, workers=1)
    synthesize(tmp_path / "two", SMALL, workers=2)
    assert folder_bytes(tmp_path / "one") == folder_bytes(tmp_path / "two")


def test_sequence_reads_back_with_camera_ground_truth_and_depth(tmp_path):
    calls = []
    summary = synthesize(tmp_path, SMALL, lambda done, total: calls.append((done, total)))
    dataset = open_dataset(tmp_path)
    trajectory = make_trajectory(SMALL, make_scene(SMALL))

    assert dataset.format_name == "tum"
    assert dataset.camera == SMALL.camera
    assert len(dataset) == summary.frames == len(trajectory) == 24
    assert dataset.has_depth
    assert calls[-1] == (24, 24) and [done for done, _ in calls] == sorted(
        done for done, _ in calls
    )
    for index in (0, 7, 23):
        frame = dataset.load_frame(index)
        assert frame.timestamp_ns == trajectory.timestamps_ns[index] == round(index * 1e9 / 12)
        np.testing.assert_allclose(
            frame.world_from_cam, trajectory.world_from_cam[index], atol=1e-8
        )
        assert frame.color_bgr.shape == (120, 160, 3)
        # Depth of a room: every pixel hits a surface between 0.5 m and 7.3 m (the diagonal).
        assert np.all(np.isfinite(frame.depth_m))
        assert frame.depth_m.min() > 0.5 and frame.depth_m.max() < 7.3

    info = read_synth_info(tmp_path)
    assert info == summary
    assert info.lap_start_indices == (0, 12)
    assert read_synth_settings(tmp_path) == SMALL
    assert json.loads((tmp_path / "synth.json").read_text())["settings"]["scene"] == "room"
    assert read_synth_info(tmp_path / "rgb") is None


def test_depth_and_poses_agree_between_the_laps(tmp_path):
    # Back-project pixels of a lap-1 frame with its depth and pose, project them into the
    # nearest lap-2 frame: where that frame sees the same point (equal depth), colours agree.
    synthesize(tmp_path, SMALL)
    dataset = open_dataset(tmp_path)
    camera = dataset.camera
    positions = np.array([dataset.ground_truth(i)[:3, 3] for i in range(len(dataset))])
    a = 4
    b = 12 + int(np.argmin(np.linalg.norm(positions[12:] - positions[a], axis=1)))
    frame_a, frame_b = dataset.load_frame(a), dataset.load_frame(b)
    assert 0.05 < np.linalg.norm(positions[a] - positions[b]) < 0.3  # not the same view

    v, u = np.mgrid[4 : camera.height - 4 : 3, 4 : camera.width - 4 : 3].reshape(2, -1)
    z = frame_a.depth_m[v, u].astype(np.float64)
    points_a = np.stack([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z], 1)
    b_from_a = np.linalg.inv(frame_b.world_from_cam) @ frame_a.world_from_cam
    points_b = points_a @ b_from_a[:3, :3].T + b_from_a[:3, 3]
    u_b = np.rint(camera.fx * points_b[:, 0] / points_b[:, 2] + camera.cx).astype(int)
    v_b = np.rint(camera.fy * points_b[:, 1] / points_b[:, 2] + camera.cy).astype(int)
    inside = (u_b >= 0) & (u_b < camera.width) & (v_b >= 0) & (v_b < camera.height)
    u, v, u_b, v_b, points_b = u[inside], v[inside], u_b[inside], v_b[inside], points_b[inside]
    seen = np.abs(frame_b.depth_m[v_b, u_b] - points_b[:, 2]) < 0.02 * points_b[:, 2]
    assert seen.mean() > 0.8

    colours_a = frame_a.color_bgr[v[seen], u[seen]].astype(float)
    colours_b = frame_b.color_bgr[v_b[seen], u_b[seen]].astype(float)
    difference = np.median(np.abs(colours_a - colours_b).mean(axis=1))
    shuffled = np.median(np.abs(colours_a - np.roll(colours_b, 37, axis=0)).mean(axis=1))
    assert difference < 15.0
    assert shuffled > 3 * difference


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"scene": "castle"}, "scene"),
        ({"width": 0}, "width"),
        ({"height": -4}, "height"),
        ({"fx": 0.0}, "fx"),
        ({"fps": -30.0}, "fps"),
        ({"laps": 0}, "laps"),
        ({"lap_seconds": 0.0}, "lap_seconds"),
        ({"size": 0}, "size"),
        ({"seed": -1}, "seed"),
        ({"pixels_per_metre": float("nan")}, "pixels_per_metre"),
        ({"width": 64.5}, "width"),
        ({"color_format": "bmp"}, "color_format"),
    ],
)
def test_invalid_settings_raise_config_error_naming_the_setting(change, named):
    with pytest.raises(ConfigError, match=named):
        SynthSettings(**change)


def test_a_folder_of_other_files_is_refused_and_an_earlier_sequence_replaced(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match=r"notes\.txt"):
        synthesize(tmp_path, SMALL)
    (tmp_path / "notes.txt").unlink()
    synthesize(tmp_path, replace(SMALL, fps=6.0))
    summary = synthesize(tmp_path, SMALL)
    assert summary.frames == 24 and len(list((tmp_path / "rgb").iterdir())) == 24
    with pytest.raises(ConfigError, match="workers"):
        synthesize(tmp_path, SMALL, workers=0)


def grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(float)


def test_colour_is_written_as_jpeg_by_default_and_as_lossless_png_on_request(tmp_path):
    """The same frames either way: the PNG holds the rendered pixels exactly; the JPEG
    (quality 95, chroma at half resolution) differs from them, but its grey image (what ORB
    sees) by about one level on average; an earlier sequence's files of the other format are
    removed when it is replaced."""
    lossless = replace(SMALL, color_format="png")
    synthesize(tmp_path / "png", lossless)
    synthesize(tmp_path / "jpg", SMALL)
    assert {path.suffix for path in (tmp_path / "png" / "rgb").iterdir()} == {".png"}
    assert {path.suffix for path in (tmp_path / "jpg" / "rgb").iterdir()} == {".jpg"}
    scene = make_scene(lossless)
    pose = make_trajectory(lossless, scene).world_from_cam[5]
    rendered, _ = render_frame(scene, lossless.camera, pose)
    exact = open_dataset(tmp_path / "png").load_frame(5).color_bgr
    lossy = open_dataset(tmp_path / "jpg").load_frame(5).color_bgr
    assert np.array_equal(exact, rendered)
    grey_error = np.abs(grey(lossy) - grey(rendered))
    assert 0 < grey_error.mean() < 1.5
    synthesize(tmp_path / "png", SMALL)  # replaced: only the JPEGs remain
    assert {path.suffix for path in (tmp_path / "png" / "rgb").iterdir()} == {".jpg"}
    assert read_synth_settings(tmp_path / "png") == SMALL


def test_settings_saved_before_the_colour_format_read_as_png(tmp_path):
    synthesize(tmp_path, replace(SMALL, color_format="png"))
    info = json.loads((tmp_path / "synth.json").read_text())
    del info["settings"]["color_format"]
    (tmp_path / "synth.json").write_text(json.dumps(info))
    assert read_synth_settings(tmp_path) == replace(SMALL, color_format="png")


def test_the_command_keeps_the_field_of_view_at_another_image_size(tmp_path):
    """`cloudvslam synth --width 320 --height 240`: the camera is the default one scaled
    (fx 525 at 640 columns: 262.5; the principal point at the centre), not 640 x 480's
    intrinsics on a smaller image."""
    import subprocess
    import sys

    out = tmp_path / "small"
    arguments = ["synth", str(out), "--width", "320", "--height", "240", "--laps", "1"]
    done = subprocess.run(
        [sys.executable, "-m", "cloudvslam.cli", *arguments, "--fps", "2", "--lap-seconds", "2"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    camera = open_dataset(out).camera
    assert (camera.width, camera.height) == (320, 240)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (262.5, 262.5, 159.5, 119.5)


def test_the_synth_command_takes_its_defaults_from_synth_settings():
    """One home for each default: every option of ``cloudvslam synth`` named like a
    ``SynthSettings`` field defaults to that field's default (its --help shows them)."""
    command = typer.main.get_command(app).commands["synth"]  # type: ignore[attr-defined]
    options = {parameter.name: parameter.default for parameter in command.params}
    fields = {field.name: field.default for field in dataclasses.fields(SynthSettings)}
    shared = set(options) & set(fields)
    assert {"scene", "seed", "laps", "width", "height", "fps", "size", "color_format"} <= shared
    assert {name: options[name] for name in shared} == {name: fields[name] for name in shared}
