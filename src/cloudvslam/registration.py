"""Depth registration: a depth map of one camera re-projected into another camera's image.

An RGB-D sensor whose colour and depth cameras are not registered (the Kinect v1 of 7-Scenes:
the depth camera sits about 2.6 cm beside the colour camera, with a different focal length)
gives the depth of a colour pixel only after each depth pixel is back-projected with the depth
camera, moved into the colour camera by the rig's extrinsic and projected into the colour
image. Where several depth pixels land on one colour pixel the nearest surface wins (a
z-buffer), so a near object occludes the background it hides from the colour camera; colour
pixels that no depth pixel reaches stay invalid (NaN).

This is the registration used for 7-Scenes by Brachmann et al. (DSAC*, TPAMI 2021; "On the
Limits of Pseudo Ground Truth in Visual Camera Re-localisation", ICCV 2021, code in
tsattler/visloc_pseudo_gt_limitations and nianticlabs/ace ``datasets/setup_7scenes.py``),
vectorised; a depth pixel (column, row) is the point at its centre, in the integer-centre
pixel convention of ``Camera``.

Registered depth lives in the *undistorted* colour image (the pinhole of the colour camera),
where keypoints are after ``features.undistort_keypoints``: the colour camera's distortion is
never applied here. A depth map that a driver registered to the raw colour image (TUM's
Kinects) is moved into the undistorted image by ``undistort_depth``. ``RigDepth`` picks the
right one of the two for a ``CameraRig``.
"""

from __future__ import annotations

import cv2
import numpy as np

from cloudvslam.types import Camera, CameraRig

try:
    from cloudvslam import _pose_kernels  # type: ignore[attr-defined]  # C extension, no stub
except ImportError:  # optional: absent where it could not be compiled
    _pose_kernels = None


class DepthRegistration:
    """Registers depth maps of one fixed rig; the depth camera's rays are computed once.

    The z-buffer runs in C (``pose_kernels.c``, one pass, the numpy code's float32
    operations in its order: the same map bit for bit) where the extension is built, else
    in numpy.

    Args:
        depth_camera: Intrinsics of the depth image (its width and height must match the
            depth maps given to ``register``).
        color_camera: Intrinsics of the colour image the depth is registered to.
        color_from_depth: (4, 4) rigid transform mapping depth-camera coordinates (metres) to
            colour-camera coordinates.

    Raises:
        ValueError: If ``color_from_depth`` is not a finite (4, 4) matrix.
    """

    def __init__(
        self, depth_camera: Camera, color_camera: Camera, color_from_depth: np.ndarray
    ) -> None:
        transform = np.asarray(color_from_depth, dtype=np.float64)
        if transform.shape != (4, 4) or not np.all(np.isfinite(transform)):
            raise ValueError(f"color_from_depth must be a finite (4, 4) matrix, got {transform}")
        self.depth_camera = depth_camera
        self.color_camera = color_camera
        self.color_from_depth = transform
        ray_x, ray_y = _pixel_rays(depth_camera)
        # A depth pixel's colour-camera point is R @ (ray_x z, ray_y z, z) + t = direction z + t
        # with a per-pixel direction R @ (ray_x, ray_y, 1), computed once. float32 keeps the
        # per-frame work small (its 1e-7 relative error is far below the sensor's).
        rotation = transform[:3, :3]
        self._direction = [
            (rotation[i, 0] * ray_x + rotation[i, 1] * ray_y + rotation[i, 2]).astype(np.float32)
            for i in range(3)
        ]
        self._translation = transform[:3, 3].astype(np.float32)

    def register(self, depth_m: np.ndarray) -> np.ndarray:
        """The depth map as the colour camera sees it.

        Args:
            depth_m: (H_d, W_d) depth in metres along the depth camera's optical axis; NaN,
                0, negative or infinite values are invalid.

        Returns:
            (H_c, W_c) float32 depth in metres along the colour camera's optical axis, NaN
            where no depth pixel lands (holes, and parts of the colour view the depth camera
            does not see).

        Raises:
            ValueError: If the depth map's size is not the depth camera's.
        """
        depth_camera = self.depth_camera
        if depth_m.shape != (depth_camera.height, depth_camera.width):
            raise ValueError(
                f"depth map is {depth_m.shape[1]}x{depth_m.shape[0]}, the depth camera "
                f"{depth_camera.width}x{depth_camera.height}"
            )
        if _pose_kernels is not None:
            return self._register_native(np.ascontiguousarray(depth_m, dtype=np.float32))
        return self._register_numpy(np.asarray(depth_m, dtype=np.float32))

    def _register_native(self, depth_m: np.ndarray) -> np.ndarray:
        """``register`` in C: the numpy code's float32 operations in its order, one pass."""
        assert _pose_kernels is not None
        color_camera = self.color_camera
        registered = np.empty((color_camera.height, color_camera.width), dtype=np.float32)
        _pose_kernels.register_depth(
            depth_m,
            *self._direction,
            tuple(float(value) for value in self._translation),
            (color_camera.fx, color_camera.fy, color_camera.cx, color_camera.cy),
            color_camera.width,
            color_camera.height,
            registered,
        )
        return registered

    def _register_numpy(self, z: np.ndarray) -> np.ndarray:
        color_camera = self.color_camera
        with np.errstate(invalid="ignore"):
            z = np.where(np.isfinite(z) & (z > 0), z, np.float32(np.nan))
        direction, translation = self._direction, self._translation
        depth = direction[2] * z + translation[2]
        with np.errstate(invalid="ignore", divide="ignore"):
            inverse = np.float32(1.0) / depth
            columns = np.rint(
                (direction[0] * z + translation[0]) * inverse * np.float32(color_camera.fx)
                + np.float32(color_camera.cx)
            )
            rows = np.rint(
                (direction[1] * z + translation[1]) * inverse * np.float32(color_camera.fy)
                + np.float32(color_camera.cy)
            )
            # NaN (invalid depth) fails every comparison, so it is dropped here too.
            inside = (depth > 1e-6) & (columns >= 0) & (columns < color_camera.width)
            inside &= (rows >= 0) & (rows < color_camera.height)
        pixel = rows[inside].astype(np.int64) * color_camera.width + columns[inside].astype(
            np.int64
        )
        registered = np.full(color_camera.width * color_camera.height, np.inf, dtype=np.float32)
        # The z-buffer: the nearest surface that lands on a pixel wins.
        np.minimum.at(registered, pixel, depth[inside])
        registered[np.isinf(registered)] = np.nan
        return registered.reshape(color_camera.height, color_camera.width)


