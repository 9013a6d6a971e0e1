"""The z-up map frame of slam maps: plane fits on synthetic trajectories and floors, the
thresholds that refuse degenerate ones, and a levelled build of the synthetic room."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mapping_helpers import NoTruth, aligned_ate, poses_of

from cloudvslam.building import add_to_database, build_database
from cloudvslam.building.build import describe_database
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import align_poses, invert_pose, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.mapping.level import (
    LevellingError,
    TrajectoryThresholds,
    find_levelling,
    level_by_floor,
    level_by_trajectory,
    levelling_transform,
)

UP = np.array([0.0, 0.0, 1.0])


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    cosine = float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def upright_camera(position: np.ndarray, yaw: float, pitch_deg: float = -6.0) -> np.ndarray:
    """world_from_cam of an optical camera (z forward, y down) in a z-up world, looking along
    ``yaw`` and ``pitch_deg`` below the horizon."""
    pitch = np.radians(pitch_deg)
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, UP)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return pose_from_rt(np.stack([right, down, forward], axis=1), position)


def ellipse_walk(count: int = 40, height_noise_m: float = 0.01, seed: int = 0) -> np.ndarray:
    """(K, 4, 4) cameras at 1.3 m on an ellipse of 3 x 2 m in a z-up world, heading along it."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0.0, 1.5 * np.pi, count)
    poses = []
    for angle in angles:
        position = np.array(
            [1.5 * np.cos(angle), np.sin(angle), 1.3 + rng.normal(0.0, height_noise_m)]
        )
        heading = np.arctan2(np.cos(angle), -1.5 * np.sin(angle))
        poses.append(upright_camera(position, heading))
    return np.array(poses)


def in_first_camera(world_from_cam: np.ndarray) -> np.ndarray:
    """The poses as mapping gives them: in the first camera's optical frame."""
    return np.einsum("ij,njk->nik", invert_pose(world_from_cam[0]), world_from_cam)


def tilted(world_from_cam: np.ndarray, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The poses in an arbitrarily rotated frame, and the world's up in that frame."""
    rotation = rotation_from_quat_xyzw(np.random.default_rng(seed).normal(size=4))
    frame_from_world = pose_from_rt(rotation, [0.4, -2.0, 0.7])
    return np.einsum("ij,njk->nik", frame_from_world, world_from_cam), rotation @ UP


def test_trajectory_recovers_up_of_a_tilted_walk():
    truth = ellipse_walk()
    for seed in range(5):
        poses, up = tilted(truth, seed)
        levelling = level_by_trajectory(poses)
        error = angle_deg(levelling.up_in_mapped, up)
        assert error < 0.5, f"seed {seed}: {error:.3f} deg"
        assert levelling.residual_m == pytest.approx(0.01, rel=0.5)
        assert levelling.quality < 0.05


def test_levelled_frame_is_the_world_turned_about_up_with_the_first_camera_on_x():
    truth = ellipse_walk(height_noise_m=0.0)
    mapped = in_first_camera(truth)
    levelling = level_by_trajectory(mapped)
    levelled = np.einsum("ij,njk->nik", levelling.levelled_from_mapped, mapped)
    # Exactly planar: every camera at z = 0, heights relative to the first one.
    np.testing.assert_allclose(levelled[:, 2, 3], truth[:, 2, 3] - truth[0, 2, 3], atol=1e-9)
    # The first camera above the origin, looking along +x (its pitch kept), y on the left.
    np.testing.assert_allclose(levelled[0, :3, 3], 0.0, atol=1e-9)
    forward = levelled[0, :3, 2]
    assert abs(forward[1]) < 1e-9 and forward[0] > 0
    assert np.degrees(np.arcsin(forward[2])) == pytest.approx(-6.0, abs=1e-6)
    # Levelled = world turned about z (and moved): the cameras' image-up is as in the world.
    np.testing.assert_allclose(-levelled[:, :3, 1] @ UP, -truth[:, :3, 1] @ UP, atol=1e-9)


def test_the_sign_of_up_follows_the_cameras_image_up():
    truth = ellipse_walk()
    upside_down = pose_from_rt(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # world turned 180 deg
    poses = np.einsum("ij,njk->nik", upside_down, truth)
    assert angle_deg(level_by_trajectory(poses).up_in_mapped, upside_down[:3, :3] @ UP) < 0.5


def test_a_camera_looking_straight_down_takes_its_heading_from_the_image_top():
    looking_down = pose_from_rt(
        np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]), [1.0, 2.0, 3.0]
    )
    transform = levelling_transform(looking_down, UP, 0.5)
    levelled = transform @ looking_down
    np.testing.assert_allclose(levelled[:3, 3], [0.0, 0.0, 0.5], atol=1e-12)
    np.testing.assert_allclose(-levelled[:3, 1], [1.0, 0.0, 0.0], atol=1e-12)


