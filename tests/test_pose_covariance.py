"""The pose covariance: ROS's PoseWithCovariance convention, checked against Monte Carlo.

Convention: ``(x, y, z, rx, ry, rz)``, the camera centre's error in the world frame and a
rotation vector applied on the left, ``R_true = Exp(d_theta) R_est``.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from testing.pose_inputs import inline_localizer

from cloudvslam.datasets import open_dataset
from cloudvslam.geometry import invert_pose, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.results import (
    COVARIANCE_COLUMNS,
    SIGMA_COLUMNS,
    read_frame_log,
    write_frame_log,
)
from cloudvslam.rgbd_pose import (
    PosePrior,
    back_project,
    depth_sigma_m,
    pose_covariance,
    refine_rgbd,
    world_covariance_from_solver,
    world_pose_error,
)
from cloudvslam.types import Camera, CameraRig, LocalizationResult, PoseSource, Status

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
WORLD_FROM_CAM = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.1, -0.2, 0.05, 1.0])), [0.4, -0.3, 1.2]
)
TRIALS = 300


localizer_for = inline_localizer


def exp_rotation(vector) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(vector, dtype=np.float64).reshape(3, 1))[0]


def random_covariance(rng: np.random.Generator) -> np.ndarray:
    factor = rng.normal(size=(6, 6))
    return factor @ factor.T + 0.1 * np.eye(6)


def assert_spd(covariance: np.ndarray) -> None:
    assert covariance.shape == (6, 6) and covariance.dtype == np.float64
    assert np.all(np.isfinite(covariance))
    np.testing.assert_array_equal(covariance, covariance.T)
    assert np.linalg.eigvalsh(covariance).min() > 0


def synthetic_measurements(rng: np.random.Generator, count: int, pixel_sigma: float):
    """Exact map points of a camera at ``WORLD_FROM_CAM``; keypoints with Gaussian noise of
    ``pixel_sigma`` px and depths with the noise of ``depth_sigma_m``."""
    uv = np.column_stack([rng.uniform(10, 630, count), rng.uniform(10, 470, count)])
    z = rng.uniform(0.8, 4.0, count)
    points_world = back_project(uv, z, CAMERA) @ WORLD_FROM_CAM[:3, :3].T + WORLD_FROM_CAM[:3, 3]
    keypoints_uv = uv + rng.normal(0, pixel_sigma, (count, 2))
    depth = z + rng.normal(0, 1, count) * depth_sigma_m(z)
    depth[rng.random(count) < 0.1] = np.nan  # holes of the depth map
    return points_world, keypoints_uv, depth


def test_a_shift_of_the_truth_by_one_cm_in_world_x_is_a_positive_x_error():
    shifted = WORLD_FROM_CAM.copy()
    shifted[0, 3] += 0.01
    np.testing.assert_allclose(world_pose_error(WORLD_FROM_CAM, shifted), [0.01, 0, 0, 0, 0, 0])
    turned = WORLD_FROM_CAM.copy()
    turned[:3, :3] = exp_rotation([0, 0, 0.01]) @ WORLD_FROM_CAM[:3, :3]  # left, world frame
    np.testing.assert_allclose(
        world_pose_error(WORLD_FROM_CAM, turned), [0, 0, 0, 0, 0, 0.01], atol=1e-12
    )


def test_the_solver_to_world_conversion_matches_finite_differences():
    """The solver steps ``cam_from_world`` on the left (as ``refine_rgbd`` does); the
    world-frame error of each small step, by finite differences, is the conversion's
    Jacobian."""
    cam_from_world = invert_pose(WORLD_FROM_CAM)
    step = 1e-6
    jacobian = np.empty((6, 6))
    for column in range(6):
        delta = np.zeros(6)
        delta[column] = step
        stepped = pose_from_rt(exp_rotation(delta[:3]), delta[3:]) @ cam_from_world
        jacobian[:, column] = world_pose_error(WORLD_FROM_CAM, invert_pose(stepped)) / step
    solver = random_covariance(np.random.default_rng(3))
    expected = jacobian @ solver @ jacobian.T
    np.testing.assert_allclose(
        world_covariance_from_solver(cam_from_world, solver), expected, rtol=1e-4, atol=1e-8
    )


@pytest.mark.parametrize(
    ("depth_weight", "huber"),
    [(1.0, 1e9), (0.0, 1e9), (3.0, 2.0)],
    ids=["rgbd-calibrated", "pnp", "rgbd-default-weights-huber"],
)
def test_monte_carlo_errors_match_the_predicted_covariance(depth_weight, huber):
    """Errors of many noisy estimates, whitened by the predicted covariance, have unit
    covariance and a mean squared Mahalanobis distance of 6 (chi-square, 6 dof: variance 12,
    so the mean of ``TRIALS`` has a standard error of sqrt(12 / TRIALS) = 0.2; 4 of those
    are allowed; an entry of the whitened sample covariance has a standard error of at most
    sqrt(2 / TRIALS) = 0.08, 4.3 of those allowed). Pixel noise 1.5 px against a nominal 1 px:
    the a-posteriori variance factor has to find it. ``depth_weight`` 3 is the default's
    deliberately uncalibrated weighting of the depth rows."""
    rng = np.random.default_rng(11)
    pixel_sigma = 1.5
    cam_from_truth = invert_pose(WORLD_FROM_CAM)
    errors, covariances = [], []
    for _ in range(TRIALS):
        points_world, keypoints_uv, depth = synthetic_measurements(rng, 120, pixel_sigma)
        start = pose_from_rt(exp_rotation(rng.normal(0, 0.01, 3)), rng.normal(0, 0.01, 3))
        arguments = (points_world, keypoints_uv, depth, CAMERA)
        options = {"pixel_sigma": 1.0, "depth_weight": depth_weight, "huber": huber}
        refined = refine_rgbd(
            start @ cam_from_truth, *arguments, iterations=30, tolerance=1e-12, **options
        )
        covariance = pose_covariance(refined.cam_from_world, *arguments, **options)
        assert covariance is not None
        assert_spd(covariance)
        errors.append(world_pose_error(invert_pose(refined.cam_from_world), WORLD_FROM_CAM))
        covariances.append(covariance)
    errors_array = np.array(errors)
    squared = [e @ np.linalg.solve(c, e) for e, c in zip(errors_array, covariances, strict=True)]
    assert abs(np.mean(squared) - 6.0) < 4 * np.sqrt(12 / TRIALS)
    mean_covariance = np.mean(covariances, axis=0)
    whitening = np.linalg.inv(np.linalg.cholesky(mean_covariance))
    whitened = errors_array @ whitening.T
    np.testing.assert_allclose(whitened.T @ whitened / TRIALS, np.eye(6), atol=0.35)


def test_a_prior_adds_its_information():
    rng = np.random.default_rng(5)
    points_world, keypoints_uv, depth = synthetic_measurements(rng, 60, 1.0)
    cam_from_world = invert_pose(WORLD_FROM_CAM)
    arguments = (cam_from_world, points_world, keypoints_uv, depth, CAMERA)
    without = pose_covariance(*arguments)
    prior = PosePrior(cam_from_world, 1e-4, 1e-5)
    with_prior = pose_covariance(*arguments, prior=prior)
    assert without is not None and with_prior is not None
    assert_spd(with_prior)
    # A prior much tighter than the measurement leaves about its own sigmas.
    assert np.all(np.sqrt(np.diag(with_prior))[:3] < 1.01e-4)
    assert np.all(np.sqrt(np.diag(with_prior))[3:] < 1.01e-5)
    assert np.all(np.diag(with_prior) < np.diag(without))


def test_too_few_points_give_no_covariance():
    rng = np.random.default_rng(2)
    points_world, keypoints_uv, depth = synthetic_measurements(rng, 5, 1.0)
    cam_from_world = invert_pose(WORLD_FROM_CAM)
    assert pose_covariance(cam_from_world, points_world, keypoints_uv, depth, CAMERA) is None


# The depth camera 6 cm to the colour camera's left, turned by 2 degrees (test_results' rig).
RIG = CameraRig(
    Camera(320, 240, 262.5, 262.5, 159.5, 119.5),
    Camera(320, 240, 290.0, 290.0, 160.0, 120.0),
    pose_from_rt(
        rotation_from_quat_xyzw(np.array([0.01, -0.012, 0.004, 1.0])), [-0.06, 0.004, 0.01]
    ),
    poses_of="depth",
)


def test_frames_csv_round_trip_in_the_dataset_convention(tmp_path):
    """The log holds the covariance of the dataset's camera (the depth camera here): a
    finite-difference Jacobian of the depth camera's world error against the colour
    camera's gives the expected one."""
    covariance = random_covariance(np.random.default_rng(8)) * 1e-6
    results = [
        LocalizationResult(
            1,
            33_333_333,
            Status.OK,
            world_from_cam=WORLD_FROM_CAM,
            pose_source=PoseSource.RGBD,
            world_covariance=covariance,
        ),
        LocalizationResult(2, 66_666_666, Status.OK, world_from_cam=WORLD_FROM_CAM),
        LocalizationResult(3, 99_999_999, Status.LOST),
    ]
    write_frame_log(tmp_path / "plain.csv", results)
    back = read_frame_log(tmp_path / "plain.csv")
    np.testing.assert_allclose(back[0].world_covariance, covariance, rtol=1e-8)
    assert back[1].world_covariance is None and back[2].world_covariance is None
    header = (tmp_path / "plain.csv").read_text().splitlines()[0].split(",")
    assert header[-27:] == [*SIGMA_COLUMNS, *COVARIANCE_COLUMNS]
    assert header[-27:][:7] == [
        "sigma_x_m",
        "sigma_y_m",
        "sigma_z_m",
        "sigma_rx_rad",
        "sigma_ry_rad",
        "sigma_rz_rad",
        "cov_x_x",
    ]

    step, jacobian = 1e-6, np.empty((6, 6))
    depth_pose = RIG.dataset_pose(WORLD_FROM_CAM)
    for column in range(6):
        moved = WORLD_FROM_CAM.copy()
        moved[:3, 3] += step * np.eye(6)[column, :3]
        moved[:3, :3] = exp_rotation(step * np.eye(6)[column, 3:]) @ moved[:3, :3]
        jacobian[:, column] = world_pose_error(depth_pose, RIG.dataset_pose(moved)) / step
    write_frame_log(tmp_path / "rig.csv", results, RIG)
    logged = read_frame_log(tmp_path / "rig.csv")[0]
    np.testing.assert_allclose(logged.world_from_cam, depth_pose, atol=1e-8)
    np.testing.assert_allclose(
        logged.world_covariance, jacobian @ covariance @ jacobian.T, rtol=1e-4, atol=1e-12
    )
    rows = (tmp_path / "rig.csv").read_text().splitlines()
    sigmas = [float(cell) for cell in rows[1].split(",")[-27:-21]]
    np.testing.assert_allclose(sigmas, np.sqrt(np.diag(logged.world_covariance)), rtol=1e-8)