def register_depth(
    depth_m: np.ndarray,
    depth_camera: Camera,
    color_camera: Camera,
    color_from_depth: np.ndarray,
) -> np.ndarray:
    """Register one depth map into the colour image (see ``DepthRegistration.register``).

    Args:
        depth_m: (H_d, W_d) float depth in metres, invalid as NaN or <= 0.
        depth_camera: Intrinsics of the depth image.
        color_camera: Intrinsics of the colour image.
        color_from_depth: (4, 4) transform from depth-camera to colour-camera coordinates.

    Returns:
        (H_c, W_c) float32 metres along the colour camera's axis, NaN where unknown.
    """
    return DepthRegistration(depth_camera, color_camera, color_from_depth).register(depth_m)


def _pixel_rays(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) normalised x and y of every pixel centre of a camera (undistorted)."""
    columns = (np.arange(camera.width) - camera.cx) / camera.fx
    rows = (np.arange(camera.height) - camera.cy) / camera.fy
    ray_x, ray_y = np.meshgrid(columns, rows)
    if not camera.has_distortion:
        return ray_x, ray_y
    grid = np.stack(np.meshgrid(np.arange(camera.width), np.arange(camera.height)), axis=-1)
    normalised = cv2.undistortPoints(
        grid.reshape(-1, 1, 2).astype(np.float64), camera.matrix(), camera.distortion
    ).reshape(camera.height, camera.width, 2)
    return normalised[..., 0], normalised[..., 1]


def undistort_depth(depth_m: np.ndarray, camera: Camera) -> np.ndarray:
    """A depth map registered to a distorted colour image, moved into its undistorted image.

    Each pixel of the undistorted image takes the depth of the raw pixel nearest to where the
    lens put it (``cv2.initUndistortRectifyMap``, nearest neighbour: depth is not
    interpolated across edges).

    Args:
        depth_m: (H, W) float32 metres in the raw colour image, NaN where invalid.
        camera: The colour camera with its distortion.

    Returns:
        (H, W) float32 metres in the undistorted image, NaN where invalid or outside.
    """
    if not camera.has_distortion:
        return depth_m
    map_x, map_y = _undistortion_maps(camera)
    return cv2.remap(
        np.asarray(depth_m, dtype=np.float32),
        map_x,
        map_y,
        cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=float("nan"),
    )


_MAPS: dict[Camera, tuple[np.ndarray, np.ndarray]] = {}


def _undistortion_maps(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    if camera not in _MAPS:
        if len(_MAPS) > 8:
            _MAPS.clear()
        matrix = camera.matrix()
        _MAPS[camera] = cv2.initUndistortRectifyMap(
            matrix,
            camera.distortion,
            None,
            matrix,
            (camera.width, camera.height),
            cv2.CV_32FC1,
        )
    return _MAPS[camera]


class RigDepth:
    """Depth maps of a rig as the undistorted colour camera sees them.

    A rig with a depth camera of its own is registered (``DepthRegistration``, z-buffer); a
    registered rig whose colour camera has distortion is undistorted (``undistort_depth``);
    otherwise depth maps pass unchanged (of any size: lookups scale coordinates to it).

    Args:
        rig: The sensor.
    """

    def __init__(self, rig: CameraRig) -> None:
        self.rig = rig
        self._registration: DepthRegistration | None = None
        if rig.depth is not None:
            transform = np.eye(4) if rig.color_from_depth is None else rig.color_from_depth
            self._registration = DepthRegistration(rig.depth, rig.color.pinhole(), transform)

    def register(self, depth_m: np.ndarray) -> np.ndarray:
        """(H_c, W_c) float32 metres in the undistorted colour image, NaN where unknown.

        Raises:
            ValueError: If the depth map's size is not the depth camera's.
        """
        if self._registration is not None:
            return self._registration.register(depth_m)
        if not self.rig.color.has_distortion:
            return depth_m  # registered and pinhole: as it is (any size; lookups scale)
        if depth_m.shape != (self.rig.color.height, self.rig.color.width):
            raise ValueError(
                f"depth map is {depth_m.shape[1]}x{depth_m.shape[0]}, the colour camera "
                f"{self.rig.color.width}x{self.rig.color.height} (registered depth)"
            )
        return undistort_depth(depth_m, self.rig.color)
