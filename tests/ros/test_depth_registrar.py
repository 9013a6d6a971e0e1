"""Unregistered depth registered in the node (no ROS): the same map as the offline rig's
registration (``registration.RigDepth``), with the extrinsic from a rig file or from TF."""

from __future__ import annotations

import numpy as np
import pytest

from cloudvslam.datasets.seven_scenes import DEFAULT_RIG
from cloudvslam.errors import FrameError
from cloudvslam.registration import RigDepth
from cloudvslam.ros.common.depth_registrar import DepthRegistrar
from cloudvslam.ros.common.transform_buffer import TransformBuffer

STAMP = 5_000_000_000


def kinect_depth() -> np.ndarray:
    """A slanted wall with a box in front, as the 7-Scenes depth camera would see it."""
    rows, columns = np.mgrid[0 : DEFAULT_RIG.depth.height, 0 : DEFAULT_RIG.depth.width]
    depth = (2.0 + 0.002 * columns + 0.001 * rows).astype(np.float32)
    depth[200:280, 250:350] = 1.2
    depth[::37, ::41] = np.nan
    return depth


def test_the_rig_files_extrinsic_registers_as_offline() -> None:
    registrar = DepthRegistrar("--rig", DEFAULT_RIG, lambda: None)
    assert registrar.expected_shape() == (DEFAULT_RIG.depth.height, DEFAULT_RIG.depth.width)
    depth = kinect_depth()
    got = registrar.register(depth, DEFAULT_RIG.color, "", "", STAMP)
    np.testing.assert_array_equal(got, RigDepth(DEFAULT_RIG).register(depth))


def test_the_extrinsic_from_tf_registers_as_offline() -> None:
    buffer = TransformBuffer()
    buffer.add("rgb_optical", "depth_optical", 0, DEFAULT_RIG.color_from_depth, static=True)
    registrar = DepthRegistrar("/camera/depth/camera_info", None, lambda: buffer)
    depth = kinect_depth()
    with pytest.raises(FrameError, match="no depth camera yet"):
        registrar.register(depth, DEFAULT_RIG.color, "rgb_optical", "depth_optical", STAMP)
    registrar.on_camera_info(DEFAULT_RIG.depth)
    got = registrar.register(depth, DEFAULT_RIG.color, "rgb_optical", "depth_optical", STAMP)
    expected = RigDepth(DEFAULT_RIG).register(depth)
    valid = np.isfinite(expected)
    assert (np.isfinite(got) == valid).mean() > 0.999
    np.testing.assert_allclose(got[valid & np.isfinite(got)], expected[valid & np.isfinite(got)])


def test_without_the_extrinsic_the_frame_is_refused_with_a_reason() -> None:
    registrar = DepthRegistrar("/camera/depth/camera_info", None, lambda: TransformBuffer())
    registrar.on_camera_info(DEFAULT_RIG.depth)
    with pytest.raises(FrameError, match="no extrinsic rgb_optical -> depth_optical"):
        registrar.register(kinect_depth(), DEFAULT_RIG.color, "rgb_optical", "depth_optical", 1)
    with pytest.raises(FrameError, match="no frame_id"):
        registrar.register(kinect_depth(), DEFAULT_RIG.color, "rgb_optical", "", 1)
    without_tf = DepthRegistrar("/camera/depth/camera_info", None, lambda: None)
    without_tf.on_camera_info(DEFAULT_RIG.depth)
    with pytest.raises(FrameError, match="tf2_msgs missing"):
        without_tf.register(kinect_depth(), DEFAULT_RIG.color, "a", "b", 1)
