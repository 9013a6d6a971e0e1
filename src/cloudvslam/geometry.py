"""Rigid transforms, quaternions (x, y, z, w order, as in TUM files) and trajectory alignment."""

from __future__ import annotations

import numpy as np


def invert_pose(a_from_b: np.ndarray) -> np.ndarray:
    """Inverse of a 4x4 rigid transform: ``b_from_a``."""
    rotation = a_from_b[:3, :3]
    b_from_a = np.eye(4)
    b_from_a[:3, :3] = rotation.T
    b_from_a[:3, 3] = -rotation.T @ a_from_b[:3, 3]
    return b_from_a


def pose_from_rt(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 transform from a (3, 3) rotation and a (3,) translation."""
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = np.asarray(translation).reshape(3)
    return pose


def se3_adjoint(pose: np.ndarray) -> np.ndarray:
    """The (6, 6) adjoint of a 4x4 rigid transform for twists ordered (rotation, translation),
    as gtsam orders them: Exp(Ad_T xi) T = T Exp(xi), Ad_T = [[R, 0], [t^ R, R]]."""
    rotation, t = pose[:3, :3], pose[:3, 3]
    skew = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.block([[rotation, np.zeros((3, 3))], [skew @ rotation, rotation]])


def quat_xyzw_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a rotation matrix (Shepperd's method)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quat = np.array(q, dtype=np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def rotation_from_quat_xyzw(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (x, y, z, w); the quaternion is normalised first.

    Raises:
        ValueError: If the quaternion has (near) zero norm.
    """
    q = np.asarray(quat_xyzw, dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    x, y, z, w = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_from_tum(values: np.ndarray) -> np.ndarray:
    """4x4 pose from TUM's ``tx ty tz qx qy qz qw``."""
    return pose_from_rt(rotation_from_quat_xyzw(values[3:7]), values[:3])


def tum_from_pose(pose: np.ndarray) -> np.ndarray:
    """TUM's ``tx ty tz qx qy qz qw`` of a 4x4 pose."""
    return np.concatenate([pose[:3, 3], quat_xyzw_from_rotation(pose[:3, :3])])


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation closest to a (..., 3, 3) matrix in the Frobenius norm (polar decomposition).

    Ground-truth files store rotations that are orthonormal only to their printed digits
    (7-Scenes: ~4e-4); projecting them onto SO(3) first keeps that from reading as rotation.

    Args:
        matrix: (3, 3) or (N, 3, 3), nearly orthonormal.

    Returns:
        Same shape, orthonormal with determinant +1.
    """
    u, _, vt = np.linalg.svd(matrix)
    sign = np.sign(np.linalg.det(u @ vt))
    u[..., :, 2] *= sign[..., None]
    return u @ vt


def rotation_errors_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Angles in degrees of ``estimate^T truth`` for (..., 3, 3) rotations, both projected onto
    SO(3) first.

    ``atan2(|axis|, cos)`` with ``|axis| = |vee(R - R^T)| / 2 = sin(angle)`` is accurate over
    [0, 180] degrees, unlike ``arccos((trace - 1) / 2)``, which is ill-conditioned near 0: on
    a matrix orthonormal to 4e-4 it reads about 1 degree where the true angle is 0.
    """
    relative = np.swapaxes(nearest_rotation(estimate), -1, -2) @ nearest_rotation(truth)
    sine = 0.5 * np.linalg.norm(
        np.stack(
            [
                relative[..., 2, 1] - relative[..., 1, 2],
                relative[..., 0, 2] - relative[..., 2, 0],
                relative[..., 1, 0] - relative[..., 0, 1],
            ],
            axis=-1,
        ),
        axis=-1,
    )
    cosine = 0.5 * (np.trace(relative, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sine, cosine))


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """Angle of a (3, 3) rotation matrix in degrees, in [0, 180] (see ``rotation_errors_deg``)."""
    return float(rotation_errors_deg(np.eye(3), np.asarray(rotation, dtype=np.float64)))


def pose_errors(estimate: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Translation (metres) and rotation (degrees) error between two ``world_from_cam`` poses."""
    translation = float(np.linalg.norm(estimate[:3, 3] - truth[:3, 3]))
    rotation = float(rotation_errors_deg(estimate[:3, :3], truth[:3, :3]))
    return translation, rotation


def is_rigid(pose: np.ndarray, tolerance: float = 1e-3) -> bool:
    """Whether a 4x4 matrix is a finite rigid transform (orthonormal rotation, last row 0 0 0 1)."""
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        return False
    rotation = pose[:3, :3]
    orthonormal = np.abs(rotation.T @ rotation - np.eye(3)).max() < tolerance
    proper = abs(np.linalg.det(rotation) - 1.0) < tolerance
    bottom = np.allclose(pose[3], [0, 0, 0, 1], atol=tolerance)
    return bool(orthonormal and proper and bottom)


def align_rigid(source_xyz: np.ndarray, target_xyz: np.ndarray) -> np.ndarray:
    """The rigid transform ``target_from_source`` minimising squared point distances.

    Umeyama's method without scale (S. Umeyama, "Least-squares estimation of transformation
    parameters between two point patterns", IEEE TPAMI 13(4), 1991).

    Args:
        source_xyz: (N, 3) points.
        target_xyz: (N, 3) corresponding points, N >= 3.
    """
    source_mean = source_xyz.mean(axis=0)
    target_mean = target_xyz.mean(axis=0)
    covariance = (target_xyz - target_mean).T @ (source_xyz - source_mean) / len(source_xyz)
    rotation = _nearest_rotation(covariance)
    return pose_from_rt(rotation, target_mean - rotation @ source_mean)


def align_poses(
    source_poses: np.ndarray, target_poses: np.ndarray, orientation_weight_m2: float = 1.0
) -> np.ndarray:
    """The rigid transform ``target_from_source`` fitted on whole poses: squared position
    distances plus ``orientation_weight_m2`` times the squared Frobenius distance of the
    rotations (for each i: ``|R p_i + t - q_i|^2 + w |R R_i - Q_i|_F^2``).

    Positions alone leave the rotation about a nearly straight path's axis ill-conditioned
    (``align_rigid`` then turns the whole map by the noise); the cameras' orientations pin it.
    Closed form: the positions' cross-covariance plus ``w`` times the sum of ``Q_i R_i^T``,
    projected onto SO(3) as in Umeyama's method.

    Args:
        source_poses: (N, 4, 4) poses, N >= 1.
        target_poses: (N, 4, 4) corresponding poses.
        orientation_weight_m2: Metres squared that one unit of squared chordal rotation
            distance counts (0 is ``align_rigid``; 1 counts 1 rad about like 1 m).
    """
    source_xyz, target_xyz = source_poses[:, :3, 3], target_poses[:, :3, 3]
    source_mean, target_mean = source_xyz.mean(axis=0), target_xyz.mean(axis=0)
    covariance = (target_xyz - target_mean).T @ (source_xyz - source_mean)
    covariance = covariance + orientation_weight_m2 * np.einsum(
        "nij,nkj->ik", target_poses[:, :3, :3], source_poses[:, :3, :3]
    )
    rotation = _nearest_rotation(covariance / len(source_poses))
    return pose_from_rt(rotation, target_mean - rotation @ source_mean)


def _nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation R maximising trace(R^T matrix) (SVD, with the reflection removed)."""
    u, _, vt = np.linalg.svd(matrix)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    return u @ sign @ vt


def transform_points(a_from_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return points_b @ a_from_b[:3, :3].T + a_from_b[:3, 3]
