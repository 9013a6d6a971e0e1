"""The query lap's settable offset: the default walk unchanged, the offset and turn as asked,
validation, synth.json with and without the settings, the command's options, and room to
walk."""

import dataclasses
import json
from dataclasses import replace

import numpy as np
import pytest
import typer.main
from typer.testing import CliRunner

from cloudvslam.cli import app
from cloudvslam.datasets import open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.synth import (
    SynthSettings,
    make_scene,
    make_trajectory,
    read_synth_settings,
    synthesize,
)

LAP_FRAMES = 360  # the default room: 12 s laps at 30 Hz
BLENDED = 60  # the offset blends in over the first 15 % of a lap: 54 frames
# Poses of the default walks, computed before the offsets became settings (with the constants
# LAP_OFFSET = (0.15, 0.03, 3.0)): frame, camera centre, optical axis (world_from_cam[:3, 2]).
ROOM_POSES = [
    (
        0,
        [2.4, 1.3, 1.340000267280215],
        [0.9914874402962981, -0.11100258761519544, -0.06805204829706017],
    ),
    (
        180,
        [3.600000000000003, 2.7, 1.3563876365150294],
        [-0.9830557528982626, 0.13737128837856613, -0.12136933641922505],
    ),
    (
        365,
        [2.49323048108608, 1.3036121946234682, 1.3409975402955265],
        [0.9920489692739058, -0.0441648477619764, -0.11784866899860372],
    ),
    (
        540,
        [3.581889177522437, 2.5510973535856865, 1.371334243983389],
        [-0.9932779437346071, 0.09041696653325551, -0.07227515930992282],
    ),
    (
        719,
        [2.4015724055408234, 1.4487965841403816, 1.3873530047129587],
        [0.9881116266134065, -0.06374866472055188, -0.13989825266154848],
    ),
]
# The corridor at 10 Hz, 3 laps: within the blends of lap 2 (to the left) and lap 3 (right).
CORRIDOR_POSES = [
    (
        496,
        [3.80576468914015, 1.0942965397266098, 1.360093871909327],
        [0.9965252898781835, -0.009868164074139782, -0.0827040867854074],
    ),
    (
        952,
        [3.8115293782803077, 0.9606714382579793, 1.3432020578411519],
        [0.9946998843337488, 0.026714751531282777, -0.09928978878539767],
    ),
    (
        1367,
        [1.752487646128224, 0.8511044634241708, 1.3141057030417904],
        [0.9846797579486821, -0.10262802822307746, -0.14097255800037156],
    ),
]
TINY = SynthSettings.at_size(16, 12, fps=2.0, lap_seconds=1.0, pixels_per_metre=20.0)


@pytest.mark.parametrize(
    ("settings", "expected"),
    [
        (SynthSettings(), ROOM_POSES),
        (SynthSettings(scene="corridor", laps=3, fps=10.0), CORRIDOR_POSES),
    ],
)
def test_the_default_walk_is_the_walk_of_before_the_settings(settings, expected):
    """Every existing synthetic dataset keeps its ground truth (and so its images)."""
    trajectory = make_trajectory(settings, make_scene(settings))
    for index, centre, axis in expected:
        np.testing.assert_allclose(trajectory.world_from_cam[index][:3, 3], centre, atol=1e-9)
        np.testing.assert_allclose(trajectory.world_from_cam[index][:3, 2], axis, atol=1e-9)


def headings_deg(world_from_cam: np.ndarray) -> np.ndarray:
    """Yaw of each optical axis in the horizontal plane (roll does not move the axis)."""
    return np.degrees(np.arctan2(world_from_cam[:, 1, 2], world_from_cam[:, 0, 2]))


def wrapped(degrees: np.ndarray) -> np.ndarray:
    return (degrees + 180.0) % 360.0 - 180.0


