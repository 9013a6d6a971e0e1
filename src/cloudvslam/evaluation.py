"""Honest numbers: pose errors against ground truth, success rates, latency, throughput, drops.

The map and the ground truth share a frame (the database was built from ground-truth poses),
so the headline absolute trajectory error (ATE) is computed without any alignment; the
SE(3)-aligned ATE (Umeyama, no scale) is reported beside it as the usual SLAM-style number.
ATE as defined by J. Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems",
IROS 2012.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from cloudvslam.datasets.tum import MAX_ASSOCIATION_NS, associate_nearest
from cloudvslam.geometry import align_rigid, pose_errors, transform_points
from cloudvslam.types import TIMING_STAGES, LocalizationResult, Stage, Status

SUCCESS_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.10, 10.0), (0.50, 20.0))


def threshold_name(metres: float, degrees: float) -> str:
    return f"{round(metres * 100)}cm_{round(degrees)}deg"


@dataclass
class ErrorStats:
    median: float = float("nan")
    mean: float = float("nan")
    rmse: float = float("nan")
    max: float = float("nan")

    @classmethod
    def of(cls, values: np.ndarray) -> ErrorStats:
        if len(values) == 0:
            return cls()
        return cls(
            float(np.median(values)),
            float(np.mean(values)),
            float(np.sqrt(np.mean(np.square(values)))),
            float(np.max(values)),
        )


@dataclass
class Evaluation:
    """Everything ``cloudvslam evaluate`` reports.

    Shares whose name ends in ``_of_queries`` divide by every query frame of the run (lost,
    dropped and failed frames count against them); ``_of_localized`` divides by the frames
    that have an estimate.
    """

    queries: int
    localized: int
    associated: int
    localized_share: float
    translation_m: ErrorStats
    rotation_deg: ErrorStats
    ate_rmse_m: float
    ate_aligned_rmse_m: float
    success_of_queries: dict[str, float]
    success_of_localized: dict[str, float]
    frames_over_1m: int
    statuses: dict[str, int] = field(default_factory=dict)
    stages_of_localized: dict[str, float] = field(default_factory=dict)
    pose_sources: dict[str, int] = field(default_factory=dict)
    latency_ms: dict[str, float] = field(default_factory=dict)
    end_to_end_ms: dict[str, float] = field(default_factory=dict)
    stage_ms: dict[str, float] = field(default_factory=dict)
    landmarks_searched_mean: float = float("nan")
    throughput_hz: float = float("nan")
    dropped: int = 0
    dropped_share: float = 0.0
    partial: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def evaluate(
    estimate_ns: np.ndarray,
    estimate_poses: np.ndarray,
    truth_ns: np.ndarray,
    truth_poses: np.ndarray,
    frame_log: Sequence[LocalizationResult] | None = None,
    wall_s: float | None = None,
    max_difference_ns: int = MAX_ASSOCIATION_NS,
) -> Evaluation:
    """Compare an estimated trajectory with ground truth.

    Args:
        estimate_ns, estimate_poses: (N,) timestamps and (N, 4, 4) ``world_from_cam`` estimates.
        truth_ns, truth_poses: (M,) and (M, 4, 4) ground truth.
        frame_log: The per-frame log of the run (statuses, stages, latencies); without it the
            number of queries is taken to be the number of estimates.
        wall_s: Duration of the run, for throughput.
        max_difference_ns: Association tolerance between estimate and truth timestamps.
    """
    matched = associate_nearest(estimate_ns, truth_ns, max_difference_ns)
    has_truth = matched >= 0
    estimates = estimate_poses[has_truth]
    truths = truth_poses[matched[has_truth]]
    errors = np.array(
        [pose_errors(estimate, truth) for estimate, truth in zip(estimates, truths, strict=True)]
    )
    errors = errors.reshape(-1, 2)
    translation, rotation = errors[:, 0], errors[:, 1]

    aligned_rmse = float("nan")
    if len(estimates) >= 3:
        truth_from_estimate = align_rigid(estimates[:, :3, 3], truths[:, :3, 3])
        residual = transform_points(truth_from_estimate, estimates[:, :3, 3]) - truths[:, :3, 3]
        aligned_rmse = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))

    queries = len(frame_log) if frame_log is not None else len(estimate_ns)
    localized = len(estimate_ns)
    successes = {
        threshold_name(metres, degrees): int(
            np.sum((translation <= metres) & (rotation <= degrees))
        )
        for metres, degrees in SUCCESS_THRESHOLDS
    }
    evaluation = Evaluation(
        queries=queries,
        localized=localized,
        associated=int(has_truth.sum()),
        localized_share=localized / queries if queries else float("nan"),
        translation_m=ErrorStats.of(translation),
        rotation_deg=ErrorStats.of(rotation),
        ate_rmse_m=ErrorStats.of(translation).rmse,
        ate_aligned_rmse_m=aligned_rmse,
        success_of_queries={
            name: count / queries if queries else float("nan") for name, count in successes.items()
        },
        success_of_localized={
            name: count / len(translation) if len(translation) else float("nan")
            for name, count in successes.items()
        },
        frames_over_1m=int(np.sum(translation > 1.0)),
    )
    if frame_log is not None:
        _add_run_statistics(evaluation, frame_log, wall_s)
    return evaluation


def _add_run_statistics(
    evaluation: Evaluation, frame_log: Sequence[LocalizationResult], wall_s: float | None
) -> None:
    statuses = Counter(result.status.value for result in frame_log)
    evaluation.statuses = dict(statuses)
    processed = [result for result in frame_log if result.status is not Status.DROPPED]
    localized = [result for result in frame_log if result.status is Status.OK]
    stage_counts = Counter(result.stage.value for result in localized)
    evaluation.stages_of_localized = {
        stage.value: stage_counts.get(stage.value, 0) / len(localized)
        if localized
        else float("nan")
        for stage in (Stage.NEIGHBOURHOOD, Stage.EXPANDED, Stage.FULL)
    }
    evaluation.pose_sources = dict(Counter(result.pose_source.value for result in localized))
    evaluation.latency_ms = _percentiles(
        [result.timings_ms.get("total", np.nan) for result in processed]
    )
    evaluation.end_to_end_ms = _percentiles(
        [result.timings_ms.get("end_to_end", np.nan) for result in processed]
    )
    evaluation.stage_ms = {
        stage: _percentiles([result.timings_ms.get(stage, np.nan) for result in processed])["p50"]
        for stage in TIMING_STAGES
    }
    searched = [
        result.landmarks_searched for result in processed if result.status is not Status.ERROR
    ]
    evaluation.landmarks_searched_mean = float(np.mean(searched)) if searched else float("nan")
    evaluation.dropped = statuses.get(Status.DROPPED.value, 0)
    evaluation.dropped_share = evaluation.dropped / len(frame_log) if frame_log else 0.0
    evaluation.partial = sum(result.partial for result in frame_log)
    if wall_s:
        evaluation.throughput_hz = len(processed) / wall_s


def _percentiles(values: Sequence[float]) -> dict[str, float]:
    array = np.array([value for value in values if np.isfinite(value)], dtype=np.float64)
    if not len(array):
        return {"p50": float("nan"), "p95": float("nan"), "max": float("nan"), "mean": float("nan")}
    return {
        "p50": float(np.percentile(array, 50)),
        "p95": float(np.percentile(array, 95)),
        "max": float(array.max()),
        "mean": float(array.mean()),
    }