def test_a_log_without_covariance_columns_still_reads(tmp_path):
    results = [LocalizationResult(1, 33_333_333, Status.OK, world_from_cam=WORLD_FROM_CAM)]
    write_frame_log(tmp_path / "frames.csv", results)
    lines = (tmp_path / "frames.csv").read_text().splitlines()
    old = "\n".join(",".join(line.split(",")[:-27]) for line in lines) + "\n"
    (tmp_path / "old.csv").write_text(old)
    (back,) = read_frame_log(tmp_path / "old.csv")
    assert back.world_covariance is None and back.world_from_cam is not None


def test_localized_frames_carry_their_covariance(small_room, small_room_db, small_room_lap):
    """RGB-D and PnP poses come with a covariance that covers their error; a landmark pose
    has none."""
    dataset = open_dataset(small_room)
    frames = range(small_room_lap + 5, small_room_lap + 9)
    for mode, source in (("rgbd", PoseSource.RGBD), ("pnp", PoseSource.PNP)):
        localizer = localizer_for(small_room_db, pose={"mode": mode})
        for index in frames:
            result = localizer.localize(dataset.load_frame(index, with_depth=True))
            assert result.status is Status.OK and result.pose_source is source
            assert result.world_covariance is not None
            assert_spd(result.world_covariance)
            sigmas = np.sqrt(np.diag(result.world_covariance))
            assert np.all(sigmas[:3] < 0.05) and np.all(sigmas[3:] < np.radians(3))
    landmark = localizer_for(small_room_db, pose={"mode": "landmark"})
    result = landmark.localize(dataset.load_frame(frames[0], with_depth=True))
    assert result.pose_source is PoseSource.LANDMARK and result.world_covariance is None


