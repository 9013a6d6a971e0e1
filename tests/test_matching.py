import numpy as np

from cloudvslam.geometry import invert_pose, pose_errors, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.kernels import make_kernel
from cloudvslam.matching import Matches, ratio_test, refine_pose, verify_fundamental, verify_pnp
from cloudvslam.types import Camera, Features, Landmark

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)


def naive_ratio_matches(query, train, ratio, max_distance):
    """Reference: loops over all pairs; one match per train row, the closest query winning."""
    chosen = {}
    for q, descriptor in enumerate(query):
        distances = [int(np.unpackbits(np.bitwise_xor(descriptor, row)).sum()) for row in train]
        order = sorted(range(len(train)), key=lambda t: (distances[t], t))
        best = order[0]
        second = distances[order[1]] if len(order) > 1 else 257
        passes = distances[best] <= max_distance and distances[best] < ratio * second
        if passes and (best not in chosen or (distances[best], q) < chosen[best]):
            chosen[best] = (distances[best], q)
    return sorted((q, t, d) for t, (d, q) in chosen.items())


def test_ratio_test_equals_a_naive_reference():
    rng = np.random.default_rng(0)
    train = rng.integers(0, 256, (120, 32), dtype=np.uint8)
    # Queries: noisy copies of train rows (bits flipped), some duplicates, some random.
    query = train[rng.integers(0, 120, 80)].copy()
    flips = rng.random(query.shape) < 0.03
    query[flips] ^= np.uint8(1 << 3)
    query[:5] = query[5]
    query = np.vstack([query, rng.integers(0, 256, (20, 32), dtype=np.uint8)])
    knn = make_kernel("numpy").knn2(query, train, np.array([0, len(train)]))
    matches = ratio_test(
        knn.best_index[0], knn.best_distance[0], knn.second_distance[0], 0, 0.8, 64
    )
    got = sorted(
        zip(
            matches.query_indices.tolist(),
            matches.landmark_indices.tolist(),
            matches.distances.tolist(),
            strict=True,
        )
    )
    assert got == naive_ratio_matches(query, train, 0.8, 64)
    assert len(got) > 40


def synthetic_scene(seed=0, count=300):
    rng = np.random.default_rng(seed)
    points = np.column_stack(
        [rng.uniform(-2, 2, count), rng.uniform(-1.5, 1.5, count), rng.uniform(3, 6, count)]
    )
    rotation = rotation_from_quat_xyzw(np.array([0.05, -0.1, 0.02, 1.0]))
    world_from_cam = pose_from_rt(rotation, [0.3, -0.2, 0.5])
    cam_from_world = invert_pose(world_from_cam)
    # points are generated in the camera frame, so put them in the world
    points_world = points @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]
    points_cam = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uv = np.column_stack(
        [
            CAMERA.fx * points_cam[:, 0] / points_cam[:, 2] + CAMERA.cx,
            CAMERA.fy * points_cam[:, 1] / points_cam[:, 2] + CAMERA.cy,
        ]
    )
    return rng, points_world, uv, world_from_cam


def test_pnp_recovers_a_known_pose_despite_outliers():
    rng, points_world, uv, world_from_cam = synthetic_scene()
    noisy = uv + rng.normal(0, 0.5, uv.shape)
    outliers = rng.random(len(uv)) < 0.4
    noisy[outliers] = rng.uniform([0, 0], [640, 480], (outliers.sum(), 2))
    matches = Matches(
        np.arange(len(uv), dtype=np.int32),
        np.arange(len(uv), dtype=np.int32),
        np.zeros(len(uv), np.int32),
    )
    result = verify_pnp(
        noisy.astype(np.float32),
        points_world.astype(np.float32),
        matches,
        CAMERA,
        4.0,
        200,
        0.999,
        12,
    )
    assert result.cam_from_world is not None
    translation, rotation = pose_errors(invert_pose(result.cam_from_world), world_from_cam)
    assert translation < 0.02 and rotation < 0.5
    # The inliers are (nearly) exactly the non-outliers.
    agreement = np.mean(result.inliers == ~outliers)
    assert agreement > 0.95


def test_pnp_gives_no_pose_for_random_correspondences():
    rng, points_world, _, _ = synthetic_scene(seed=1)
    random_uv = rng.uniform([0, 0], [640, 480], (len(points_world), 2)).astype(np.float32)
    matches = Matches(
        np.arange(len(points_world), dtype=np.int32),
        np.arange(len(points_world), dtype=np.int32),
        np.zeros(len(points_world), np.int32),
    )
    result = verify_pnp(
        random_uv, points_world.astype(np.float32), matches, CAMERA, 4.0, 200, 0.99, 12
    )
    assert result.count < 12


def test_fundamental_verification_separates_consistent_from_random():
    rng, points_world, uv, world_from_cam = synthetic_scene(seed=2)
    # A second camera 0.3 m to the side sees the same points.
    other = world_from_cam @ pose_from_rt(
        rotation_from_quat_xyzw(np.array([0, 0.05, 0, 1.0])), [0.3, 0, 0]
    )
    cam_from_world = invert_pose(other)
    points_cam = points_world @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    uv2 = np.column_stack(
        [
            CAMERA.fx * points_cam[:, 0] / points_cam[:, 2] + CAMERA.cx,
            CAMERA.fy * points_cam[:, 1] / points_cam[:, 2] + CAMERA.cy,
        ]
    )
    index = np.arange(len(uv), dtype=np.int32)
    matches = Matches(index, index, np.zeros(len(uv), np.int32))
    good = verify_fundamental(
        uv.astype(np.float32), uv2.astype(np.float32), matches, 2.0, 500, 0.99, 12
    )
    bad = verify_fundamental(
        uv.astype(np.float32), rng.permutation(uv2).astype(np.float32), matches, 2.0, 500, 0.99, 12
    )
    assert good.count > 0.9 * len(uv)
    assert bad.count < 0.5 * good.count


def test_guided_refinement_uses_more_points_and_stays_accurate():
    rng, points_world, uv, world_from_cam = synthetic_scene(seed=3, count=400)
    descriptors = rng.integers(0, 256, (400, 32), dtype=np.uint8)
    query = Features((uv + rng.normal(0, 0.3, uv.shape)).astype(np.float32), descriptors.copy())
    landmark = Landmark(
        7,
        0,
        np.eye(4),
        CAMERA,
        Features(uv.astype(np.float32), descriptors),
        points_world.astype(np.float32),
    )
    # Seed: 30 correspondences and a slightly wrong pose.
    seed_rows = np.arange(30)
    start = invert_pose(world_from_cam @ pose_from_rt(np.eye(3), [0.01, 0.0, 0.0]))
    estimate = refine_pose(
        query,
        CAMERA,
        start,
        points_world[seed_rows],
        query.keypoints_uv[seed_rows].astype(np.float64),
        [landmark],
        3.0,
        8.0,
        50,
        2,
    )
    translation, rotation = pose_errors(estimate.world_from_cam, world_from_cam)
    assert translation < 0.01 and rotation < 0.2
    assert estimate.inliers > 350
