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
"""

from __future__ import annotations

import numpy as np

from cloudvslam.types import Camera


class DepthRegistration:
    """Registers depth maps of one fixed rig; the depth camera's rays are computed once.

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
        columns = (np.arange(depth_camera.width) - depth_camera.cx) / depth_camera.fx
        rows = (np.arange(depth_camera.height) - depth_camera.cy) / depth_camera.fy
        ray_x, ray_y = np.meshgrid(columns, rows)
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
        depth_camera, color_camera = self.depth_camera, self.color_camera
        if depth_m.shape != (depth_camera.height, depth_camera.width):
            raise ValueError(
                f"depth map is {depth_m.shape[1]}x{depth_m.shape[0]}, the depth camera "
                f"{depth_camera.width}x{depth_camera.height}"
            )
        z = np.asarray(depth_m, dtype=np.float32)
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