def test_the_floor_is_added_to_the_information_of_each_source(
    small_room, small_room_db, small_room_lap
):
    """The published covariance is the solve's own plus the map's floor
    (``PoseSettings.rgbd_floor_m`` ..., per source), on the diagonal only."""
    dataset = open_dataset(small_room)
    frame = dataset.load_frame(small_room_lap + 5, with_depth=True)
    no_floor = {"rgbd_floor_m": 0, "rgbd_floor_deg": 0, "pnp_floor_m": 0, "pnp_floor_deg": 0}
    floors = {"rgbd": (0.02, 0.5), "pnp": (0.05, 1.0)}
    for mode, (metres, degrees) in floors.items():
        chosen = {f"{mode}_floor_m": metres, f"{mode}_floor_deg": degrees}
        bare = localizer_for(small_room_db, pose={"mode": mode, **no_floor}).localize(frame)
        floored = localizer_for(small_room_db, pose={"mode": mode, **no_floor, **chosen})
        widened = floored.localize(frame).world_covariance - bare.world_covariance
        expected = np.diag([metres**2] * 3 + [np.radians(degrees) ** 2] * 3)
        np.testing.assert_allclose(widened, expected, rtol=1e-9, atol=1e-15)


def test_without_a_taker_the_covariance_is_not_computed_and_the_pose_is_the_same(
    small_room, small_room_db, small_room_lap
):
    """A ROS node computes the covariance only while its topic has a subscriber
    (``Localizer.covariance_wanted``): without, the same pose and no covariance."""
    frame = open_dataset(small_room).load_frame(small_room_lap + 5, with_depth=True)
    wanted = localizer_for(small_room_db).localize(frame)
    skipping = localizer_for(small_room_db)
    skipping.covariance_wanted = lambda: False
    skipped = skipping.localize(frame)
    assert wanted.world_covariance is not None and skipped.world_covariance is None
    np.testing.assert_array_equal(skipped.world_from_cam, wanted.world_from_cam)
