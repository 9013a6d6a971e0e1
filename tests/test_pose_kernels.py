"""The fast RGB-D pose and depth registration against the code they replaced.

``reference_pose`` keeps the pre-optimization guided matcher, PnP and RGB-D refinements, pose
estimator and z-buffer verbatim. Every implementation here must give their answers: the C
kernels (``pose_kernels.c``, each search path the CPU runs) and the numpy fallback used where
the extension is not built. Matches and registered depth are compared exactly, poses to far
below the 1e-6 (metres, radians) asked of them.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from testing.pose_inputs import capture_pose_inputs, rotation_difference_rad
from testing.requirements import skip_or_fail

import reference_pose as reference
from cloudvslam import matching, registration, rgbd_pose
from cloudvslam.geometry import invert_pose, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.matching import GuidedMatcher, refine_pose, stack_landmark_points
from cloudvslam.pose import PoseEstimator
from cloudvslam.registration import DepthRegistration
from cloudvslam.rgbd_pose import PosePrior, back_project, depth_sigma_m, refine_rgbd
from cloudvslam.types import Camera, Features, Landmark, PoseSource

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
NATIVE = matching._pose_kernels
# "numpy": the fallback; "portable" and "avx2": the C kernels on that code path.
IMPLEMENTATIONS = ["numpy", "portable", "avx2"]


@pytest.fixture(params=IMPLEMENTATIONS)
def implementation(request, monkeypatch) -> str:
    """Runs a test with one implementation of the pose kernels."""
    name = request.param
    if name == "numpy":
        for module in (matching, rgbd_pose, registration):
            monkeypatch.setattr(module, "_pose_kernels", None)
        return name
    if NATIVE is None:
        skip_or_fail("the pose kernels (cloudvslam._pose_kernels) are not built")
    if name not in NATIVE.search_paths():
        pytest.skip(f"this CPU does not run the {name} code path")
    monkeypatch.setattr(GuidedMatcher, "SEARCH_PATH", name)
    monkeypatch.setattr(rgbd_pose._RgbdSystem, "PATH", name)
    return name


def assert_same_pose(actual: np.ndarray, expected: np.ndarray, tolerance: float = 1e-9) -> None:
    assert np.all(np.isfinite(actual)) == np.all(np.isfinite(expected))
    if np.all(np.isfinite(expected)):
        assert np.abs(actual[:3, 3] - expected[:3, 3]).max() <= tolerance
        assert rotation_difference_rad(actual, expected) <= tolerance


def random_pose(rng: np.random.Generator, translation_m: float = 1.0) -> np.ndarray:
    quat = np.append(rng.normal(0, 0.3, 3), 1.0)
    return pose_from_rt(rotation_from_quat_xyzw(quat), rng.normal(0, translation_m, 3))


def nudge(rng: np.random.Generator, cam_from_world: np.ndarray, scale: float) -> np.ndarray:
    """The pose moved by a small random motion (scale: radians and metres)."""
    rotation = cv2.Rodrigues(rng.normal(0, scale, 3).reshape(3, 1))[0]
    return pose_from_rt(rotation, rng.normal(0, scale, 3)) @ cam_from_world


# ---- the RGB-D refinement --------------------------------------------------------------


def rgbd_problem(rng: np.random.Generator, count: int):
    """A pose, map points seen from it with matched keypoints and depths: noise, outliers,
    missing depth, non-finite points and points behind the camera."""
    truth = invert_pose(random_pose(rng))
    uv = np.column_stack([rng.uniform(0, 640, count), rng.uniform(0, 480, count)])
    z = rng.uniform(0.5, 5.0, count)
    points_world = (back_project(uv, z, CAMERA) - truth[:3, 3]) @ truth[:3, :3]
    keypoints_uv = uv + rng.normal(0, 0.7, (count, 2))
    depth = z + rng.normal(0, 1, count) * depth_sigma_m(z)
    outliers = rng.random(count) < 0.25
    keypoints_uv[outliers] = rng.uniform(0, 640, (int(outliers.sum()), 2))
    depth[rng.random(count) < 0.15] = np.nan
    depth[rng.random(count) < 0.05] = rng.uniform(0.3, 6, 1)
    behind = rng.random(count) < 0.05
    points_world[behind] = (back_project(uv[behind], -z[behind], CAMERA) - truth[:3, 3]) @ truth[
        :3, :3
    ]
    points_world[rng.random(count) < 0.03] = np.nan
    start = nudge(rng, truth, 0.01)
    return start, points_world, keypoints_uv, depth


REFINE_SETTINGS = [
    {},
    {"depth_weight": 3.0, "huber": 2.0},
    {"depth_weight": 0.0},
    {"iterations": 1},
    {"iterations": 20, "tolerance": 1e-12},
    {"pixel_sigma": 2.5, "huber": 1.0, "inlier_px": 2.0, "inlier_sigmas": 1.5},
]


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("settings", REFINE_SETTINGS)
def test_refine_rgbd_gives_the_old_answer(implementation, seed, settings):
    rng = np.random.default_rng(seed)
    count = [0, 3, 5, 6, 7, 40, 300, 1500][seed]
    start, points_world, keypoints_uv, depth = rgbd_problem(rng, count)
    weights = rng.uniform(0.05, 1.0, count) if seed % 2 else None
    new = refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, weights=weights, **settings)
    old = reference.refine_rgbd(
        start, points_world, keypoints_uv, depth, CAMERA, weights=weights, **settings
    )
    assert new.iterations == old.iterations
    assert_same_pose(new.cam_from_world, old.cam_from_world)
    np.testing.assert_array_equal(new.reprojection_inliers, old.reprojection_inliers)
    np.testing.assert_array_equal(new.depth_inliers, old.depth_inliers)
    if count < 6:
        np.testing.assert_array_equal(new.cam_from_world, start)


@pytest.mark.parametrize("seed", range(4))
def test_refine_rgbd_with_a_prior_gives_the_old_answer(implementation, seed):
    rng = np.random.default_rng(100 + seed)
    start, points_world, keypoints_uv, depth = rgbd_problem(rng, 400)
    prior = PosePrior(nudge(rng, start, 0.005), 0.002, 0.001)
    new = refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, prior=prior)
    old = reference.refine_rgbd(start, points_world, keypoints_uv, depth, CAMERA, prior=prior)
    assert new.iterations == old.iterations
    assert_same_pose(new.cam_from_world, old.cam_from_world)


COVARIANCE_SETTINGS = [
    {},
    {"depth_weight": 3.0, "huber": 2.0},
    {"depth_weight": 0.0, "huber": 1e9},
    {"pixel_sigma": 2.5, "huber": 1.0},
]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("settings", COVARIANCE_SETTINGS)
def test_pose_covariance_in_c_equals_the_numpy_sums(monkeypatch, seed, settings):
    """The covariance's sums in C (``rgbd_covariance_sums``) against the numpy terms of
    ``_weighted_rows`` / ``_huber_hessian`` on problems with outliers beyond both Huber
    thresholds, missing depth, non-finite points and points behind the camera."""
    if NATIVE is None:
        skip_or_fail("the pose kernels (cloudvslam._pose_kernels) are not built")
    rng = np.random.default_rng(200 + seed)
    count = [0, 6, 7, 40, 300, 1500][seed]
    start, points_world, keypoints_uv, depth = rgbd_problem(rng, count)
    weights = rng.uniform(0.05, 1.0, count) if seed % 2 else None
    prior = PosePrior(nudge(rng, start, 0.005), 0.002, 0.001) if seed % 3 == 2 else None
    arguments = (start, points_world, keypoints_uv, depth, CAMERA)
    options = {"weights": weights, "prior": prior, **settings}
    native = rgbd_pose.pose_covariance(*arguments, **options)
    monkeypatch.setattr(rgbd_pose, "_pose_kernels", None)
    expected = rgbd_pose.pose_covariance(*arguments, **options)
    assert (native is None) == (expected is None)
    if expected is not None:
        np.testing.assert_allclose(native, expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
    assert (expected is None) == (count < 7)


def test_refine_rgbd_keeps_a_pose_with_every_point_behind(implementation):
    rng = np.random.default_rng(7)
    start, points_world, keypoints_uv, depth = rgbd_problem(rng, 50)
    behind = pose_from_rt(np.diag([-1.0, 1.0, -1.0]), np.zeros(3)) @ start  # turned around
    new = refine_rgbd(behind, points_world, keypoints_uv, depth, CAMERA)
    old = reference.refine_rgbd(behind, points_world, keypoints_uv, depth, CAMERA)
    assert new.iterations == old.iterations
    np.testing.assert_array_equal(new.cam_from_world, old.cam_from_world)


# ---- the guided matcher ------------------------------------------------------------------


def matching_problem(rng: np.random.Generator, queries: int, points: int):
    """Query features and map points (world) seen from a pose: most points near a keypoint
    with a close descriptor, some keypoints at the very same position (as ORB makes them,
    some with the same descriptor), points off the image, behind the camera or NaN."""
    truth = invert_pose(random_pose(rng))
    uv = np.column_stack([rng.uniform(-10, 650, queries), rng.uniform(-10, 490, queries)])
    descriptors = rng.integers(0, 256, (queries, 32), dtype=np.uint8)
    if queries > 10:
        copies = rng.integers(0, queries, queries // 8)
        uv[-len(copies) :] = uv[copies]
        same = rng.random(len(copies)) < 0.5
        descriptors[-len(copies) :][same] = descriptors[copies][same]
    features = Features(uv.astype(np.float32), descriptors)
    seen = rng.integers(0, max(queries, 1), points) if queries else np.zeros(points, int)
    if queries:
        point_uv = features.keypoints_uv[seen].astype(np.float64)
        point_uv += rng.normal(0, 1.5, (points, 2))
    else:
        point_uv = rng.uniform(0, 640, (points, 2))
    z = rng.uniform(0.5, 6.0, points)
    z[rng.random(points) < 0.05] *= -1.0
    points_world = (back_project(point_uv, z, CAMERA) - truth[:3, 3]) @ truth[:3, :3]
    points_world[rng.random(points) < 0.02] = np.nan
    words = rng.integers(0, 256, (points, 32), dtype=np.uint8)
    if queries:
        close = rng.random(points) < 0.8
        words[close] = descriptors[seen[close]]
        flips = rng.random(words.shape) < 0.04
        words[flips & close[:, None]] ^= np.uint8(0x11)
    return truth, features, points_world, np.ascontiguousarray(words).view(np.uint64)


MATCH_CALLS = [
    # (motion scale, radius, max_distance, neighbours): rounds that move the projections a
    # little (the candidates are reused), a lot (searched again), other radii and limits.
    (0.0005, 8.0, 50, 4),
    (0.001, 8.0, 50, 4),
    (0.0, 8.0, 100, 4),
    (0.02, 8.0, 50, 4),
    (0.001, 8.0, 50, 4),
    (0.0, 5.0, 64, 4),
    (0.001, 5.0, 64, 1),
    (0.0, 12.0, 256, 10),
    (0.001, 8.0, 10_000, 4),
    (0.0, 8.0, 0, 4),
]


@pytest.mark.parametrize("seed", range(10))
def test_guided_matching_gives_the_old_matches(implementation, seed):
    rng = np.random.default_rng(seed)
    queries, points = [(1500, 3000), (800, 800), (2000, 300), (5, 200), (1, 50)][seed % 5]
    truth, features, points_world, words = matching_problem(rng, queries, points)
    new = GuidedMatcher(features, CAMERA, points_world, words)
    old = reference.GuidedMatcher(features, CAMERA, points_world, words)
    pose = nudge(rng, truth, 0.002)
    for scale, radius, max_distance, neighbours in MATCH_CALLS:
        pose = nudge(rng, pose, scale)
        got = new.match(pose, radius, max_distance, neighbours)
        expected = old.match(pose, radius, max_distance, neighbours)
        assert got[0].dtype == np.int64 and got[1].dtype == np.int64
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_guided_matching_of_empty_inputs(implementation):
    rng = np.random.default_rng(3)
    truth, features, points_world, words = matching_problem(rng, 100, 100)
    empty = Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
    for query, points, point_words in (
        (empty, points_world, words),
        (features, points_world[:0], words[:0]),
    ):
        got = GuidedMatcher(query, CAMERA, points, point_words).match(truth, 8.0, 50)
        expected = reference.GuidedMatcher(query, CAMERA, points, point_words).match(truth, 8.0, 50)
        assert len(got[0]) == len(expected[0]) == 0


def test_a_matcher_with_other_points_shares_only_the_query(implementation):
    rng = np.random.default_rng(11)
    truth, features, points_world, words = matching_problem(rng, 900, 1200)
    first = GuidedMatcher(features, CAMERA, points_world[:600], words[:600])
    first.match(truth, 8.0, 50)
    second = first.with_points(points_world[600:], words[600:])
    got = second.match(truth, 8.0, 50)
    expected = reference.GuidedMatcher(features, CAMERA, points_world[600:], words[600:]).match(
        truth, 8.0, 50
    )
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])


def test_the_search_paths_find_the_same_candidates():
    if NATIVE is None:
        skip_or_fail("the pose kernels (cloudvslam._pose_kernels) are not built")
    if "avx2" not in NATIVE.search_paths():
        pytest.skip("this CPU does not run the avx2 search path")
    rng = np.random.default_rng(5)
    for queries, points in ((1500, 3000), (300, 2000), (3, 100)):
        truth, features, points_world, words = matching_problem(rng, queries, points)
        searched = {}
        for path in ("avx2", "portable"):
            matcher = GuidedMatcher(features, CAMERA, points_world, words)
            matcher.SEARCH_PATH = path
            projected, in_front = matcher._project(points_world, truth)
            for radius, neighbours in ((8.0, 4), (3.0, 1), (20.0, 12)):
                cache = matcher._search(projected, in_front, radius, neighbours)
                searched.setdefault((radius, neighbours), []).append(cache)
        for avx2, portable in searched.values():
            np.testing.assert_array_equal(avx2.rows, portable.rows)
            np.testing.assert_array_equal(avx2.candidates, portable.candidates)
            np.testing.assert_array_equal(avx2.hamming, portable.hamming)


def landmarks_of(rng: np.random.Generator, features: Features, points_world, words, parts=3):
    """Split map points into landmarks (as a database holds them)."""
    descriptors = words.view(np.uint8)
    landmarks = []
    for number, rows in enumerate(np.array_split(np.arange(len(points_world)), parts)):
        landmarks.append(
            Landmark(
                id=number,
                timestamp_ns=0,
                world_from_cam=np.eye(4),
                camera=CAMERA,
                features=Features(
                    rng.uniform(0, 640, (len(rows), 2)).astype(np.float32), descriptors[rows]
                ),
                points_world=points_world[rows].astype(np.float32),
            )
        )
    return landmarks


@pytest.mark.parametrize("seed", range(4))
def test_refine_pose_gives_the_old_answer(implementation, seed):
    rng = np.random.default_rng(20 + seed)
    truth, features, points_world, words = matching_problem(rng, 1200, 2400)
    landmarks = landmarks_of(rng, features, points_world, words)
    start = nudge(rng, truth, 0.003)
    points, point_words, _ = stack_landmark_points(landmarks)
    new_matcher = GuidedMatcher(features, CAMERA, points, point_words)
    seed_rows, seed_query = new_matcher.match(start, 8.0, 50)
    seed_points = points[seed_rows[:60]]
    seed_uv = features.keypoints_uv[seed_query[:60]].astype(np.float64)
    arguments = (features, CAMERA, start, seed_points, seed_uv, landmarks, 4.0, 8.0, 50, 2)
    new = refine_pose(*arguments, GuidedMatcher(features, CAMERA, points, point_words))
    old = reference.refine_pose(*arguments)
    assert new.inliers == old.inliers
    assert_same_pose(new.world_from_cam, old.world_from_cam)


# ---- the depth registration --------------------------------------------------------------

DEPTH_CAMERA = Camera(640, 480, 585.0, 585.0, 320.0, 240.0)
COLOR_FROM_DEPTH = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.004, -0.004, 0.001, 1.0])), [-0.025, 0.0001, 0.002]
)
RIGS = [
    (DEPTH_CAMERA, CAMERA, COLOR_FROM_DEPTH),
    (DEPTH_CAMERA, CAMERA, np.eye(4)),
    (DEPTH_CAMERA, Camera(64, 48, 525.0, 525.0, 31.5, 23.5), pose_from_rt(np.eye(3), [0, 1, 2])),
    (Camera(320, 240, 290.0, 291.0, 160.2, 119.7, k1=0.1, p2=0.001), CAMERA, COLOR_FROM_DEPTH),
]


def awkward_depth(rng: np.random.Generator, camera: Camera) -> np.ndarray:
    """Depth with holes (NaN, 0), invalid values (negative, infinite), near and far."""
    depth = rng.uniform(0.2, 8.0, (camera.height, camera.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    depth[rng.random(depth.shape) < 0.05] = 0.0
    depth[rng.random(depth.shape) < 0.01] = -1.0
    depth[rng.random(depth.shape) < 0.01] = np.inf
    depth[rng.random(depth.shape) < 0.01] = -np.inf
    depth[rng.random(depth.shape) < 0.005] = 1e-7
    depth[rng.random(depth.shape) < 0.005] = 3e38
    depth[:20, :20] = 1.0  # a flat patch: many depth pixels land on one colour pixel
    return depth


@pytest.mark.parametrize("rig", range(len(RIGS)))
def test_registration_is_bit_for_bit_the_old(implementation, rig):
    depth_camera, color_camera, color_from_depth = RIGS[rig]
    new = DepthRegistration(depth_camera, color_camera, color_from_depth)
    old = reference.DepthRegistration(depth_camera, color_camera, color_from_depth)
    rng = np.random.default_rng(rig)
    for depth in (
        awkward_depth(rng, depth_camera),
        np.full((depth_camera.height, depth_camera.width), np.nan, np.float32),
        awkward_depth(rng, depth_camera).astype(np.float64),
    ):
        got, expected = new.register(depth), old.register(depth)
        assert got.dtype == expected.dtype == np.float32 and got.shape == expected.shape
        np.testing.assert_array_equal(got.view(np.uint32), expected.view(np.uint32))


# ---- real frames -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def seven_scenes_queries(seven_scenes, seven_scenes_db):
    """Twenty consecutive 7-Scenes queries with depth and the candidates their search
    ranked (the inputs of the pose stage), from frame 500 on."""
    captured_inputs = capture_pose_inputs(seven_scenes, seven_scenes_db, range(500, 520))
    assert len(captured_inputs[3]) >= 15
    return captured_inputs


def test_seven_scenes_poses_and_matches_are_the_old(implementation, seven_scenes_queries):
    landmark_map, settings, reprojection_px, captured = seven_scenes_queries
    calls: dict[str, list] = {"new": [], "old": []}

    def recording(cls, name):
        original = cls.match

        def match(self, *arguments, **keywords):
            result = original(self, *arguments, **keywords)
            calls[name].append(result)
            return result

        return match

    new = PoseEstimator(landmark_map, PoseSource.RGBD, settings, reprojection_px)
    old = reference.PoseEstimator(landmark_map, PoseSource.RGBD, settings, reprojection_px)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(GuidedMatcher, "match", recording(GuidedMatcher, "new"))
        patch.setattr(reference.GuidedMatcher, "match", recording(reference.GuidedMatcher, "old"))
        for query, ranked, use_motion in captured:
            estimated = new.estimate(query, ranked, use_motion)
            got, got_source = estimated.world_from_cam, estimated.source
            expected, expected_source = old.estimate(query, ranked, use_motion)
            assert got_source is expected_source is PoseSource.RGBD
            assert_same_pose(got, expected, 1e-9)
    assert len(calls["new"]) == len(calls["old"]) >= 4 * len(captured)
    for got, expected in zip(calls["new"], calls["old"], strict=True):
        np.testing.assert_array_equal(got[0], expected[0])
        np.testing.assert_array_equal(got[1], expected[1])


def test_seven_scenes_registration_is_bit_for_bit_the_old(implementation, seven_scenes):
    from cloudvslam.datasets import open_dataset
    from cloudvslam.datasets.seven_scenes import DEPTH_UNITS_PER_METRE, INVALID_DEPTH, read_depth

    dataset = open_dataset(seven_scenes)
    rig = dataset.rig
    new = DepthRegistration(rig.depth, rig.color.pinhole(), rig.color_from_depth)
    old = reference.DepthRegistration(rig.depth, rig.color.pinhole(), rig.color_from_depth)
    for index in (0, 500, 777, 999):
        path = seven_scenes / f"frame-{index:06d}.depth.png"
        raw = read_depth(path, DEPTH_UNITS_PER_METRE, INVALID_DEPTH)
        got, expected = new.register(raw), old.register(raw)
        assert np.isfinite(expected).mean() > 0.5
        np.testing.assert_array_equal(got.view(np.uint32), expected.view(np.uint32))