def test_a_straight_line_is_refused():
    poses = np.array([upright_camera(np.array([0.2 * i, 0.0, 1.3]), 0.0) for i in range(20)])
    with pytest.raises(LevellingError, match="is a line"):
        level_by_trajectory(poses)


def test_too_few_keyframes_are_refused():
    with pytest.raises(LevellingError, match="at least 5 keyframes"):
        level_by_trajectory(ellipse_walk(count=4))


def planar_cloud(flatness: float, spread_m: float = 1.0, count: int = 30) -> np.ndarray:
    """(count, 3) centred points whose singular values are exactly spread_m * sqrt(count) *
    (2, 1, flatness), with x, y, z as the principal axes: the second singular value gives the
    spread, the third over the second the flatness."""
    random = np.random.default_rng(3).normal(size=(count, 3))
    basis, _ = np.linalg.qr(random - random.mean(axis=0))  # orthonormal, centred columns
    return basis @ np.diag([2.0, 1.0, flatness]) * spread_m * np.sqrt(count)


def test_the_flatness_threshold():
    limit = TrajectoryThresholds().max_flatness
    for flatness, accepted in ((limit * 0.95, True), (limit * 1.05, False)):
        centres = planar_cloud(flatness) + np.array([0.0, 0.0, 1.3])
        singular = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
        np.testing.assert_allclose(singular[2] / singular[1], flatness, rtol=1e-9)
        poses = np.array([upright_camera(centre, 0.3 * i) for i, centre in enumerate(centres)])
        if accepted:
            levelling = level_by_trajectory(poses)
            assert levelling.quality == pytest.approx(flatness)
            assert angle_deg(levelling.up_in_mapped, UP) < 1e-6
        else:
            with pytest.raises(LevellingError, match="not flat"):
                level_by_trajectory(poses)


def test_the_spread_threshold():
    limit = TrajectoryThresholds().min_spread_m
    for spread, accepted in ((limit * 1.05, True), (limit * 0.95, False)):
        centres = planar_cloud(0.01, spread)
        poses = np.array([upright_camera(centre, 0.0) for centre in centres])
        if accepted:
            assert level_by_trajectory(poses).method == "trajectory"
        else:
            with pytest.raises(LevellingError, match="is a line"):
                level_by_trajectory(poses)


def test_cameras_not_upright_over_the_plane_are_refused():
    # A flat path, every camera rolled by 90 degrees: their image-up lies in the path's plane.
    rolled = upright_camera(np.zeros(3), 0.0) @ pose_from_rt(
        np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.zeros(3)
    )
    poses = np.repeat(rolled[None], 30, axis=0)
    poses[:, :3, 3] = planar_cloud(0.01)
    with pytest.raises(LevellingError, match="did not move along a floor"):
        level_by_trajectory(poses)


