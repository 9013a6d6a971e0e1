"""Unregistered depth over ROS: a depth camera of its own (a Kinect v1, a stereo module without
on-board alignment) registered into the colour image, as ``cloudvslam localize`` does for a
dataset's rig (``registration.DepthRegistration``: back-project, move, z-buffer).

The depth camera is its CameraInfo (``--depth-camera-info-topic``); the extrinsic is TF's
``colour optical frame -> depth optical frame`` at the image's stamp (the colour image's and
the depth image's header frames; a driver or robot_state_publisher puts it on /tf_static). A
rig file (``--rig``) gives both instead. A registration is made once per camera pair and
extrinsic (its rays are computed once).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cloudvslam.errors import FrameError
from cloudvslam.registration import DepthRegistration
from cloudvslam.ros.common.transform_buffer import TransformBuffer, TransformUnavailableError
from cloudvslam.types import Camera, CameraRig

_KEPT = 4  # registrations kept (camera info or extrinsic changes are rare)


class DepthRegistrar:
    """Depth images of a depth camera, registered into the colour image.

    Args:
        topic: The depth camera's CameraInfo topic (for messages).
        rig: A rig file's depth camera and extrinsic; None takes them from the camera info and
            TF.
        transforms: The node's TF buffer (None without TF).
    """

    def __init__(
        self,
        topic: str,
        rig: CameraRig | None,
        transforms: Callable[[], TransformBuffer | None],
    ) -> None:
        if rig is not None and rig.depth is None:
            raise FrameError("--rig: the rig has no depth camera of its own (registered depth)")
        self.topic = topic
        self.rig = rig
        self.transforms = transforms
        self.depth_camera: Camera | None = None if rig is None else rig.depth
        self._registrations: dict[tuple, DepthRegistration] = {}

    def on_camera_info(self, camera: Camera) -> None:
        """The depth camera's CameraInfo (ignored when a rig gives the camera)."""
        if self.rig is None:
            self.depth_camera = camera

    def expected_shape(self) -> tuple[int, int] | None:
        """(rows, columns) of the depth images, once the depth camera is known."""
        camera = self.depth_camera
        return None if camera is None else (camera.height, camera.width)

    def register(
        self,
        depth_m: np.ndarray,
        color_camera: Camera,
        color_frame: str,
        depth_frame: str,
        stamp_ns: int,
    ) -> np.ndarray:
        """``depth_m`` of the depth camera as the colour camera sees it.

        Raises:
            FrameError: Without the depth camera or the extrinsic at ``stamp_ns``.
        """
        depth_camera = self.depth_camera
        if depth_camera is None:
            raise FrameError(f"no depth camera yet (CameraInfo on {self.topic})")
        color_from_depth = self._extrinsic(color_frame, depth_frame, stamp_ns)
        pinhole = color_camera.pinhole()
        key = (depth_camera, pinhole, color_from_depth.round(12).tobytes())
        registration = self._registrations.get(key)
        if registration is None:
            if len(self._registrations) >= _KEPT:
                self._registrations.clear()
            registration = DepthRegistration(depth_camera, pinhole, color_from_depth)
            self._registrations[key] = registration
        return registration.register(depth_m)

    def _extrinsic(self, color_frame: str, depth_frame: str, stamp_ns: int) -> np.ndarray:
        if self.rig is not None:
            extrinsic = self.rig.color_from_depth
            return np.eye(4) if extrinsic is None else np.asarray(extrinsic)
        buffer = self.transforms()
        if buffer is None:
            raise FrameError("no TF to move depth into the colour camera (tf2_msgs missing)")
        if not color_frame or not depth_frame:
            raise FrameError(
                f"the colour ({color_frame!r}) or depth ({depth_frame!r}) image has no frame_id "
                "for its TF"
            )
        try:
            return buffer.lookup(color_frame, depth_frame, stamp_ns)
        except TransformUnavailableError as error:
            raise FrameError(f"no extrinsic {color_frame} -> {depth_frame}: {error}") from None
