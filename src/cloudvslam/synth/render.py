"""Ray casting of a scene of textured rectangles: a colour image and a depth map per pose.

The ray of pixel (x, y) is written ``d = ((x - cx) / fx, (y - cy) / fy, 1)`` in the camera
frame, so the point ``t * d`` has camera z = t: the ray parameter is the depth itself (not the
distance along the ray). For a plane ``n . X = h`` the hit is ``t = h / (n . d)``, and the
surface coordinates are affine in ``t * d``. Since ``d`` is separable in x and y, every
per-pixel quantity is a few broadcast float32 operations, done only inside the rectangle's
projected bounding box; the nearest hit per pixel wins.

Textures are sampled bilinearly (``cv2.remap``) from the mip level that matches the pixel's
footprint on the surface, so distant and grazing surfaces do not alias.
"""

from __future__ import annotations

import math
from functools import lru_cache

import cv2
import numpy as np

from cloudvslam.geometry import invert_pose
from cloudvslam.synth.scene import Scene
from cloudvslam.synth.textures import MIP_LEVELS, texture_levels
from cloudvslam.types import Camera

NEAR_M = 0.05
# Rectangles further than this are skipped; large scenes stay bounded in render time.
FAR_M = 25.0
BACKGROUND_BGR = (40, 40, 40)
# Rectangles reach this far past their edges, so that no pixel falls through the seam
# between two neighbours by rounding.
EDGE_M = 2e-4
# Footprints (texels per pixel) above which the next coarser mip level is used.
MIP_FOOTPRINTS = (2.0, 4.0)


def render(
    scene: Scene, camera: Camera, world_from_cam: np.ndarray, *, far_m: float = FAR_M
) -> tuple[np.ndarray, np.ndarray]:
    """Render the scene from a camera pose.

    Args:
        scene: The rectangles to draw.
        camera: Pinhole intrinsics and image size.
        world_from_cam: (4, 4) camera pose, OpenCV camera axes (x right, y down, z forward).
        far_m: Rectangles entirely further than this from the camera are not drawn.

    Returns:
        color_bgr (H, W, 3) uint8 and depth_m (H, W) float32: camera z of the nearest surface
        in metres, NaN where no surface is hit (those pixels get a dark background colour).
    """
    height, width = camera.height, camera.width
    slope_x, slope_y = _ray_slopes(camera)
    depth = np.full((height, width), np.inf, np.float32)
    owner = np.full((height, width), -1, np.int32)  # 4 * candidate + mip level
    map_x = np.zeros((height, width), np.float32)
    map_y = np.zeros((height, width), np.float32)

    cam_from_world = invert_pose(world_from_cam)
    rotation, translation = cam_from_world[:3, :3], cam_from_world[:3, 3]
    candidates = scene.candidates(world_from_cam[:3, 3], world_from_cam[:3, 2], far_m)
    arrays = scene.arrays
    corners_cam = arrays.corners[candidates] @ rotation.T + translation
    boxes = {}
    for slot in range(len(candidates)):
        box = _screen_box(corners_cam[slot], camera)
        if box is not None:
            boxes[slot] = box
    # Near to far, and skipping rectangles that lie behind everything drawn so far in their
    # box: walls behind walls (the next corridor of a building) cost one max() each.
    for slot in sorted(boxes, key=lambda slot: boxes[slot][4]):
        top, bottom, left, right, nearest = boxes[slot]
        if depth[top:bottom, left:right].max() <= nearest:
            continue
        rectangle = scene.rectangles[candidates[slot]]
        texture = rectangle.texture
        _intersect(
            (top, bottom, left, right),
            origin=rotation @ rectangle.origin + translation,
            axis_u=rotation @ rectangle.axis_u,
            axis_v=rotation @ rectangle.axis_v,
            size=(rectangle.size_u, rectangle.size_v),
            texels_per_metre=(
                texture.width_px / rectangle.size_u,
                texture.height_px / rectangle.size_v,
            ),
            focal=min(camera.fx, camera.fy),
            code=4 * slot,
            slopes=(slope_x, slope_y),
            maps=(depth, owner, map_x, map_y),
        )

    color = np.empty((height, width, 3), np.uint8)
    color[:] = BACKGROUND_BGR
    present = np.flatnonzero(np.bincount(owner.ravel() + 1, minlength=1)[1:])
    for code in present:
        slot, level = divmod(int(code), 4)
        top, bottom, left, right, _ = boxes[slot]
        region = (slice(top, bottom), slice(left, right))
        image = texture_levels(scene.rectangles[candidates[slot]].texture)[level]
        # Only the rows and columns where this rectangle shows at this level.
        mine = owner[region] == code
        rows, columns = np.flatnonzero(mine.any(axis=1)), np.flatnonzero(mine.any(axis=0))
        top, bottom = top + rows[0], top + rows[-1] + 1
        left, right = left + columns[0], left + columns[-1] + 1
        mine = mine[rows[0] : rows[-1] + 1, columns[0] : columns[-1] + 1]
        region = (slice(top, bottom), slice(left, right))
        map_x_region, map_y_region = map_x[region], map_y[region]
        if level:
            # pyrDown centres coarse texel i on fine texel 2 i.
            scale = np.float32(0.5**level)
            map_x_region, map_y_region = map_x_region * scale, map_y_region * scale
        sampled = cv2.remap(
            image,
            map_x_region,
            map_y_region,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REFLECT_101,
        )
        cv2.copyTo(sampled, mine.view(np.uint8), color[region])
    depth[owner < 0] = np.nan
    return color, depth