def floor_scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Cameras along a straight corridor at 1.3 m, and points: a floor, two walls, a ceiling."""
    rng = np.random.default_rng(seed)
    poses = np.array([upright_camera(np.array([0.3 * i, 0.0, 1.3]), 0.0) for i in range(15)])
    floor = np.column_stack([rng.uniform(0, 5, 3000), rng.uniform(-1, 1, 3000), np.zeros(3000)])
    walls = np.column_stack(
        [rng.uniform(0, 5, 4000), np.repeat([-1.0, 1.0], 2000), rng.uniform(0, 2.5, 4000)]
    )
    ceiling = floor + np.array([0.0, 0.0, 2.5])
    points = np.concatenate([floor, walls, ceiling]) + rng.normal(0.0, 0.005, (10000, 3))
    points[::50] = np.nan  # keypoints without depth
    return poses, points


def test_floor_recovers_up_and_height_where_the_trajectory_is_a_line():
    truth, points_world = floor_scene()
    for seed in range(3):
        poses, up = tilted(truth, seed)
        frame_from_world = tilted(np.eye(4)[None], seed)[0][0]
        points = points_world @ frame_from_world[:3, :3].T + frame_from_world[:3, 3]
        with pytest.raises(LevellingError, match="is a line"):
            level_by_trajectory(poses)
        levelling = level_by_floor(poses, points)
        assert angle_deg(levelling.up_in_mapped, up) < 0.5
        levelled = levelling.levelled_from_mapped @ poses[0]
        np.testing.assert_allclose(levelled[:3, 3], [0.0, 0.0, 1.3], atol=0.01)
        assert levelling.residual_m < 0.01 and levelling.quality > 0.5
        auto = find_levelling("auto", poses, points)
        assert auto.method == "floor" and "is a line" in auto.notes[0]


def test_the_floor_is_the_lowest_plane_not_the_largest():
    poses, points = floor_scene()
    rng = np.random.default_rng(5)
    # A table 0.75 m high holding twice the floor's points, and a few points of noise.
    table = np.column_stack(
        [rng.uniform(1, 4, 6000), rng.uniform(-0.8, 0.8, 6000), np.full(6000, 0.75)]
    )
    levelling = level_by_floor(poses, np.concatenate([points, table]))
    assert angle_deg(levelling.up_in_mapped, UP) < 0.5
    assert (levelling.levelled_from_mapped @ poses[0])[2, 3] == pytest.approx(1.3, abs=0.01)


def test_no_floor_is_refused_and_auto_keeps_the_frame():
    poses, points = floor_scene()
    above = points[points[:, 2] > 1.0]
    with pytest.raises(LevellingError, match="no floor"):
        level_by_floor(poses, above)
    kept = find_levelling("auto", poses, above)
    assert kept.method == "none" and len(kept.notes) == 2
    np.testing.assert_array_equal(kept.levelled_from_mapped, np.eye(4))
    with pytest.raises(ConfigError, match="unknown"):
        find_levelling("gravity", poses, points)


@pytest.fixture(scope="module")
def levelled_room(small_room, small_room_lap, tmp_path_factory):
    """The first lap of the small room mapped without ground truth, levelled (by default).

    A whole lap: its loop closes, and the map's drift stays well under a degree (half a lap
    measured 1.3 deg of tilt, of which 0.3 are the wobbling path's own).
    """
    path = tmp_path_factory.mktemp("levelled") / "map.db"
    summary = build_database(
        NoTruth(open_dataset(small_room)),
        path,
        selection=FrameSelection(0, small_room_lap),
        poses="slam",
    )
    return path, summary


def test_a_slam_map_of_the_room_is_levelled_to_the_worlds_up(small_room, levelled_room):
    path, summary = levelled_room
    assert summary.levelling.method == "trajectory"
    truth = poses_of(open_dataset(small_room), summary.mapping)
    with LandmarkDatabase(path) as database:
        _, stored = database.poses()
        first = next(iter(database.iter_landmarks()))
    np.testing.assert_allclose(stored, summary.mapping.world_from_cam, atol=1e-6)
    # truth_from_levelled on whole poses; a z-up map turns about the world's z only.
    alignment = align_poses(stored, truth)
    tilt = angle_deg(alignment[:3, :3] @ UP, UP)
    print(f"levelled room: z axis {tilt:.3f} deg from the world's up")
    assert tilt < 1.0
    # The recorded up is the levelled z axis seen from the mapped frame.
    np.testing.assert_allclose(
        summary.levelling.levelled_from_mapped[2, :3], summary.levelling.up_in_mapped, atol=1e-12
    )
    # The first camera above the origin, heading along +x; the points moved with the poses.
    np.testing.assert_allclose(stored[0, :3, 3], 0.0, atol=1e-6)
    assert abs(stored[0, 1, 2]) < 1e-6 and stored[0, 0, 2] > 0
    valid = np.isfinite(first.points_world[:, 0])
    truth_first = truth[0] @ invert_pose(stored[0])
    heights = (first.points_world[valid] @ truth_first[:3, :3].T + truth_first[:3, 3])[:, 2]
    assert heights.min() > -0.05  # nothing below the synthetic floor at z = 0


def test_the_map_frame_is_recorded_and_shown_by_db_info(levelled_room):
    from typer.testing import CliRunner

    from cloudvslam.cli import app

    path, summary = levelled_room
    with LandmarkDatabase(path) as database:
        recorded = json.loads(database.metadata["map_frame"])
    assert recorded["frame"] == "levelled" and recorded["method"] == "trajectory"
    assert recorded["requested"] == "auto"
    np.testing.assert_allclose(
        recorded["levelled_from_mapped"], summary.levelling.levelled_from_mapped, atol=1e-8
    )
    np.testing.assert_allclose(recorded["up_in_mapped"], summary.levelling.up_in_mapped, atol=1e-8)
    assert recorded["residual_m"] == pytest.approx(summary.levelling.residual_m, abs=1e-6)
    assert describe_database(path).map_frame == recorded
    result = CliRunner().invoke(app, ["db", "info", str(path)])
    assert result.exit_code == 0, result.output
    assert "levelled by trajectory" in result.output


def test_db_add_keeps_the_levelled_frame(small_room, small_room_lap, levelled_room, tmp_path):
    import shutil

    dataset = open_dataset(small_room)
    path = tmp_path / "map.db"
    shutil.copy(levelled_room[0], path)
    first = levelled_room[1].mapping
    _, alignment = aligned_ate(first.world_from_cam[:, :3, 3], poses_of(dataset, first)[:, :3, 3])
    with LandmarkDatabase(path) as database:
        before = database.metadata["map_frame"]
    added = add_to_database(
        NoTruth(dataset), path, FrameSelection(small_room_lap, small_room_lap + 30), poses="slam"
    )
    with LandmarkDatabase(path) as database:
        assert database.metadata["map_frame"] == before
    assert added.levelling is None
    # The added keyframes are where the first map's alignment expects them: not levelled again.
    placed = added.mapping.world_from_cam[:, :3, 3] @ alignment[:3, :3].T + alignment[:3, 3]
    residual = np.linalg.norm(placed - poses_of(dataset, added.mapping)[:, :3, 3], axis=1)
    assert np.sqrt(np.mean(residual**2)) < 0.03


def test_ground_truth_maps_keep_the_dataset_world(small_room_db, small_room, tmp_path):
    info = describe_database(small_room_db)
    assert info.map_frame == {"frame": "dataset", "method": "none", "poses": "gt"}
    with pytest.raises(ConfigError, match="keeps the dataset's world"):
        build_database(open_dataset(small_room), tmp_path / "map.db", level="trajectory")
    with pytest.raises(ConfigError, match="unknown"):
        build_database(open_dataset(small_room), tmp_path / "map.db", level="gravity")
    assert not (tmp_path / "map.db").exists()


def test_build_db_takes_the_level_option(small_room, tmp_path):
    from typer.testing import CliRunner

    from cloudvslam.cli import app

    out = tmp_path / "map.db"
    arguments = ["build-db", str(small_room), "-o", str(out), "--frames", "0:30"]
    result = CliRunner().invoke(app, [*arguments, "--poses", "slam", "--level", "none"])
    assert result.exit_code == 0, result.output
    assert "map frame: the first keyframe's optical frame" in result.output
    recorded = describe_database(out).map_frame
    assert recorded["method"] == recorded["requested"] == "none"
    np.testing.assert_array_equal(recorded["levelled_from_mapped"], np.eye(4))
    result = CliRunner().invoke(app, [*arguments, "--poses", "gt", "--level", "floor", "--force"])
    assert isinstance(result.exception, ConfigError)
