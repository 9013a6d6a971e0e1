"""Pose-graph optimization: loops remove drift, a false loop is down-weighted, fixed nodes stay."""

from __future__ import annotations

import numpy as np
import pytest

from cloudvslam.geometry import align_rigid, invert_pose, pose_from_rt, transform_points
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe
from cloudvslam.mapping.pose_graph import PoseGraphError, optimize_pose_graph
from cloudvslam.mapping.relative import Observation
from cloudvslam.mapping.settings import PoseGraphSettings
from cloudvslam.types import Camera, Features

CAMERA = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)
SIGMA_RAD, SIGMA_M = 0.004, 0.01
INFORMATION = np.diag([1 / SIGMA_RAD**2] * 3 + [1 / SIGMA_M**2] * 3)


def rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def small_motion(rng: np.random.Generator) -> np.ndarray:
    import gtsam

    xi = np.concatenate([rng.normal(0, SIGMA_RAD, 3), rng.normal(0, SIGMA_M, 3)])
    return gtsam.Pose3.Expmap(xi).matrix()


def circle(count: int = 40, radius: float = 3.0) -> np.ndarray:
    """(count, 4, 4) true poses on a circle, the camera looking along the path."""
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    return np.array(
        [
            pose_from_rt(rotation_z(a + np.pi / 2), [radius * np.cos(a), radius * np.sin(a), 0.0])
            for a in angles
        ]
    )


def measure(truth: np.ndarray, kind: EdgeKind, a: int, b: int, rng) -> Edge:
    measured = invert_pose(truth[a]) @ truth[b] @ small_motion(rng)
    return Edge(kind, a, b, measured, INFORMATION.copy(), 100)


def graph(seed: int = 0):
    """Keyframes at dead-reckoned odometry poses; odometry, local and loop edges."""
    rng = np.random.default_rng(seed)
    truth = circle()
    edges = [measure(truth, EdgeKind.ODOMETRY, i, i + 1, rng) for i in range(len(truth) - 1)]
    edges += [measure(truth, EdgeKind.LOCAL, i, i + 2, rng) for i in range(len(truth) - 2)]
    poses = [truth[0]]
    for edge in edges[: len(truth) - 1]:
        poses.append(poses[-1] @ edge.source_from_target)
    loops = [measure(truth, EdgeKind.LOOP, i, len(truth) - 3 + i, rng) for i in range(3)]
    observation = Observation(0, 0, CAMERA, Features(np.zeros((0, 2)), np.zeros((0, 32))), None)
    keyframes = [Keyframe(i, observation, pose) for i, pose in enumerate(poses)]
    return truth, keyframes, edges, loops


