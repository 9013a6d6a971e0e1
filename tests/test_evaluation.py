import json
import math

import numpy as np
import pytest

from cloudvslam.errors import DatasetError
from cloudvslam.evaluation import (
    evaluate,
    nearest_rotation,
    relative_pose_error,
    rotation_errors_deg,
)
from cloudvslam.geometry import pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.types import LocalizationResult, Stage, Status


def poses_at(positions, rotations=None):
    rotations = rotations or [np.eye(3)] * len(positions)
    return np.array([pose_from_rt(r, p) for r, p in zip(rotations, positions, strict=True)])


def about_z(degrees):
    half = np.radians(degrees) / 2
    return rotation_from_quat_xyzw(np.array([0, 0, np.sin(half), np.cos(half)]))


def about_axis(axis, degrees):
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    half = np.radians(degrees) / 2
    return rotation_from_quat_xyzw(np.array([*(axis * np.sin(half)), np.cos(half)]))


def test_errors_and_ate_against_hand_computed_values():
    truth_positions = [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]]
    # Estimate errors: 0.03, 0.04 (x and y), 0.12, 2.0 m; rotations 0, 0, 7 and 30 degrees about z.
    estimate_positions = [[0.03, 0, 0], [1, 0.04, 0], [2, 0, 0.12], [5, 0, 0]]
    rotations = [about_z(angle) for angle in (0, 0, 7, 30)]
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
    assert evaluation.frames_over_1m == 1 and evaluation.frames_over_50cm == 1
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
    assert not evaluation.aligned


def test_align_scores_every_error_after_one_rigid_transform():
    rng = np.random.default_rng(1)
    truth_positions = rng.uniform(-2, 2, (20, 3))
    truth_rotations = [about_axis(rng.normal(size=3), rng.uniform(0, 90)) for _ in range(20)]
    truth = poses_at(truth_positions, truth_rotations)
    offset = pose_from_rt(about_axis([1, 2, 3], 12.0), [0.3, -0.2, 0.1])
    estimate = offset @ truth  # the same trajectory in a frame rotated by 12 degrees
    stamps = np.arange(20) * 100_000_000
    plain = evaluate(stamps, estimate, stamps, truth)
    aligned = evaluate(stamps, estimate, stamps, truth, align=True)
    assert plain.rotation_deg.median == pytest.approx(12.0, abs=1e-6)
    assert aligned.aligned
    assert aligned.translation_m.max < 1e-9 and aligned.rotation_deg.max < 1e-6
    assert aligned.success_of_queries["5cm_5deg"] == 1.0
    # The fitted transform undoes the offset.
    recovered = np.array(aligned.truth_from_estimate) @ offset
    assert np.allclose(recovered, np.eye(4), atol=1e-9)


def test_the_ate_without_alignment_is_unaligned_when_the_errors_are_aligned():
    rng = np.random.default_rng(3)
    truth = poses_at(list(rng.uniform(-2, 2, (25, 3))))
    offset = pose_from_rt(about_axis([0, 0, 1], 30.0), [1.0, -0.5, 0.2])
    estimate = offset @ truth
    stamps = np.arange(25) * 100_000_000
    aligned = evaluate(stamps, estimate, stamps, truth, align=True)
    gaps = estimate[:, :3, 3] - truth[:, :3, 3]
    assert aligned.ate_rmse_m == pytest.approx(np.sqrt(np.mean(np.sum(gaps**2, axis=1))))
    assert aligned.ate_rmse_m > 0.5
    assert aligned.ate_aligned_rmse_m < 1e-9 and aligned.translation_m.rmse < 1e-9


def test_estimates_without_ground_truth_nearby_are_not_associated():
    stamps = np.array([0, 1_000_000_000])
    truth_stamps = np.array([0, 1_050_000_000])  # second is 50 ms away
    evaluation = evaluate(
        stamps, poses_at([[0, 0, 0], [1, 0, 0]]), truth_stamps, poses_at([[0, 0, 0], [1, 0, 0]])
    )
    assert evaluation.associated == 1


def non_orthonormal(rotation, scale=0.9999, skew=1e-4):
    """A rotation stored the way 7-Scenes stores them: singular values ~0.9999, slight skew."""
    distortion = np.diag([scale, scale + skew, scale - skew])
    distortion[0, 1] = skew
    return rotation @ distortion


