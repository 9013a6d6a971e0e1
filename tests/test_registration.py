import numpy as np
import pytest

from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.registration import DepthRegistration, register_depth
from cloudvslam.types import Camera

# A rig like the Kinect v1's: the depth camera 2.5 cm to the colour camera's left (seen from
# behind), with a longer focal length, turned by a fraction of a degree.
DEPTH_CAMERA = Camera(640, 480, 585.0, 585.0, 320.0, 240.0)
COLOR_CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
COLOR_FROM_DEPTH = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.004, -0.004, 0.001, 1.0])), [-0.025, 0.0001, 0.002]
)


def depth_of_plane(camera, cam_from_world, normal, offset):
    """Depth image of the plane ``normal . X = offset`` (world) seen by a camera."""
    columns, rows = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    rays = np.stack(
        [(columns - camera.cx) / camera.fx, (rows - camera.cy) / camera.fy, np.ones(columns.shape)],
        axis=-1,
    )
    world_from_cam = np.linalg.inv(cam_from_world)
    directions = rays @ world_from_cam[:3, :3].T
    origin = world_from_cam[:3, 3]
    scale = (offset - normal @ origin) / (directions @ normal)
    return (scale * rays[..., 2]).astype(np.float32)


def project(camera, points):
    return np.stack(
        [
            camera.fx * points[:, 0] / points[:, 2] + camera.cx,
            camera.fy * points[:, 1] / points[:, 2] + camera.cy,
        ],
        axis=1,
    )


def test_a_plane_lands_where_the_colour_camera_sees_it():
    # A steep plane in the colour camera's frame (world = colour camera): its depth changes
    # by several millimetres per pixel, so a depth that lands one pixel off is detected.
    normal = np.array([0.6, -0.4, 1.0])
    normal /= np.linalg.norm(normal)
    offset = 2.0
    depth = depth_of_plane(DEPTH_CAMERA, np.linalg.inv(COLOR_FROM_DEPTH), normal, offset)
    registered = register_depth(depth, DEPTH_CAMERA, COLOR_CAMERA, COLOR_FROM_DEPTH)
    assert registered.shape == (480, 640) and registered.dtype == np.float32
    expected = depth_of_plane(COLOR_CAMERA, np.eye(4), normal, offset)
    gradient_v, gradient_u = np.gradient(expected)
    # Within a pixel: rounding to the nearest pixel moves a point by at most half a pixel in
    # u and in v.
    tolerance = 0.5 * (np.abs(gradient_u) + np.abs(gradient_v)) + 1e-5
    valid = np.isfinite(registered)
    # The colour camera's wider field of view is only partly covered by the depth camera.
    assert valid.mean() > 0.6
    assert np.all(np.abs(registered - expected)[valid] <= tolerance[valid])
    # Ignoring the rig's extrinsic puts the depth pixels tens of pixels off.
    unregistered = register_depth(depth, DEPTH_CAMERA, COLOR_CAMERA, np.eye(4))
    both = valid & np.isfinite(unregistered)
    assert np.mean(np.abs(unregistered - expected)[both] > 3 * tolerance[both]) > 0.9
    # A marked depth pixel: its 3D point projects (to a pixel) where it was registered.
    row, column = 100, 500
    point_depth = np.array(
        [
            (column - DEPTH_CAMERA.cx) / DEPTH_CAMERA.fx * depth[row, column],
            (row - DEPTH_CAMERA.cy) / DEPTH_CAMERA.fy * depth[row, column],
            depth[row, column],
        ]
    )
    point_color = COLOR_FROM_DEPTH[:3, :3] @ point_depth + COLOR_FROM_DEPTH[:3, 3]
    u, v = np.rint(project(COLOR_CAMERA, point_color[None])[0]).astype(int)
    assert registered[v, u] == pytest.approx(point_color[2], abs=1e-3)


def test_with_identical_cameras_and_no_offset_the_depth_is_unchanged():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (48, 64)).astype(np.float32)
    camera = Camera(64, 48, 60.0, 60.0, 31.5, 23.5)
    registered = register_depth(depth, camera, camera, np.eye(4))
    assert np.allclose(registered, depth, atol=1e-6)


def test_the_nearest_surface_wins():
    # A far wall at 3 m and a near box at 1 m in front of part of it; the colour camera sits
    # beside the depth camera, so it sees the box shifted against the wall, and where both
    # land on one colour pixel the box must win.
    depth = np.full((480, 640), 3.0, dtype=np.float32)
    depth[200:280, 280:360] = 1.0
    registered = register_depth(depth, DEPTH_CAMERA, COLOR_CAMERA, COLOR_FROM_DEPTH)
    # Where the box lands: project its centre.
    centre_depth = np.array([0.0, 0.0, 1.0])  # depth pixel (320, 240) is the principal point
    centre = COLOR_FROM_DEPTH[:3, :3] @ centre_depth + COLOR_FROM_DEPTH[:3, 3]
    u, v = np.rint(project(COLOR_CAMERA, centre[None])[0]).astype(int)
    box = registered[v - 20 : v + 20, u - 20 : u + 20]
    assert np.all(np.isfinite(box)) and np.all(np.abs(box - 1.0) < 0.01)
    # No wall depth leaks into the box's interior even though wall pixels are drawn later
    # in row-major order.
    assert np.nanmax(box) < 1.01
    # Beside the box the wall is seen.
    assert registered[v, u + 80] == pytest.approx(3.0, abs=0.02)


