import numpy as np

from cloudvslam.geometry import (
    align_poses,
    align_rigid,
    invert_pose,
    is_rigid,
    pose_errors,
    pose_from_rt,
    quat_xyzw_from_rotation,
    rotation_angle_deg,
    rotation_from_quat_xyzw,
    se3_adjoint,
    transform_points,
)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    return q if np.linalg.det(q) > 0 else -q


def test_quaternion_round_trip_and_known_value():
    # 90 degrees about z: q = (0, 0, sin 45, cos 45).
    rotation = rotation_from_quat_xyzw(np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)]))
    np.testing.assert_allclose(rotation, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(50):
        rotation = random_rotation(rng)
        quat = quat_xyzw_from_rotation(rotation)
        assert quat[3] >= 0
        np.testing.assert_allclose(rotation_from_quat_xyzw(quat), rotation, atol=1e-9)


def test_rotation_angle_and_pose_errors():
    rotation = rotation_from_quat_xyzw(
        np.array([np.sin(np.radians(15)), 0, 0, np.cos(np.radians(15))])
    )
    assert abs(rotation_angle_deg(rotation) - 30.0) < 1e-9
    truth = pose_from_rt(np.eye(3), [1.0, 2.0, 3.0])
    estimate = pose_from_rt(rotation, [1.0, 2.0, 3.5])
    translation, angle = pose_errors(estimate, truth)
    assert abs(translation - 0.5) < 1e-12 and abs(angle - 30.0) < 1e-9


def test_invert_and_rigid_check():
    rng = np.random.default_rng(2)
    pose = pose_from_rt(random_rotation(rng), rng.normal(size=3))
    np.testing.assert_allclose(pose @ invert_pose(pose), np.eye(4), atol=1e-12)
    assert is_rigid(pose)
    scaled = pose.copy()
    scaled[:3, :3] *= 1.1
    assert not is_rigid(scaled)


def test_align_rigid_recovers_a_known_transform():
    rng = np.random.default_rng(3)
    target_from_source = pose_from_rt(random_rotation(rng), [0.3, -1.2, 2.0])
    source = rng.normal(size=(40, 3))
    target = transform_points(target_from_source, source)
    np.testing.assert_allclose(align_rigid(source, target), target_from_source, atol=1e-9)


def test_align_poses_pins_the_rotation_about_a_straight_path():
    rng = np.random.default_rng(4)
    target_from_source = pose_from_rt(random_rotation(rng), [0.5, 0.1, -0.4])
    # Cameras along a straight line, each looking its own way: positions alone say nothing
    # of the rotation about the line.
    source = np.array([pose_from_rt(random_rotation(rng), [0.1 * i, 0.0, 0.0]) for i in range(20)])
    target = np.einsum("ij,njk->nik", target_from_source, source)
    np.testing.assert_allclose(align_poses(source, target), target_from_source, atol=1e-9)
    # Noisy positions (1 cm) on the line: the position-only fit turns the map about the line,
    # the pose fit stays within a fraction of a degree.
    noisy = source.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.01, size=(20, 3))
    positions_only = align_rigid(noisy[:, :3, 3], target[:, :3, 3])
    with_orientations = align_poses(noisy, target)
    _, angle_positions = pose_errors(positions_only, target_from_source)
    _, angle_poses = pose_errors(with_orientations, target_from_source)
    assert angle_poses < 0.5 < angle_positions, (angle_poses, angle_positions)
    # A weight of 0 is the position-only fit.
    np.testing.assert_allclose(align_poses(noisy, target, 0.0), positions_only, atol=1e-9)


def test_se3_adjoint_conjugates_a_twist():
    """By definition T hat(xi) T^-1 = hat(Ad_T xi), for twists xi = (rotation, translation)."""

    def hat(xi: np.ndarray) -> np.ndarray:
        w, v = xi[:3], xi[3:]
        matrix = np.zeros((4, 4))
        matrix[:3, :3] = [[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]]
        matrix[:3, 3] = v
        return matrix

    rng = np.random.default_rng(5)
    for _ in range(5):
        pose = pose_from_rt(random_rotation(rng), rng.normal(size=3))
        xi = rng.normal(size=6)
        np.testing.assert_allclose(
            pose @ hat(xi) @ invert_pose(pose), hat(se3_adjoint(pose) @ xi), atol=1e-12
        )