@lru_cache(maxsize=8)
def _ray_slopes(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """x / z of each pixel column (W,) and y / z of each pixel row (H,), float32."""
    slope_x = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
    slope_y = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
    return slope_x.astype(np.float32), slope_y.astype(np.float32)


def _screen_box(corners_cam: np.ndarray, camera: Camera) -> tuple[int, int, int, int, float] | None:
    """Pixel bounds (top, bottom, left, right) and nearest z of a rectangle's (4, 3) corners.

    The polygon is clipped to z >= NEAR_M first (Sutherland-Hodgman against one plane).
    None if nothing of it is in front of the camera or inside the image.
    """
    clipped = []
    for i in range(4):
        p, q = corners_cam[i], corners_cam[(i + 1) % 4]
        if p[2] >= NEAR_M:
            clipped.append(p)
        if (p[2] >= NEAR_M) != (q[2] >= NEAR_M):
            clipped.append(p + (NEAR_M - p[2]) / (q[2] - p[2]) * (q - p))
    if not clipped:
        return None
    points = np.array(clipped)
    x = camera.fx * points[:, 0] / points[:, 2] + camera.cx
    y = camera.fy * points[:, 1] / points[:, 2] + camera.cy
    left, right = max(0, math.floor(x.min())), min(camera.width, math.ceil(x.max()) + 1)
    top, bottom = max(0, math.floor(y.min())), min(camera.height, math.ceil(y.max()) + 1)
    if left >= right or top >= bottom:
        return None
    return top, bottom, left, right, float(points[:, 2].min())


def _intersect(
    box: tuple[int, int, int, int],
    *,
    origin: np.ndarray,
    axis_u: np.ndarray,
    axis_v: np.ndarray,
    size: tuple[float, float],
    texels_per_metre: tuple[float, float],
    focal: float,
    code: int,
    slopes: tuple[np.ndarray, np.ndarray],
    maps: tuple[np.ndarray, ...],
) -> None:
    """Write the rectangle's hits that are nearer than the current depth into the maps."""
    top, bottom, left, right = box
    x = slopes[0][left:right].astype(np.float64)
    y = slopes[1][top:bottom].astype(np.float64)
    region = (slice(top, bottom), slice(left, right))
    depth, owner, map_x, map_y = (array[region] for array in maps)

    def dot_ray(vector: np.ndarray) -> np.ndarray:
        """``vector . d`` per pixel: one broadcast add of a row and a column term."""
        column = (vector[1] * y + vector[2]).astype(np.float32)[:, None]
        return (vector[0] * x).astype(np.float32)[None, :] + column

    normal = np.cross(axis_v, axis_u)
    normal_dot_ray = dot_ray(normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.float32(normal @ origin) / normal_dot_ray
    a = t * dot_ray(axis_u)
    a -= np.float32(axis_u @ origin)
    b = t * dot_ray(axis_v)
    b -= np.float32(axis_v @ origin)
    hit = (t > NEAR_M) & (t < depth)
    hit &= (a > -EDGE_M) & (a < size[0] + EDGE_M) & (b > -EDGE_M) & (b < size[1] + EDGE_M)
    # Texels per pixel: footprint t |d|^2 / (f |n . d|) metres, the larger texel density.
    squared_ray = (x * x).astype(np.float32)[None, :] + (y * y + 1).astype(np.float32)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        texels = t * squared_ray
        texels /= np.abs(normal_dot_ray)
    texels *= np.float32(max(texels_per_metre) / focal)
    level = np.full(t.shape, code, np.int32)
    for limit in MIP_FOOTPRINTS[: MIP_LEVELS - 1]:
        level += texels > np.float32(limit)
    np.copyto(depth, t, where=hit)
    np.copyto(owner, level, where=hit)
    # Texel j is centred at (j + 0.5) / texels_per_metre metres.
    a *= np.float32(texels_per_metre[0])
    a -= np.float32(0.5)
    b *= np.float32(texels_per_metre[1])
    b -= np.float32(0.5)
    np.copyto(map_x, a, where=hit)
    np.copyto(map_y, b, where=hit)