def ate(poses: np.ndarray, truth: np.ndarray) -> float:
    alignment = align_rigid(poses[:, :3, 3], truth[:, :3, 3])
    residual = transform_points(alignment, poses[:, :3, 3]) - truth[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def optimized(keyframes, edges, settings=None) -> tuple[np.ndarray, object]:
    result = optimize_pose_graph(keyframes, edges, settings or PoseGraphSettings())
    return np.array([result.world_from_cam[k.id] for k in keyframes]), result


def test_loops_remove_the_drift_of_odometry():
    truth, keyframes, edges, loops = graph()
    odometry = np.array([k.world_from_cam for k in keyframes])
    chain, _ = optimized(keyframes, edges)
    closed, result = optimized(keyframes, edges + loops)
    drift_before = np.linalg.norm(odometry[-1, :3, 3] - truth[-1, :3, 3])
    drift_after = np.linalg.norm(closed[-1, :3, 3] - truth[-1, :3, 3])
    assert drift_before > 0.05
    assert drift_after < drift_before / 3
    assert ate(closed, truth) < ate(odometry, truth) / 2
    assert ate(closed, truth) < 0.75 * ate(chain, truth)
    assert all(weight > 0.5 for weight in result.edge_weights)  # true loops keep their weight
    np.testing.assert_allclose(closed[0], keyframes[0].world_from_cam, atol=1e-6)


def test_a_false_loop_is_down_weighted_and_does_not_bend_the_map():
    truth, keyframes, edges, loops = graph(1)
    clean, _ = optimized(keyframes, edges + loops)
    # Keyframes 8 and 28 are 6 m apart; the false loop claims they are at the same place.
    false_loop = Edge(EdgeKind.LOOP, 8, 28, np.eye(4), INFORMATION.copy(), 100)
    bent, result = optimized(keyframes, [*edges, *loops, false_loop])
    assert result.edge_weights[-1] < 0.05
    assert ate(bent, truth) <= 1.1 * ate(clean, truth)
    # Without the robust loss the same false loop ruins the map: the test is not vacuous.
    naive, _ = optimized(
        keyframes, [*edges, *loops, false_loop], PoseGraphSettings(robust_loss="none")
    )
    assert ate(naive, truth) > 5 * ate(clean, truth)


def test_fixed_keyframes_keep_their_poses():
    truth, keyframes, edges, loops = graph(2)
    for keyframe in keyframes[:5]:
        keyframe.fixed = True
        keyframe.world_from_cam = truth[keyframe.id]
    poses, _ = optimized(keyframes, edges + loops)
    np.testing.assert_allclose(poses[:5], truth[:5], atol=1e-5)


def test_an_edge_to_an_unknown_keyframe_is_an_error():
    _, keyframes, edges, _ = graph()
    with pytest.raises(PoseGraphError, match="unknown keyframe"):
        optimize_pose_graph(keyframes[:3], edges, PoseGraphSettings())


@pytest.mark.parametrize("fixed_end", ["source", "target"])
def test_a_fixed_keyframes_uncertainty_widens_its_edge_as_sampling_it_does(fixed_end):
    """The widened covariance minus the measurement's equals the covariance of the edge's
    error when the fixed keyframe's pose is drawn from its uncertainty (sampled, not the
    adjoint formula)."""
    import gtsam

    from cloudvslam.mapping.pose_graph import _weighted_edges

    settings = PoseGraphSettings(fixed_sigma_m=0.01, fixed_sigma_deg=0.5)
    measured = gtsam.Pose3.Expmap(np.array([0.2, -0.4, 0.5, 0.8, -0.3, 0.2])).matrix()
    edge = Edge(EdgeKind.LOOP, 0, 1, measured, INFORMATION.copy(), 100)
    fixed = {0} if fixed_end == "source" else {1}
    (widened,) = _weighted_edges([edge], fixed, 1.0, settings)
    added = np.linalg.inv(widened.information) - np.linalg.inv(INFORMATION)

    rng = np.random.default_rng(3)
    sigmas = np.array([np.radians(0.5)] * 3 + [0.01] * 3)
    z = gtsam.Pose3(measured)
    errors = []
    for _ in range(20000):
        moved = gtsam.Pose3.Expmap(rng.normal(0.0, sigmas))
        # S Exp(d) makes the edge's estimate Exp(-d) Z; T Exp(d) makes it Z Exp(d).
        estimate = moved.inverse().compose(z) if fixed_end == "source" else z.compose(moved)
        errors.append(gtsam.Pose3.Logmap(z.between(estimate)))
    sampled = np.cov(np.array(errors).T)
    scale = np.sqrt(np.outer(np.diag(sampled), np.diag(sampled)))
    np.testing.assert_allclose(added / scale, sampled / scale, atol=0.05)
    if fixed_end == "source":  # the lever arm couples rotation into translation
        assert added[3:, 3:].trace() > 1.2 * 3 * 0.01**2


def test_loops_to_an_inexact_fixed_map_are_kept_and_pull_the_new_run_to_it():
    """A second run with stiff, slightly biased odometry and true loops to a fixed map whose
    keyframes are a centimetre off: taken as exact, the map rejects most loops; with its
    uncertainty the loops hold and the run ends up nearer the truth."""
    import gtsam

    rng = np.random.default_rng(4)
    truth = circle(40)
    stiff = np.diag([1 / 0.0002**2] * 3 + [1 / 0.0005**2] * 3)
    observation = Observation(0, 0, CAMERA, Features(np.zeros((0, 2)), np.zeros((0, 32))), None)
    old = [
        Keyframe(i, observation, truth[i] @ small_motion(rng), session=0, fixed=True)
        for i in range(20)
    ]
    # The new run passes the same places (keyframes 20..39 at poses 0..19 again, shifted by
    # a rotation bias in its odometry).
    bias = pose_from_rt(rotation_z(0.003), [0.002, 0.0, 0.0])
    edges, poses = [], [truth[0] @ small_motion(rng)]
    for i in range(19):
        measured = invert_pose(truth[i]) @ truth[i + 1] @ bias
        edges.append(Edge(EdgeKind.ODOMETRY, 20 + i, 21 + i, measured, stiff.copy(), 300))
        poses.append(poses[-1] @ measured)
    new = [Keyframe(20 + i, observation, pose) for i, pose in enumerate(poses)]
    # Loops as sure as the odometry (depth-refined), each right to a few millimetres.
    loop_information = np.diag([1 / 0.001**2] * 3 + [1 / 0.002**2] * 3)
    loops = []
    for i in range(0, 20, 2):
        noise = gtsam.Pose3.Expmap(rng.normal(0.0, [0.001] * 3 + [0.002] * 3)).matrix()
        loops.append(Edge(EdgeKind.LOOP, i, 20 + i, noise, loop_information.copy(), 100))
    errors, kept = {}, {}
    for sigma in (0.0, 0.01):
        settings = PoseGraphSettings(fixed_sigma_m=sigma, fixed_sigma_deg=50 * sigma)
        result = optimize_pose_graph(old + new, edges + loops, settings)
        moved = np.array([result.world_from_cam[k.id][:3, 3] for k in new])
        errors[sigma] = float(np.sqrt(np.mean(np.sum((moved - truth[:20, :3, 3]) ** 2, axis=1))))
        kept[sigma] = sum(w > 0.5 for w in result.edge_weights[len(edges) :])
    assert kept[0.01] >= 8 > kept[0.0]
    assert errors[0.01] < 0.7 * errors[0.0]