def test_the_query_laps_run_half_a_metre_beside_the_mapping_lap_turned_20_degrees():
    settings = SynthSettings(query_lateral_m=0.5, query_yaw_deg=20.0, laps=3)
    trajectory = make_trajectory(settings, make_scene(settings))
    positions = trajectory.world_from_cam[:, :3, 3]
    assert trajectory.lap_start_indices == (0, LAP_FRAMES, 2 * LAP_FRAMES)
    # Left of the walking direction of the mapping lap, from its own positions.
    walking = np.gradient(positions[:LAP_FRAMES, :2], axis=0)
    walking /= np.linalg.norm(walking, axis=1, keepdims=True)
    left = np.stack([-walking[:, 1], walking[:, 0]], axis=1)[BLENDED:]
    mapping = slice(BLENDED, LAP_FRAMES)
    for lap, side in ((1, 1.0), (2, -1.0)):  # lap 2 to the left, lap 3 to the right
        query = slice(lap * LAP_FRAMES + BLENDED, (lap + 1) * LAP_FRAMES)
        sideways = positions[query, :2] - positions[mapping, :2]
        np.testing.assert_allclose(np.linalg.norm(sideways, axis=1), 0.5, atol=1e-9)
        assert np.all(side * np.einsum("ij,ij->i", sideways, left) > 0.49)
        # Turned by 20 degrees, give or take both laps' wobble (at most 4 degrees each).
        turn = wrapped(headings_deg(trajectory.world_from_cam[query]))
        turn = wrapped(turn - headings_deg(trajectory.world_from_cam[mapping]))
        assert np.all(np.abs(turn - 20.0 * side) < 8.5)
        assert abs(turn.mean() - 20.0 * side) < 1.5


def test_the_turn_is_exactly_the_setting_against_an_unturned_lap():
    turned = SynthSettings(query_lateral_m=0.5, query_yaw_deg=20.0)
    straight = replace(turned, query_yaw_deg=0.0)
    scene = make_scene(turned)
    poses = make_trajectory(turned, scene).world_from_cam
    reference = make_trajectory(straight, scene).world_from_cam
    np.testing.assert_array_equal(poses[:LAP_FRAMES], reference[:LAP_FRAMES])  # the map
    query = slice(LAP_FRAMES + BLENDED, 2 * LAP_FRAMES)
    turn = wrapped(headings_deg(poses[query]) - headings_deg(reference[query]))
    np.testing.assert_allclose(turn, 20.0, atol=1e-9)
    np.testing.assert_allclose(poses[query, :3, 3], reference[query, :3, 3], atol=1e-12)


def point_to_rectangle_m(points: np.ndarray, rectangle) -> np.ndarray:
    """(N,) distances of (N, 3) points to a rectangle of the scene."""
    offsets = points - rectangle.origin
    along_u = np.clip(offsets @ rectangle.axis_u, 0.0, rectangle.size_u)
    along_v = np.clip(offsets @ rectangle.axis_v, 0.0, rectangle.size_v)
    closest = rectangle.origin + along_u[:, None] * rectangle.axis_u
    closest = closest + along_v[:, None] * rectangle.axis_v
    return np.linalg.norm(points - closest, axis=1)


