"""A robot's TF for the localizer's map -> odom tests (ROS 1 and ROS 2 alike): a camera mounted
on base_link, odometry made from a dataset's ground truth with a known drift, and the check of
what the localizer published against both.

The odometry a test publishes at an image's stamp is

    odom_from_base(t) = DRIFT @ world_from_camera(t) @ inv(BASE_FROM_CAMERA)

so that the true map -> odom (the map being the dataset's world) is ``inv(DRIFT)``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from cloudvslam.geometry import invert_pose, pose_from_rt

BASE_FRAME, ODOM_FRAME, MAP_FRAME = "base_link", "odom", "map"
# A camera 30 cm up and 10 cm ahead of the base, looking forward (optical: z ahead, x right).
BASE_FROM_CAMERA = pose_from_rt(
    Rotation.from_euler("xyz", [-math.pi / 2, 0.0, -math.pi / 2]).as_matrix(),
    np.array([0.10, 0.0, 0.30]),
)
# Odometry drifted by 20 deg of yaw and 1.5 m from the map.
DRIFT = pose_from_rt(Rotation.from_euler("z", 0.35).as_matrix(), np.array([1.5, -0.7, 0.2]))


def odometry_at(world_from_camera: np.ndarray) -> np.ndarray:
    """``odom_from_base`` of the robot whose camera is at ``world_from_camera``."""
    return DRIFT @ world_from_camera @ invert_pose(BASE_FROM_CAMERA)


def assert_map_to_odom_composes(
    corrections: dict[int, np.ndarray],
    poses: dict[int, np.ndarray],
    odometry: dict[int, np.ndarray],
    tolerance_ns: int,
) -> np.ndarray:
    """Every pose the localizer published, composed from TF as a listener would: its
    map -> odom (stamped ``tolerance_ns`` after the image), the test's own odom -> base_link at
    the image stamp and base_link -> camera, equals the pose to 1e-6; return the translation
    errors (m) of map -> odom against the true ``inv(DRIFT)``."""
    assert poses, "no pose was published"
    errors = []
    for stamp, map_from_camera in poses.items():
        map_from_odom = corrections.get(stamp + tolerance_ns)
        assert map_from_odom is not None, (stamp, sorted(corrections)[:5])
        composed = map_from_odom @ odometry[stamp] @ BASE_FROM_CAMERA
        np.testing.assert_allclose(composed, map_from_camera, atol=1e-6)
        errors.append(np.linalg.norm(map_from_odom[:3, 3] - invert_pose(DRIFT)[:3, 3]))
    return np.array(errors)