def test_rotation_error_of_a_non_orthonormal_matrix_matches_an_independent_computation():
    from scipy.spatial.transform import Rotation

    truth = non_orthonormal(about_axis([0.3, -1.0, 0.2], 40.0))
    assert np.abs(truth.T @ truth - np.eye(3)).max() > 1e-4  # like the 7-Scenes pose files
    for angle in (0.0, 0.5, 2.0, 30.0, 179.0):
        estimate = truth @ about_axis([1.0, 0.5, -0.7], angle)
        # Independent: scipy's nearest rotation (Markley's quaternion method), then the
        # angle of the relative rotation from its quaternion.
        reference = (Rotation.from_matrix(estimate).inv() * Rotation.from_matrix(truth)).magnitude()
        ours = rotation_errors_deg(estimate[None], truth[None])[0]
        assert ours == pytest.approx(np.degrees(reference), abs=1e-6)
        assert ours == pytest.approx(angle, abs=0.02)
    # The cause of the old bug: arccos of the trace reads ~0.7 degrees for a zero error.
    relative = truth.T @ nearest_rotation(truth)
    old = np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
    assert old > 0.5
    assert rotation_errors_deg(truth[None], nearest_rotation(truth)[None])[0] < 1e-6


def test_nearest_rotation_is_orthonormal_and_proper():
    rng = np.random.default_rng(2)
    matrices = np.array([non_orthonormal(about_axis(rng.normal(size=3), 70)) for _ in range(5)])
    rotations = nearest_rotation(matrices)
    for rotation in rotations:
        assert np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-12)
        assert np.linalg.det(rotation) == pytest.approx(1.0)


def test_rpe_per_frame_and_per_second_against_hand_computed_values():
    # Truth moves 0.1 m per frame along x at 10 Hz; the estimate moves 0.11 m per frame and
    # turns 1 degree per frame about z, so every consecutive pair is off by 1 cm and 1 degree.
    count = 21
    stamps = np.arange(count) * 100_000_000
    truth = poses_at([[0.1 * i, 0, 0] for i in range(count)])
    estimate = poses_at(
        [[0.11 * i, 0, 0] for i in range(count)], [about_z(float(i)) for i in range(count)]
    )
    evaluation = evaluate(stamps, estimate, stamps, truth)
    per_frame = evaluation.rpe_per_frame
    assert per_frame.pairs == count - 1
    assert per_frame.rotation_deg.median == pytest.approx(1.0)
    # Relative estimated motion in frame i: R(-i) @ (0.11, 0, 0); the truth's is (0.1, 0, 0),
    # so the error translation is R(-i) @ (0.11, 0, 0) - (0.1, 0, 0).
    expected = [
        np.linalg.norm(about_z(-i) @ [0.11, 0, 0] - np.array([0.1, 0, 0])) for i in range(20)
    ]
    assert per_frame.translation_m.median == pytest.approx(np.median(expected))
    per_second = evaluation.rpe_per_second
    assert per_second.pairs == count - 10  # pairs (i, i + 10)
    assert per_second.rotation_deg.max == pytest.approx(10.0)
    expected_second = [
        np.linalg.norm(about_z(-i) @ [1.1, 0, 0] - np.array([1.0, 0, 0])) for i in range(11)
    ]
    assert per_second.translation_m.mean == pytest.approx(np.mean(expected_second))


def test_rpe_skips_pairs_without_an_estimate_one_second_later():
    stamps = np.array([0, 100, 1000, 1050, 3000]) * 1_000_000
    poses = poses_at([[i, 0, 0] for i in range(5)])
    evaluation = evaluate(stamps, poses, stamps, poses)
    assert evaluation.rpe_per_second.pairs == 2  # 0 -> 1000 ms and 100 -> 1050 ms
    assert evaluation.rpe_per_second.translation_m.max == pytest.approx(0.0)
    assert relative_pose_error(poses, poses, np.zeros((0, 2), dtype=int)).pairs == 0


def test_no_estimate_matching_any_ground_truth_is_a_clear_error():
    stamps = np.array([10, 11]) * 1_000_000_000
    truth_stamps = np.array([500, 501]) * 1_000_000_000
    poses = poses_at([[0, 0, 0], [1, 0, 0]])
    with pytest.raises(DatasetError, match="none of the 2 estimates"):
        evaluate(stamps, poses, truth_stamps, poses)
    with pytest.raises(DatasetError, match="no ground-truth poses"):
        evaluate(stamps, poses, np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)))
    with pytest.raises(DatasetError, match="no estimated poses"):
        evaluate(np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4)), truth_stamps, poses)


def test_a_run_that_localized_nothing_reports_none_not_nan_and_is_json_safe():
    log = [LocalizationResult(i, i * 1_000_000_000, Status.LOST) for i in range(3)]
    truth_stamps = np.array([0, 1, 2]) * 1_000_000_000
    evaluation = evaluate(
        np.zeros(0, dtype=np.int64),
        np.zeros((0, 4, 4)),
        truth_stamps,
        poses_at([[0, 0, 0]] * 3),
        log,
        wall_s=None,
    )
    assert evaluation.localized == 0 and evaluation.queries == 3
    assert evaluation.translation_m.median is None and evaluation.ate_rmse_m is None
    assert evaluation.success_of_queries["10cm_10deg"] == 0.0
    assert evaluation.throughput_hz is None
    data = evaluation.to_dict()
    text = json.dumps(data, allow_nan=False)  # raises on NaN or infinity
    assert "NaN" not in text

    def floats(value):
        if isinstance(value, dict):
            for item in value.values():
                yield from floats(item)
        elif isinstance(value, list):
            for item in value:
                yield from floats(item)
        elif isinstance(value, float):
            yield value

    assert all(math.isfinite(value) for value in floats(data))


