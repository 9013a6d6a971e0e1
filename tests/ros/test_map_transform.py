"""The TF buffer and the localizer's map -> odom (no ROS: transforms in, transforms out).

Expectations are built independently: poses from rotation vectors and translations, composed
by matrix products in the order REP 105's tree gives, and slerp checked against the rotation
about one fixed axis by the interpolated angle.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.geometry import invert_pose, pose_from_rt
from cloudvslam.ros.common.map_transform import (
    MapTransform,
    TfFrames,
    TfMode,
    TfOutcome,
    tf_mode,
)
from cloudvslam.ros.common.transform_buffer import TransformBuffer, TransformUnavailableError

S = 1_000_000_000  # ns per second


def pose(rotvec, translation) -> np.ndarray:
    return pose_from_rt(Rotation.from_rotvec(rotvec).as_matrix(), np.asarray(translation, float))


def test_a_chain_composes_through_the_common_ancestor() -> None:
    buffer = TransformBuffer()
    map_from_odom = pose([0, 0, 0.3], [1.0, 2.0, 0.0])
    odom_from_base = pose([0, 0, -0.1], [0.5, 0.0, 0.0])
    base_from_camera = pose([-math.pi / 2, 0, -math.pi / 2], [0.1, 0.0, 0.3])
    buffer.add("map", "odom", 5 * S, map_from_odom, static=False)
    buffer.add("odom", "base_link", 5 * S, odom_from_base, static=False)
    buffer.add("base_link", "camera", 0, base_from_camera, static=True)
    expected = map_from_odom @ odom_from_base @ base_from_camera
    np.testing.assert_allclose(buffer.lookup("map", "camera", 5 * S), expected, atol=1e-12)
    # The other way round, and between two leaves' ancestors.
    np.testing.assert_allclose(
        buffer.lookup("camera", "map", 5 * S), invert_pose(expected), atol=1e-12
    )
    np.testing.assert_allclose(
        buffer.lookup("base_link", "camera", 123), base_from_camera, atol=1e-12
    )
    # A leading slash (ROS 1 frame ids) names the same frame.
    np.testing.assert_allclose(buffer.lookup("/map", "/camera", 5 * S), expected, atol=1e-12)


def test_a_dynamic_edge_is_interpolated_and_never_extrapolated() -> None:
    buffer = TransformBuffer()
    buffer.add("odom", "base_link", 1 * S, pose([0, 0, 0.0], [0, 0, 0]), static=False)
    buffer.add("odom", "base_link", 2 * S, pose([0, 0, 0.8], [2.0, -4.0, 0]), static=False)
    at = buffer.lookup("odom", "base_link", 1 * S + S // 4)
    # A quarter of the way: a quarter of the angle about the same axis, a quarter of the way.
    np.testing.assert_allclose(at, pose([0, 0, 0.2], [0.5, -1.0, 0]), atol=1e-12)
    with pytest.raises(TransformUnavailableError, match="no extrapolation"):
        buffer.lookup("odom", "base_link", 2 * S + 1)
    with pytest.raises(TransformUnavailableError, match="no extrapolation"):
        buffer.lookup("odom", "base_link", 1 * S - 1)


def test_old_samples_are_forgotten_behind_the_newest() -> None:
    buffer = TransformBuffer(cache_s=1.0)
    for second in range(5):
        buffer.add("odom", "base", second * S, pose([0, 0, 0], [second, 0, 0]), static=False)
    np.testing.assert_allclose(buffer.lookup("odom", "base", 3 * S)[0, 3], 3.0)
    with pytest.raises(TransformUnavailableError):
        buffer.lookup("odom", "base", 2 * S)  # more than 1 s behind the newest (4 s)


def test_unconnected_frames_and_bad_transforms_are_refused() -> None:
    buffer = TransformBuffer()
    buffer.add("map", "a", 0, np.eye(4), static=True)
    buffer.add("odom", "b", 0, np.eye(4), static=True)
    with pytest.raises(TransformUnavailableError, match="two trees"):
        buffer.lookup("a", "b", 0)
    with pytest.raises(FrameError, match="finite"):
        buffer.add("map", "c", 0, np.full((4, 4), np.nan), static=False)
    with pytest.raises(FrameError, match="two different frames"):
        buffer.add("map", "map", 0, np.eye(4), static=False)


def test_waiting_for_a_transform_gives_up_after_the_timeout() -> None:
    buffer = TransformBuffer()
    buffer.add("odom", "base", 0, np.eye(4), static=False)
    with pytest.raises(TransformUnavailableError):
        buffer.wait_lookup("odom", "base", S, timeout_s=0.05)


class Sent(list):
    def __call__(self, parent_from_child, stamp_ns, parent, child) -> None:
        self.append((parent, child, stamp_ns, parent_from_child))


def robot(mode: TfMode = TfMode.AUTO, tolerance_s: float = 0.5):
    """A robot with odometry at 1 s and 2 s and a camera 30 cm above its base, looking ahead."""
    buffer, sent = TransformBuffer(), Sent()
    base_from_camera = pose([-math.pi / 2, 0, -math.pi / 2], [0.1, 0.0, 0.3])
    buffer.add("base_link", "camera_optical", 0, base_from_camera, static=True)
    odometry = {
        1 * S: pose([0, 0, 0.1], [0.2, 0.0, 0.0]),
        2 * S: pose([0, 0, 0.3], [0.6, 0.1, 0.0]),
    }
    for stamp, odom_from_base in odometry.items():
        buffer.add("odom", "base_link", stamp, odom_from_base, static=False)
    frames = TfFrames(transform_tolerance_s=tolerance_s)
    return MapTransform(mode, frames, buffer, sent), sent, base_from_camera, odometry


def test_map_to_odom_composes_back_to_the_estimated_camera_pose() -> None:
    transform, sent, base_from_camera, odometry = robot()
    map_from_camera = pose([0.1, -0.2, 0.3], [3.0, 1.0, 0.5])
    assert transform.localized(map_from_camera, 2 * S, "camera_optical") is TfOutcome.PUBLISHED
    ((parent, child, stamp, map_from_odom),) = sent
    assert (parent, child, stamp) == ("map", "odom", 2 * S + S // 2)  # post-dated by 0.5 s
    np.testing.assert_allclose(
        map_from_odom @ odometry[2 * S] @ base_from_camera, map_from_camera, atol=1e-12
    )


def test_a_frame_not_localized_keeps_the_last_correction_post_dated() -> None:
    transform, sent, _, _ = robot()
    assert transform.kept(1 * S) is TfOutcome.NONE  # no correction yet: nothing
    transform.localized(pose([0, 0, 0], [1, 1, 0]), 1 * S, "camera_optical")
    assert transform.kept(2 * S) is TfOutcome.KEPT
    assert [entry[2] for entry in sent] == [1 * S + S // 2, 2 * S + S // 2]
    np.testing.assert_array_equal(sent[0][3], sent[1][3])


def test_without_odometry_at_the_stamp_no_new_correction_is_made() -> None:
    transform, sent, _, _ = robot(TfMode.ODOM)
    outcome = transform.localized(pose([0, 0, 0], [1, 1, 0]), 3 * S, "camera_optical")
    assert outcome is TfOutcome.NO_ODOMETRY and sent == []


def test_auto_publishes_nothing_until_odometry_is_heard() -> None:
    buffer, sent = TransformBuffer(), Sent()
    transform = MapTransform(TfMode.AUTO, TfFrames(), buffer, sent)
    assert transform.localized(np.eye(4), S, "camera") is TfOutcome.NONE and sent == []


def test_base_and_camera_modes_publish_the_pose_itself() -> None:
    transform, sent, base_from_camera, _ = robot(TfMode.BASE)
    map_from_camera = pose([0.1, 0.0, 0.0], [1.0, 0.0, 0.0])
    assert transform.localized(map_from_camera, 5 * S, "camera_optical") is TfOutcome.PUBLISHED
    ((parent, child, stamp, map_from_base),) = sent
    assert (parent, child, stamp) == ("map", "base_link", 5 * S)  # not post-dated
    np.testing.assert_allclose(map_from_base @ base_from_camera, map_from_camera, atol=1e-12)
    transform, sent, _, _ = robot(TfMode.CAMERA)
    transform.localized(map_from_camera, 5 * S, "camera_optical")
    assert sent[0][:3] == ("map", "camera_optical", 5 * S)
    np.testing.assert_array_equal(sent[0][3], map_from_camera)


def test_a_missing_mount_is_said_in_the_outcome() -> None:
    buffer, sent = TransformBuffer(), Sent()
    transform = MapTransform(TfMode.BASE, TfFrames(), buffer, sent)
    assert transform.localized(np.eye(4), S, "camera") is TfOutcome.NO_MOUNT and sent == []


def test_settings_are_checked() -> None:
    assert tf_mode("ODOM") is TfMode.ODOM
    with pytest.raises(ConfigError, match="--tf must be one of auto, odom"):
        tf_mode("map-odom")
    with pytest.raises(ConfigError, match="--transform-tolerance"):
        TfFrames(transform_tolerance_s=math.nan)
    with pytest.raises(ConfigError, match="--odom-frame"):
        TfFrames(odom_frame="")
