import numpy as np
import pytest

from cloudvslam.features import FeatureExtractor, distort_points, undistort_keypoints
from cloudvslam.types import Camera

KINECT = Camera(640, 480, 532.4, 532.8, 319.8, 240.0, k1=-0.133, k2=0.088)
FREIBURG1 = Camera(640, 480, 517.3, 516.5, 318.6, 255.3, 0.2624, -0.9531, -0.0054, 0.0026, 1.1633)


@pytest.mark.parametrize("camera", [KINECT, FREIBURG1])
def test_undistortion_inverts_opencvs_projection(camera):
    """Cross-check against OpenCV's forward model: points projected with distortion
    (cv2.projectPoints) come back to their pinhole projection."""
    import cv2

    rng = np.random.default_rng(0)
    points = np.column_stack(
        [rng.uniform(-0.5, 0.5, 500), rng.uniform(-0.4, 0.4, 500), rng.uniform(1.0, 3.0, 500)]
    )
    raw, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), camera.matrix(), camera.distortion)
    pinhole = points[:, :2] / points[:, 2:] * [camera.fx, camera.fy] + [camera.cx, camera.cy]
    undistorted = undistort_keypoints(raw.reshape(-1, 2), camera)
    assert undistorted.dtype == np.float32
    np.testing.assert_allclose(undistorted, pinhole, atol=2e-3)
    np.testing.assert_allclose(distort_points(pinhole, camera), raw.reshape(-1, 2), atol=1e-6)


def test_a_pinhole_camera_leaves_keypoints_alone():
    camera = KINECT.pinhole()
    uv = np.array([[0.0, 0.0], [639.0, 479.0]], dtype=np.float32)
    np.testing.assert_array_equal(undistort_keypoints(uv, camera), uv)
    assert not camera.has_distortion and KINECT.has_distortion


def test_extraction_undistorts_with_the_camera():
    rng = np.random.default_rng(3)
    image = (rng.random((480, 640)) * 255).astype(np.uint8)
    extractor = FeatureExtractor(n_features=300)
    raw = extractor.extract(image)
    undistorted = extractor.extract(image, camera=KINECT)
    np.testing.assert_array_equal(raw.descriptors, undistorted.descriptors)
    np.testing.assert_allclose(
        undistorted.keypoints_uv, undistort_keypoints(raw.keypoints_uv, KINECT), atol=1e-4
    )
    # Barrel distortion (k1 < 0): undistorted keypoints lie further from the centre.
    centre = np.array([KINECT.cx, KINECT.cy])
    far = np.linalg.norm(raw.keypoints_uv - centre, axis=1) > 250
    assert far.any()
    assert np.all(
        np.linalg.norm(undistorted.keypoints_uv[far] - centre, axis=1)
        > np.linalg.norm(raw.keypoints_uv[far] - centre, axis=1)
    )


def test_scaling_keeps_the_distortion():
    half = KINECT.scaled(0.5)
    assert (half.k1, half.k2) == (KINECT.k1, KINECT.k2)
    assert half.width == 320 and half.fx == pytest.approx(266.2)