def test_pixels_outside_the_colour_image_are_dropped():
    # A colour camera looking at a small part of the depth image: most depth pixels fall
    # outside and must not wrap around or clip to the border.
    narrow = Camera(64, 48, 525.0, 525.0, 31.5, 23.5)
    depth = np.full((480, 640), 2.0, dtype=np.float32)
    depth[:, :320] = 1.5  # left half nearer; left of the narrow view, so never visible
    registered = register_depth(depth, DEPTH_CAMERA, narrow, np.eye(4))
    assert registered.shape == (48, 64)
    assert np.all(np.isfinite(registered))
    # The centre column (u = 320 in the depth image) is the boundary; the narrow view spans
    # only the central +-32 * 585/525 depth pixels, so it sees both halves but nothing else.
    assert np.all(np.abs(registered[:, -10:] - 2.0) < 1e-5)
    assert np.all(np.abs(registered[:, :10] - 1.5) < 1e-5)
    # Shifted so that the view leaves the depth image: those colour pixels stay invalid.
    shifted = register_depth(depth, DEPTH_CAMERA, narrow, pose_from_rt(np.eye(3), [0.0, 1.2, 2.0]))
    assert np.isnan(shifted).any()


def test_holes_stay_invalid():
    depth = np.full((480, 640), 2.0, dtype=np.float32)
    depth[100:140, 100:140] = np.nan
    depth[300:340, 400:440] = 0.0  # 0 is invalid too (raw Kinect)
    depth[0:5, 0:5] = -1.0
    registration = DepthRegistration(DEPTH_CAMERA, COLOR_CAMERA, COLOR_FROM_DEPTH)
    registered = registration.register(depth)
    assert np.isfinite(registered).any()
    assert not np.any(registered <= 0)
    # The centres of the holes, moved into the colour image, have no depth.
    for row, column in ((120, 120), (320, 420)):
        ray = np.array(
            [
                (column - DEPTH_CAMERA.cx) / DEPTH_CAMERA.fx,
                (row - DEPTH_CAMERA.cy) / DEPTH_CAMERA.fy,
                1,
            ]
        )
        point = COLOR_FROM_DEPTH[:3, :3] @ (2.0 * ray) + COLOR_FROM_DEPTH[:3, 3]
        u, v = np.rint(project(COLOR_CAMERA, point[None])[0]).astype(int)
        assert np.all(np.isnan(registered[v - 5 : v + 5, u - 5 : u + 5]))


def test_a_depth_map_of_the_wrong_size_is_an_error():
    registration = DepthRegistration(DEPTH_CAMERA, COLOR_CAMERA, COLOR_FROM_DEPTH)
    with pytest.raises(ValueError, match="depth map is 320x240"):
        registration.register(np.ones((240, 320), dtype=np.float32))
    with pytest.raises(ValueError, match="finite"):
        DepthRegistration(DEPTH_CAMERA, COLOR_CAMERA, np.full((4, 4), np.nan))


def test_a_rendered_room_registers_to_what_the_colour_camera_sees():
    """Known answer: the synthetic room rendered by a depth camera at the rig's pose,
    registered, against the same room rendered by the colour camera itself."""
    from cloudvslam.registration import RigDepth
    from cloudvslam.synth import SynthSettings, make_scene, make_trajectory
    from cloudvslam.synth.generate import render_frame
    from cloudvslam.types import CameraRig

    color = Camera(320, 240, 262.5, 262.5, 159.5, 119.5)
    depth_camera = Camera(320, 240, 292.5, 292.5, 160.0, 120.0)
    rig = CameraRig(color, depth_camera, COLOR_FROM_DEPTH, "depth")
    settings = SynthSettings(scene="room", width=320, height=240, fps=2.0, laps=1)
    scene = make_scene(settings)
    world_from_color = make_trajectory(settings, scene).world_from_cam[5]
    _, seen_by_depth = render_frame(scene, depth_camera, world_from_color @ COLOR_FROM_DEPTH)
    _, expected = render_frame(scene, color, world_from_color)
    registered = RigDepth(rig).register(seen_by_depth)
    both = np.isfinite(registered) & np.isfinite(expected)
    assert both.mean() > 0.8
    error = np.abs(registered - expected)[both]
    # Nearest-pixel rounding: most pixels agree to a millimetre; edges (a pixel off across a
    # depth step) are few.
    assert np.median(error) < 1e-3
    assert np.mean(error < 0.01) > 0.97


def test_rig_depth_undistorts_registered_depth_of_a_distorted_camera():
    from cloudvslam.features import distort_points
    from cloudvslam.registration import RigDepth
    from cloudvslam.types import CameraRig

    camera = Camera(64, 48, 60.0, 60.0, 31.5, 23.5, k1=0.2)
    rows, columns = np.mgrid[0:48, 0:64]
    depth = (1.0 + columns / 100 + rows / 10000).astype(np.float32)
    moved = RigDepth(CameraRig.registered(camera)).register(depth)
    u, v = 50, 40
    raw_u, raw_v = np.rint(distort_points(np.array([[u, v]], float), camera)[0]).astype(int)
    assert moved[v, u] == pytest.approx(depth[raw_v, raw_u])
    # Pinhole and registered: nothing to do, any size.
    pinhole = CameraRig.registered(camera.pinhole())
    assert RigDepth(pinhole).register(depth[::2, ::2]) is not None
    np.testing.assert_array_equal(RigDepth(pinhole).register(depth), depth)
