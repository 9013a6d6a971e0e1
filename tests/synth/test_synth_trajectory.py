"""The walk: revisits, offsets between laps, timing, height, ground plane, and a clear view."""

from dataclasses import replace

import numpy as np
import pytest

from cloudvslam.synth import SynthSettings, make_scene, make_trajectory, render
from cloudvslam.types import Camera

SMALL_CAMERA = Camera(80, 60, 65.625, 65.625, 39.75, 29.75)


@pytest.mark.parametrize(("scene", "size"), [("room", 1), ("corridor", 1), ("building", 2)])
def test_second_lap_revisits_the_first_lap_offset_a_little(scene, size):
    settings = SynthSettings(scene=scene, size=size)
    trajectory = make_trajectory(settings, make_scene(settings))
    lap_two = trajectory.lap_start_indices[1]
    positions = trajectory.world_from_cam[:, :3, 3]
    first, second = positions[:lap_two], positions[lap_two:]
    nearest = np.array([np.linalg.norm(first - point, axis=1).min() for point in second[::5]])
    assert np.mean(nearest < 0.3) > 0.95
    # ...but not the same views: about 0.15 m to the side once the offset has blended in.
    assert 0.1 < np.median(nearest) < 0.2


def test_timing_speed_and_height_of_the_default_room_walk():
    settings = SynthSettings()
    trajectory = make_trajectory(settings, make_scene(settings))
    assert len(trajectory) == 720 and trajectory.lap_start_indices == (0, 360)
    assert trajectory.timestamps_ns.dtype == np.int64
    assert trajectory.timestamps_ns[0] == 0 and trajectory.timestamps_ns[30] == 1_000_000_000
    positions = trajectory.world_from_cam[:, :3, 3]
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=1) * settings.fps
    assert 0.4 < np.median(speed) < 0.65
    assert np.all((positions[:, 2] > 1.2) & (positions[:, 2] < 1.5))
    rotations = trajectory.world_from_cam[:, :3, :3]
    identities = np.broadcast_to(np.eye(3), rotations.shape)
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), identities, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    later = make_trajectory(replace(settings, start_timestamp_ns=7), make_scene(settings))
    np.testing.assert_array_equal(later.timestamps_ns, trajectory.timestamps_ns + 7)


def test_camera_looks_along_the_walking_direction_and_is_smooth():
    settings = SynthSettings(scene="corridor")
    trajectory = make_trajectory(settings, make_scene(settings))
    positions = trajectory.world_from_cam[:, :3, 3]
    walking = np.diff(positions, axis=0)
    walking /= np.linalg.norm(walking, axis=1, keepdims=True)
    forward = trajectory.world_from_cam[:-1, :3, 2]
    assert np.median(np.einsum("ij,ij->i", walking, forward)) > np.cos(np.radians(10))
    turn = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", forward[1:], forward[:-1]), -1, 1)))
    assert turn.max() < 3.0  # degrees per frame at 30 Hz


@pytest.mark.parametrize(("scene", "size"), [("room", 1), ("corridor", 1), ("building", 1)])
def test_the_walk_is_level_in_the_plane_of_its_two_largest_principal_axes(scene, size):
    settings = SynthSettings(scene=scene, size=size)
    positions = make_trajectory(settings, make_scene(settings)).world_from_cam[:, :3, 3]
    _, spread, axes = np.linalg.svd(positions - positions.mean(axis=0), full_matrices=False)
    assert abs(axes[2, 2]) > 0.99  # the smallest axis is world z (up)
    assert spread[2] < 0.05 * spread[1]


@pytest.mark.parametrize(
    ("scene", "portion"), [("room", 1.0), ("corridor", 1.0), ("building", 0.25)]
)
def test_the_camera_always_sees_textured_surfaces_from_a_distance(scene, portion):
    settings = SynthSettings(scene=scene, pixels_per_metre=50.0)
    scene_ = make_scene(settings)
    trajectory = make_trajectory(settings, scene_)
    # Of the building, a quarter: a row, a room, a turn and the crossing between the blocks.
    stop = int(portion * len(trajectory))
    for pose in trajectory.world_from_cam[: stop : max(1, stop // 30)]:
        color, depth = render(scene_, SMALL_CAMERA, pose)
        assert np.nanmin(depth) > 0.5
        assert np.isnan(depth).mean() < 0.02  # only far down the longest corridors
        assert color.std() > 20
