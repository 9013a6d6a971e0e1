"""The localizer's TF, as REP 105 asks of a localizer: ``map -> odom``.

The localizer estimates ``map_from_camera`` at an image's stamp. With the robot's odometry on
TF (``odom -> base_link`` at that stamp) and the camera's mounting (``base_link -> camera``, the
image header's frame), the correction it publishes is

    map_from_odom = map_from_camera @ inv(base_from_camera) @ inv(odom_from_base)

so that ``map -> odom -> base_link -> camera`` composes to the estimated pose. As AMCL does, the
transform is post-dated by ``transform_tolerance`` (its stamp is the image's plus the tolerance),
so that TF users may look up the robot until the next correction, and the last correction is
republished (post-dated again) for every frame that is not localized. Without odometry the
localizer publishes ``map -> base_link``, or ``map -> camera``, only when asked (``TfMode``).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from cloudvslam.errors import ConfigError
from cloudvslam.geometry import invert_pose
from cloudvslam.ros.common.transform_buffer import TransformBuffer, TransformUnavailableError

logger = logging.getLogger(__name__)

# How long the loop waits for odometry at an image's stamp that has not arrived yet (the
# frame itself took longer than one odometry period, so it normally has).
ODOMETRY_WAIT_S = 0.05


class TfMode(StrEnum):
    """What the localizer publishes on ``/tf``."""

    AUTO = "auto"  # map -> odom once odom -> base_link is heard on TF; else nothing
    ODOM = "odom"  # map -> odom; a frame without odometry at its stamp publishes none
    BASE = "base"  # map -> base_link (no odometry: the robot's pose itself)
    CAMERA = "camera"  # map -> the camera frame (no robot: the camera's pose itself)
    OFF = "off"


def tf_mode(text: str) -> TfMode:
    """``--tf``'s value; anything else is a ConfigError naming the choices."""
    try:
        return TfMode(str(text).strip().lower())
    except ValueError:
        choices = ", ".join(mode.value for mode in TfMode)
        raise ConfigError(f"--tf must be one of {choices}; got {text!r}") from None


class TfOutcome(StrEnum):
    """A frame's TF, in its status (``tf``)."""

    PUBLISHED = "published"  # this frame's transform
    KEPT = "kept"  # the last map -> odom, post-dated again (the frame was not localized)
    NO_ODOMETRY = "no_odometry"  # no odom -> base_link at the frame's stamp
    NO_MOUNT = "no_mount"  # no base_link -> camera frame
    NONE = "none"  # nothing to publish (auto without odometry, or not localized)
    OFF = "off"


@dataclass(frozen=True)
class TfFrames:
    """Frame ids and timing of the localizer's TF.

    Attributes:
        camera_frame: The camera's TF frame; empty takes the image header's ``frame_id``.
        transform_tolerance_s: map -> odom is post-dated by this (Nav2 AMCL's default, 1 s).
    """

    map_frame: str = "map"
    odom_frame: str = "odom"
    base_frame: str = "base_link"
    camera_frame: str = ""
    transform_tolerance_s: float = 1.0

    def __post_init__(self) -> None:
        tolerance = self.transform_tolerance_s
        if not (math.isfinite(tolerance) and 0.0 <= tolerance <= 60.0):
            raise ConfigError(f"--transform-tolerance must be within 0..60 s, got {tolerance!r}")
        for name in ("map_frame", "odom_frame", "base_frame"):
            if not getattr(self, name).strip("/"):
                raise ConfigError(f"--{name.replace('_', '-')} must not be empty")


Send = Callable[[np.ndarray, int, str, str], None]  # parent_from_child, stamp_ns, parent, child


class MapTransform:
    """Decides and sends the localizer's TF for each frame.

    Args:
        mode: What to publish.
        frames: Frame ids and the tolerance.
        buffer: The TF heard (odometry and the camera's mounting).
        send: Publishes one transform.
    """

    def __init__(self, mode: TfMode, frames: TfFrames, buffer: TransformBuffer, send: Send) -> None:
        self.mode, self.frames, self.buffer, self.send = mode, frames, buffer, send
        self.map_from_odom: np.ndarray | None = None
        self._warned: set[str] = set()

    def localized(self, map_from_camera: np.ndarray, stamp_ns: int, header_frame: str) -> TfOutcome:
        """The TF of a localized frame."""
        frames = self.frames
        camera = frames.camera_frame or header_frame.lstrip("/")
        if self.mode is TfMode.OFF:
            return TfOutcome.OFF
        if self.mode is TfMode.CAMERA:
            self.send(map_from_camera, stamp_ns, frames.map_frame, camera)
            return TfOutcome.PUBLISHED
        odometry = self.mode in (TfMode.ODOM, TfMode.AUTO)
        if self.mode is TfMode.AUTO and not self.buffer.has(frames.odom_frame, frames.base_frame):
            return TfOutcome.NONE
        try:
            base_from_camera = self.buffer.lookup(frames.base_frame, camera, stamp_ns)
        except TransformUnavailableError as error:
            self._warn_once("mount", f"no TF {frames.base_frame} -> {camera}: {error}")
            return self.kept(stamp_ns, TfOutcome.NO_MOUNT) if odometry else TfOutcome.NO_MOUNT
        map_from_base = map_from_camera @ invert_pose(base_from_camera)
        if not odometry:
            self.send(map_from_base, stamp_ns, frames.map_frame, frames.base_frame)
            return TfOutcome.PUBLISHED
        try:
            odom_from_base = self._odometry(stamp_ns)
        except TransformUnavailableError as error:
            self._warn_once("odometry", f"no odometry at an image's stamp: {error}")
            return self.kept(stamp_ns, TfOutcome.NO_ODOMETRY)
        self.map_from_odom = map_from_base @ invert_pose(odom_from_base)
        self._send_correction(stamp_ns)
        return TfOutcome.PUBLISHED

    def kept(self, stamp_ns: int, otherwise: TfOutcome = TfOutcome.NONE) -> TfOutcome:
        """A frame without a new correction: the last map -> odom again, post-dated from its
        stamp (TF users keep the robot until localization returns)."""
        if self.map_from_odom is None or self.mode not in (TfMode.ODOM, TfMode.AUTO):
            return otherwise if self.mode is not TfMode.OFF else TfOutcome.OFF
        self._send_correction(stamp_ns)
        return TfOutcome.KEPT

    def _odometry(self, stamp_ns: int) -> np.ndarray:
        frames = self.frames
        newest = self.buffer.newest_ns(frames.base_frame)
        wait_s = ODOMETRY_WAIT_S if newest is not None and newest < stamp_ns else 0.0
        return self.buffer.wait_lookup(frames.odom_frame, frames.base_frame, stamp_ns, wait_s)

    def _send_correction(self, stamp_ns: int) -> None:
        assert self.map_from_odom is not None
        post_dated = stamp_ns + round(self.frames.transform_tolerance_s * 1e9)
        self.send(self.map_from_odom, post_dated, self.frames.map_frame, self.frames.odom_frame)

    def _warn_once(self, kind: str, text: str) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            logger.warning("%s (said once)", text)
