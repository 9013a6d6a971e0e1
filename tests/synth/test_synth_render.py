"""Rendered depth and texture placement against expectations worked out by hand."""

import numpy as np

from cloudvslam.synth import Rectangle, Scene, render
from cloudvslam.synth.textures import Texture
from cloudvslam.types import Camera

CAMERA = Camera(160, 120, 131.25, 131.25, 79.5, 59.5)


def looking_along_y(position) -> np.ndarray:
    """world_from_cam of a level camera at ``position`` looking along world +y (z up)."""
    pose = np.eye(4)
    pose[:3, 0] = (1.0, 0.0, 0.0)  # camera x: right
    pose[:3, 1] = (0.0, 0.0, -1.0)  # camera y: down
    pose[:3, 2] = (0.0, 1.0, 0.0)  # camera z: forward
    pose[:3, 3] = position
    return pose


def wall_at(y: float, pixels_per_metre: float = 50.0) -> Rectangle:
    """A 10 m x 6 m wall in the plane y = const, facing -y, top-left corner at x=-5, z=4."""
    texture = Texture.for_surface(0, 0, 10.0, 6.0, pixels_per_metre)
    return Rectangle(
        origin=np.array([-5.0, y, 4.0]),
        axis_u=np.array([1.0, 0.0, 0.0]),
        axis_v=np.array([0.0, 0.0, -1.0]),
        size_u=10.0,
        size_v=6.0,
        texture=texture,
    )


def scene_of(*rectangles: Rectangle) -> Scene:
    return Scene("test", rectangles, np.zeros((3, 2)), corner_radius_m=0.5)


def test_depth_of_a_wall_straight_ahead_is_its_distance_everywhere():
    color, depth = render(scene_of(wall_at(3.0)), CAMERA, looking_along_y((0.0, 0.0, 1.0)))
    # The wall spans +-5 m by -2..4 m; at 3 m the view spans only +-1.8 m by +-1.4 m.
    np.testing.assert_allclose(depth, 3.0, rtol=1e-5)
    assert color.shape == (120, 160, 3) and color.dtype == np.uint8


def test_depth_of_the_floor_follows_the_pinhole_formula():
    height = 1.2
    texture = Texture.for_surface(0, 0, 8.0, 8.0, 20.0)
    floor = Rectangle(
        origin=np.array([-4.0, 8.0, 0.0]),
        axis_u=np.array([1.0, 0.0, 0.0]),
        axis_v=np.array([0.0, -1.0, 0.0]),
        size_u=8.0,
        size_v=8.0,
        texture=texture,
    )
    _, depth = render(scene_of(floor), CAMERA, looking_along_y((0.0, 0.0, height)))
    rows = np.arange(CAMERA.height, dtype=np.float64)
    # A ray through row v meets the floor 1.2 m below at camera z = h * fy / (v - cy).
    with np.errstate(divide="ignore"):
        expected = height * CAMERA.fy / (rows - CAMERA.cy)
    # Rows whose whole width hits the 8 m x 8 m floor: nearer than 6 m (|x| < 0.61 z < 4 m).
    below = (rows > CAMERA.cy) & (expected < 6.0)
    assert below.sum() > 30
    np.testing.assert_allclose(depth[below], np.repeat(expected[below, None], 160, 1), rtol=1e-4)
    assert np.all(np.isnan(depth[rows < CAMERA.cy]))  # sky: nothing hit


def test_a_texel_projects_to_where_its_colour_appears():
    # 50 texels per metre at 2.6 m: about one texel per pixel.
    wall = wall_at(2.625)
    pose = looking_along_y((0.0, 0.0, 1.0))
    color, _ = render(scene_of(wall), CAMERA, pose)
    image = wall.texture.image()
    rng = np.random.default_rng(0)
    # Texels in the part of the wall in view (x in +-1.4 m, z in 0..2 m).
    columns = rng.integers(int(3.8 * 50), int(6.2 * 50), size=300)
    rows = rng.integers(int(2.2 * 50), int(3.8 * 50), size=300)
    points = (
        wall.origin
        + (columns[:, None] + 0.5) / 50.0 * wall.axis_u
        + (rows[:, None] + 0.5) / 50.0 * wall.axis_v
    )
    in_camera = (points - pose[:3, 3]) @ pose[:3, :3]
    u = np.rint(CAMERA.fx * in_camera[:, 0] / in_camera[:, 2] + CAMERA.cx).astype(int)
    v = np.rint(CAMERA.fy * in_camera[:, 1] / in_camera[:, 2] + CAMERA.cy).astype(int)
    rendered = color[v, u].astype(float)
    difference = np.abs(rendered - image[rows, columns]).mean()
    mirrored = np.abs(rendered - image[rows, image.shape[1] - 1 - columns]).mean()
    assert difference < 12.0
    assert mirrored > 3 * difference


def test_nearest_surface_wins_and_back_faces_are_invisible():
    near, far = wall_at(2.0), wall_at(4.0)
    _, depth = render(scene_of(far, near), CAMERA, looking_along_y((0.0, 0.0, 1.0)))
    np.testing.assert_allclose(depth, 2.0, rtol=1e-5)
    # From behind (y = 5, looking +y) the walls face away: nothing is drawn.
    _, depth = render(scene_of(far, near), CAMERA, looking_along_y((0.0, 5.0, 1.0)))
    assert np.all(np.isnan(depth))