def write_tum(path, stamps, poses):
    from cloudvslam.datasets.tum import write_trajectory

    write_trajectory(path, [int(stamp) for stamp in stamps], list(poses))


def test_matches_evo_on_a_small_trajectory(tmp_path):
    """Cross-check against evo (M. Grupp, github.com/MichaelGrupp/evo) when it is installed."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    rng = np.random.default_rng(3)
    count = 60
    stamps = np.arange(count) * 33_333_333
    truth_rotations, rotation = [], np.eye(3)
    for _ in range(count):
        rotation = rotation @ about_axis(rng.normal(size=3), 2.0)
        truth_rotations.append(non_orthonormal(rotation))  # evo gets them via quaternions
    truth = poses_at(np.cumsum(rng.normal(0, 0.01, (count, 3)), axis=0), truth_rotations)
    noise = [
        pose_from_rt(about_axis(rng.normal(size=3), rng.uniform(0, 3)), rng.normal(0, 0.02, 3))
        for _ in range(count)
    ]
    estimate = np.array([pose @ delta for pose, delta in zip(truth, noise, strict=True)])
    estimate[:, :3, :3] = nearest_rotation(estimate[:, :3, :3])
    write_tum(tmp_path / "truth.txt", stamps, truth)
    write_tum(tmp_path / "estimate.txt", stamps, estimate)
    reference = file_interface.read_tum_trajectory_file(str(tmp_path / "truth.txt"))
    estimated = file_interface.read_tum_trajectory_file(str(tmp_path / "estimate.txt"))
    reference, estimated = sync.associate_trajectories(reference, estimated)

    evaluation = evaluate(stamps, estimate, stamps, truth)

    def evo_stats(metric, relation, **kwargs):
        metric = metric(relation, **kwargs)
        metric.process_data((reference, estimated))
        return metric.get_all_statistics()

    translation = evo_stats(metrics.APE, metrics.PoseRelation.translation_part)
    angle = evo_stats(metrics.APE, metrics.PoseRelation.rotation_angle_deg)
    assert evaluation.translation_m.median == pytest.approx(translation["median"], abs=1e-6)
    assert evaluation.ate_rmse_m == pytest.approx(translation["rmse"], abs=1e-6)
    # evo reads the rotations back from TUM quaternions (Shepperd's method on the stored,
    # slightly non-orthonormal matrices, 7 decimals), we project the matrices onto SO(3):
    # the two agree to a thousandth of a degree, the old arccos-of-trace was off by ~0.7 deg.
    assert evaluation.rotation_deg.median == pytest.approx(angle["median"], abs=1e-3)
    assert evaluation.rotation_deg.max == pytest.approx(angle["max"], abs=1e-3)
    rpe_translation = evo_stats(
        metrics.RPE,
        metrics.PoseRelation.translation_part,
        delta=1,
        delta_unit=metrics.Unit.frames,
        all_pairs=False,
    )
    rpe_angle = evo_stats(
        metrics.RPE,
        metrics.PoseRelation.rotation_angle_deg,
        delta=1,
        delta_unit=metrics.Unit.frames,
        all_pairs=False,
    )
    per_frame = evaluation.rpe_per_frame
    assert per_frame.translation_m.median == pytest.approx(rpe_translation["median"], abs=1e-6)
    assert per_frame.rotation_deg.median == pytest.approx(rpe_angle["median"], abs=1e-3)


def nearly_straight_path(seed: int = 3):
    """A path along x with 3 mm of lateral noise on the estimate and exact orientations, and
    the same path seen in a frame turned by 20 degrees about x (the path's own axis)."""
    rng = np.random.default_rng(seed)
    count = 40
    positions = np.column_stack([np.linspace(0, 2, count), np.zeros(count), np.zeros(count)])
    rotations = [about_axis(rng.normal(size=3), rng.uniform(0, 30)) for _ in range(count)]
    truth = poses_at(list(positions), rotations)
    offset = pose_from_rt(about_axis([1, 0, 0], 20.0), [0.1, 0.2, 0.3])
    estimate = offset @ truth
    estimate[:, :3, 3] += rng.normal(0, 0.003, (count, 3))
    return np.arange(count) * 100_000_000, estimate, truth, offset


def test_a_fit_on_whole_poses_pins_the_rotation_about_a_straight_path():
    stamps, estimate, truth, offset = nearly_straight_path()
    on_positions = evaluate(stamps, estimate, stamps, truth, align=True)
    on_poses = evaluate(stamps, estimate, stamps, truth, align=True, align_on="poses")
    assert (on_positions.alignment_fit, on_poses.alignment_fit) == ("positions", "poses")

    def turned_from_truth(evaluation) -> float:
        residual = np.array(evaluation.truth_from_estimate) @ offset
        return float(rotation_errors_deg(residual[None, :3, :3], np.eye(3)[None])[0])

    # Positions on a line say nothing about the turn about it; the orientations do.
    assert turned_from_truth(on_poses) < 0.5
    assert turned_from_truth(on_positions) > 5.0
    assert on_poses.rotation_deg.max < 0.5 < on_positions.rotation_deg.median
    # Either fit leaves the positions within their noise (the turn about x does not move
    # points on the x axis).
    assert on_poses.ate_aligned_rmse_m < 0.01 and on_positions.ate_aligned_rmse_m < 0.01
    with pytest.raises(ValueError, match="align_on 'scale'"):
        evaluate(stamps, estimate, stamps, truth, align_on="scale")


def test_the_evaluate_command_fits_on_whole_poses_on_request(tmp_path):
    from typer.testing import CliRunner

    from cloudvslam.cli import app
    from cloudvslam.datasets.tum import write_trajectory

    stamps, estimate, truth, _ = nearly_straight_path()
    write_trajectory(tmp_path / "truth.txt", stamps, truth)
    write_trajectory(tmp_path / "estimate.txt", stamps, estimate)
    shares = {}
    for fit in ("positions", "poses"):
        out = tmp_path / f"{fit}.json"
        result = CliRunner().invoke(
            app,
            [
                "evaluate",
                str(tmp_path / "estimate.txt"),
                "--gt",
                str(tmp_path / "truth.txt"),
                "--align",
                "--align-on",
                fit,
                "--json",
                str(out),
            ],
        )
        assert result.exit_code == 0, result.output
        assert f"SE(3)-aligned on {fit}" in result.output
        metrics = json.loads(out.read_text())
        assert metrics["alignment_fit"] == fit
        shares[fit] = metrics["success_of_queries"]["5cm_5deg"]
    assert shares["poses"] == 1.0 > shares["positions"]
    wrong = CliRunner().invoke(
        app,
        [
            "evaluate",
            str(tmp_path / "estimate.txt"),
            "--gt",
            str(tmp_path / "truth.txt"),
            "--align-on",
            "scale",
        ],
    )
    assert wrong.exit_code != 0 and "scale" in wrong.output


def test_the_evaluate_command_aligns_on_request_and_prints_the_rpe(tmp_path):
    from typer.testing import CliRunner

    from cloudvslam.cli import app
    from cloudvslam.datasets.tum import write_trajectory

    rng = np.random.default_rng(2)
    truth = poses_at(
        list(rng.uniform(-2, 2, (30, 3))),
        [about_axis(rng.normal(size=3), rng.uniform(0, 90)) for _ in range(30)],
    )
    offset = pose_from_rt(about_axis([0, 1, 0], 20.0), [1.0, 0.0, 0.0])
    stamps = np.arange(30) * 100_000_000
    write_trajectory(tmp_path / "truth.txt", stamps, truth)
    write_trajectory(tmp_path / "estimate.txt", stamps, offset @ truth)
    gaps = (offset @ truth)[:, :3, 3] - truth[:, :3, 3]
    unaligned = np.sqrt(np.mean(np.sum(gaps**2, axis=1)))
    runner = CliRunner()
    for flag, within in (("--no-align", "0.0%"), ("--align", "100.0%")):
        out = tmp_path / f"{flag}.json"
        result = runner.invoke(
            app,
            [
                "evaluate",
                str(tmp_path / "estimate.txt"),
                "--gt",
                str(tmp_path / "truth.txt"),
                flag,
                "--json",
                str(out),
            ],
            env={"COLUMNS": "200"},  # every row's label on one line
        )
        assert result.exit_code == 0, result.output
        assert "RPE per frame" in result.output
        assert ("after the alignment on positions" in result.output) == (flag == "--align")
        metrics = json.loads(out.read_text())
        # The row "no alignment" is the same number with and without --align.
        assert metrics["ate_rmse_m"] == pytest.approx(unaligned)
        assert f"{metrics['success_of_queries']['5cm_5deg']:.1%}" == within
        # A rigid change of frame leaves the relative motion, hence the RPE, unchanged.
        assert metrics["rpe_per_frame"]["translation_m"]["max"] < 1e-5
        assert metrics["rpe_per_frame"]["pairs"] == 29