@pytest.mark.parametrize("lateral_m", [0.25, 0.5, 1.0, -0.25, -0.5])
def test_the_rooms_query_lap_keeps_clear_of_walls_and_furniture(lateral_m):
    """bench_viewpoint's laps (to the left, into the loop) stay well inside the room; to the
    right (towards the walls) 0.5 m still clears the furniture, 1.0 m would not."""
    settings = SynthSettings(query_lateral_m=lateral_m, query_yaw_deg=30.0, fps=10.0)
    scene = make_scene(settings)
    trajectory = make_trajectory(settings, scene)
    centres = trajectory.world_from_cam[trajectory.lap_start_indices[1] :, :3, 3]
    clearance = min(
        point_to_rectangle_m(centres, rectangle).min() for rectangle in scene.rectangles
    )
    assert clearance > (1.0 if lateral_m > 0 else 0.3)
    assert np.all((centres[:, :2] > 0.0) & (centres[:, :2] < (6.0, 4.0)))


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"query_lateral_m": 1.6}, "query_lateral_m"),
        ({"query_lateral_m": -1.51}, "query_lateral_m"),
        ({"query_lateral_m": float("nan")}, "query_lateral_m"),
        ({"query_lateral_m": True}, "query_lateral_m"),
        ({"query_lateral_m": "0.5"}, "query_lateral_m"),
        ({"query_yaw_deg": 61.0}, "query_yaw_deg"),
        ({"query_yaw_deg": -90}, "query_yaw_deg"),
        ({"query_yaw_deg": float("inf")}, "query_yaw_deg"),
        ({"query_yaw_deg": False}, "query_yaw_deg"),
        ({"query_yaw_deg": None}, "query_yaw_deg"),
    ],
)
def test_bad_query_offsets_raise_one_config_error_naming_the_setting(change, named):
    with pytest.raises(ConfigError, match=named) as raised:
        SynthSettings(**change)
    assert "\n" not in str(raised.value)


def test_the_ranges_ends_and_integers_are_accepted():
    for lateral, yaw in ((1.5, 60.0), (-1.5, -60.0), (0, 0), (1, -20)):
        settings = SynthSettings(query_lateral_m=lateral, query_yaw_deg=yaw)
        assert (settings.query_lateral_m, settings.query_yaw_deg) == (lateral, yaw)


def test_the_offsets_are_saved_and_a_synth_json_from_before_them_reads_with_the_defaults(
    tmp_path,
):
    settings = replace(TINY, query_lateral_m=-0.4, query_yaw_deg=12.5)
    synthesize(tmp_path, settings, workers=1)
    saved = json.loads((tmp_path / "synth.json").read_text())
    assert saved["settings"]["query_lateral_m"] == -0.4
    assert saved["settings"]["query_yaw_deg"] == 12.5
    assert read_synth_settings(tmp_path) == settings
    truth = make_trajectory(settings, make_scene(settings)).world_from_cam
    dataset = open_dataset(tmp_path)
    np.testing.assert_allclose(dataset.ground_truth(3), truth[3], atol=1e-6)

    for name in ("query_lateral_m", "query_yaw_deg"):  # as synth.json was written before
        del saved["settings"][name]
    (tmp_path / "synth.json").write_text(json.dumps(saved))
    assert read_synth_settings(tmp_path) == TINY
    assert (TINY.query_lateral_m, TINY.query_yaw_deg) == (0.15, 3.0)


def test_the_synth_command_takes_the_offsets_with_the_settings_defaults(tmp_path):
    command = typer.main.get_command(app).commands["synth"]
    defaults = {parameter.name: parameter.default for parameter in command.params}
    fields = {field.name: field.default for field in dataclasses.fields(SynthSettings)}
    for name in ("query_lateral_m", "query_yaw_deg"):
        assert defaults[name] == fields[name]
    runner = CliRunner()
    shown = runner.invoke(app, ["synth", "--help"], terminal_width=200)
    assert shown.exit_code == 0
    assert "--query-lateral-m" in shown.output and "--query-yaw-deg" in shown.output
    assert "0.15" in shown.output and "3.0" in shown.output

    out = tmp_path / "offset"
    arguments = ["synth", str(out), "--width", "16", "--height", "12", "--fps", "2"]
    arguments += ["--lap-seconds", "1", "--query-lateral-m", "-0.4", "--query-yaw-deg", "12"]
    done = runner.invoke(app, arguments)
    assert done.exit_code == 0, done.output
    written = read_synth_settings(out)
    assert (written.query_lateral_m, written.query_yaw_deg) == (-0.4, 12.0)
    refused = runner.invoke(app, [*arguments[:-1], "75", "--force"])
    assert isinstance(refused.exception, ConfigError)  # `main` makes it one line, exit 1
    assert "query_yaw_deg" in str(refused.exception)
