"""A ``sensor_msgs/CameraInfo``'s camera, for the bag readers and both ROS front-ends.

K is the row-major 3x3 intrinsic matrix (fx at 0, cx at 2, fy at 4, cy at 5); an all-zero K is
ROS's "uncalibrated". D is the distortion of ``distortion_model`` (plumb_bob: k1 k2 p1 p2 k3,
OpenCV's order). The fields are passed in as values: ROS 1 names them ``K``/``D``, ROS 2
``k``/``d``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any, cast

from cloudvslam.datasets.intrinsics import MAX_SIDE, intrinsics_problem
from cloudvslam.errors import FrameError
from cloudvslam.types import Camera

DISTORTION_NAMES = ("k1", "k2", "p1", "p2", "k3")
_MAX_DISTORTION = 1e3


def camera_from_info(
    k: object,
    width: int,
    height: int,
    source: str,
    d: object = (),
    distortion_model: str = "plumb_bob",
) -> Camera | None:
    """The camera of a CameraInfo's K, size and (plumb_bob) distortion D.

    Returns:
        The camera, or None for an all-zero K (ROS's "uncalibrated").

    Raises:
        FrameError: Naming ``source``, for any other K that is not a usable camera (NaN,
            infinite, zero or negative focal lengths, values beyond 1e7 pixels), a size
            outside 1..100000 pixels, or a distortion this camera model cannot hold.
    """
    try:
        values = _floats(k)
    except (TypeError, ValueError):
        raise FrameError(f"{source}: K is not nine numbers") from None
    if len(values) != 9:
        raise FrameError(f"{source}: K has {len(values)} values, expected 9")
    if all(value == 0.0 for value in values):
        return None
    fx, fy, cx, cy = values[0], values[4], values[2], values[5]
    problem = intrinsics_problem(fx, fy, cx, cy)
    if problem:
        raise FrameError(f"{source} K gives fx, fy, cx, cy = {fx}, {fy}, {cx}, {cy}: {problem}")
    if not (1 <= int(width) <= MAX_SIDE and 1 <= int(height) <= MAX_SIDE):
        raise FrameError(f"{source}: the image size {width}x{height} is not 1..{MAX_SIDE} pixels")
    distortion = _distortion_of(d, distortion_model, source)
    if not distortion:
        return Camera(int(width), int(height), fx, fy, cx, cy)
    known = {field.name for field in dataclasses.fields(Camera)}
    if not set(distortion) <= known:
        d_values = list(cast(Iterable[Any], d))  # iterable: _distortion_of read it
        raise FrameError(f"{source}: lens distortion D {d_values} is not supported")
    return Camera(int(width), int(height), fx, fy, cx, cy, **distortion)


def _distortion_of(d: object, model: str, source: str) -> dict[str, float]:
    """The non-zero plumb_bob coefficients of D, by name."""
    try:
        values = _floats(d)
    except (TypeError, ValueError):
        raise FrameError(f"{source}: D is not a list of numbers") from None
    if not any(values):
        return {}
    if model not in ("plumb_bob", "rational_polynomial") or (
        model == "rational_polynomial" and any(values[5:])
    ):
        raise FrameError(f"{source}: distortion model {model!r} with D {values} is not supported")
    if len(values) < 4 or not all(math.isfinite(v) and abs(v) <= _MAX_DISTORTION for v in values):
        raise FrameError(f"{source}: D {values} is not 4 or 5 finite coefficients k1 k2 p1 p2 k3")
    return dict(zip(DISTORTION_NAMES, values[:5], strict=False))


def _floats(values: object) -> list[float]:
    """The numbers of a message field (a list, tuple, array or ``array.array``) as floats.

    Raises:
        TypeError, ValueError: If ``values`` is not iterable or holds something else.
    """
    return [float(value) for value in cast(Iterable[Any], values)]
