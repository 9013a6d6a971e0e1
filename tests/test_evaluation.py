import numpy as np
import pytest

from cloudvslam.evaluation import evaluate
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.types import LocalizationResult, Stage, Status


def poses_at(positions, rotations=None):
    rotations = rotations or [np.eye(3)] * len(positions)
    return np.array([pose_from_rt(r, p) for r, p in zip(rotations, positions, strict=True)])


def test_errors_and_ate_against_hand_computed_values():
    truth_positions = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]
    # Estimate errors: 0.03, 0.04 (x and y), 0.12, 2.0 m; rotations 0, 0, 7 and 30 degrees about z.
    estimate_positions = [[0.03, 0, 0], [1, 0.04, 0], [2, 0, 0.12], [5, 0, 0]]
    half = np.radians([0, 0, 7, 30]) / 2
    rotations = [rotation_from_quat_xyzw(np.array([0, 0, np.sin(h), np.cos(h)])) for h in half]
    stamps = np.array([0, 1, 2, 3]) * 1_000_000_000
    log = [
        LocalizationResult(i, int(s), Status.OK, Stage.NEIGHBOURHOOD) for i, s in enumerate(stamps)
    ]
    log += [
        LocalizationResult(4, 4_000_000_000, Status.LOST),
        LocalizationResult(5, 5_000_000_000, Status.DROPPED),
    ]
    evaluation = evaluate(
        stamps,
        poses_at(estimate_positions, rotations),
        stamps + 5_000_000,
        poses_at(truth_positions),
        log,
        wall_s=2.0,
    )
    errors = np.array([0.03, 0.04, 0.12, 2.0])
    assert evaluation.translation_m.median == pytest.approx(0.08)
    assert evaluation.translation_m.mean == pytest.approx(errors.mean())
    assert evaluation.ate_rmse_m == pytest.approx(np.sqrt(np.mean(errors**2)))  # sqrt(4.0169/4)
    assert evaluation.rotation_deg.max == pytest.approx(30.0)
    assert evaluation.queries == 6 and evaluation.localized == 4
    # within 5 cm and 5 deg: frames 0 and 1; within 10/10: the same; within 50 cm/20 deg: + frame 2
    assert evaluation.success_of_queries == pytest.approx(
        {"5cm_5deg": 2 / 6, "10cm_10deg": 2 / 6, "50cm_20deg": 3 / 6}
    )
    assert evaluation.success_of_localized["50cm_20deg"] == pytest.approx(3 / 4)
    assert evaluation.frames_over_1m == 1
    assert evaluation.dropped == 1 and evaluation.dropped_share == pytest.approx(1 / 6)
    assert evaluation.throughput_hz == pytest.approx(
        5 / 2.0
    )  # processed frames (not dropped) / wall
    assert evaluation.stages_of_localized["neighbourhood"] == 1.0


def test_aligned_ate_removes_a_rigid_offset_but_the_headline_does_not():
    rng = np.random.default_rng(0)
    truth = rng.uniform(-2, 2, (30, 3))
    offset = pose_from_rt(rotation_from_quat_xyzw(np.array([0, 0, 0.2, 1.0])), [0.5, 0, 0])
    estimate = truth @ offset[:3, :3].T + offset[:3, 3]
    stamps = np.arange(30) * 100_000_000
    evaluation = evaluate(stamps, poses_at(estimate), stamps, poses_at(truth))
    assert evaluation.ate_aligned_rmse_m < 1e-9
    expected = np.sqrt(np.mean(np.sum((estimate - truth) ** 2, axis=1)))
    assert evaluation.ate_rmse_m == pytest.approx(expected)


def test_estimates_without_ground_truth_nearby_are_not_associated():
    stamps = np.array([0, 1_000_000_000])
    truth_stamps = np.array([0, 1_050_000_000])  # second is 50 ms away
    evaluation = evaluate(
        stamps, poses_at([[0, 0, 0], [1, 0, 0]]), truth_stamps, poses_at([[0, 0, 0], [1, 0, 0]])
    )
    assert evaluation.associated == 1
