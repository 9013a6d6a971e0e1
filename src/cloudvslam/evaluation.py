"""Honest numbers: pose errors against ground truth, success rates, RPE, latency, drops.

The map and the ground truth share a frame (the database was built from ground-truth poses),
so the headline absolute trajectory error (ATE) is computed without any alignment; the
SE(3)-aligned ATE (Umeyama, no scale) is reported beside it as the usual SLAM-style number,
and ``align=True`` scores every metric after that one rigid alignment. The fit is on positions
(``align_on="positions"``, as TUM's ATE and evo) or on whole poses (``"poses"``,
``geometry.align_poses``), which a nearly straight path needs: positions alone leave the
rotation about it to their noise. ATE and RPE as defined
by J. Sturm et al., "A Benchmark for the Evaluation of RGB-D SLAM Systems", IROS 2012 (RPE:
the error of the estimated relative motion against the ground truth's, over a fixed interval).

Rotation errors are measured between the nearest rotations of the two matrices (ground truth
files such as 7-Scenes' store rotations that are orthonormal only to ~4e-4), with an angle
formula that stays accurate near zero: ``arccos((trace - 1) / 2)`` on such a matrix reads
about 1 degree where the true angle is 0, because arccos is ill-conditioned at 1.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from cloudvslam.datasets.tum import MAX_ASSOCIATION_NS, associate_nearest
from cloudvslam.errors import DatasetError
from cloudvslam.geometry import (
    align_poses,
    align_rigid,
    invert_pose,
    nearest_rotation,
    rotation_errors_deg,
    transform_points,
)
from cloudvslam.types import TIMING_STAGES, LocalizationResult, Stage, Status

SUCCESS_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.05, 5.0), (0.10, 10.0), (0.50, 20.0))
# RPE over this interval (TUM's evaluate_rpe.py default unit: one second).
RPE_DELTA_S = 1.0
# What the rigid alignment is fitted on.
ALIGNMENT_FITS = ("positions", "poses")
# ``alignment_fit`` of an evaluation under a given alignment (``evaluate(alignment=...)``):
# a SLAM map's own fit onto the ground truth (``map_alignment``), not one fitted on the run.
MAP_FIT = "the map's keyframes"
# A pair for the per-second RPE is taken when its interval is off the delta by less than this share.
RPE_DELTA_TOLERANCE = 0.1


def threshold_name(metres: float, degrees: float) -> str:
    return f"{round(metres * 100)}cm_{round(degrees)}deg"


def pose_errors_of(estimates: np.ndarray, truths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (deg) errors of (N, 4, 4) ``world_from_cam`` poses."""
    translation = np.linalg.norm(estimates[:, :3, 3] - truths[:, :3, 3], axis=1)
    return translation, rotation_errors_deg(estimates[:, :3, :3], truths[:, :3, :3])


@dataclass
class ErrorStats:
    """Statistics of non-negative errors; None where there are no values."""

    median: float | None = None
    mean: float | None = None
    rmse: float | None = None
    max: float | None = None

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
class RelativePoseError:
    """RPE over pairs of estimates a fixed interval apart.

    Attributes:
        pairs: How many pairs were scored.
        translation_m: Norm of the translation of ``(truth_i^-1 truth_j)^-1 (est_i^-1 est_j)``.
        rotation_deg: Angle of its rotation.
    """

    pairs: int = 0
    translation_m: ErrorStats = field(default_factory=ErrorStats)
    rotation_deg: ErrorStats = field(default_factory=ErrorStats)


@dataclass
class Evaluation:
    """Everything ``cloudvslam evaluate`` reports.

    Shares whose name ends in ``_of_queries`` divide by every query frame of the run (lost,
    dropped and failed frames count against them); ``_of_localized`` divides by the frames
    that have an estimate. A value that does not exist (a median of no errors, a throughput
    without a wall time) is None, never NaN.

    ``rpe_per_frame`` pairs each estimate with the next one (consecutive localized frames,
    as evo's ``evo_rpe --delta 1 --delta_unit f``); ``rpe_per_second`` pairs each estimate with
    the one closest to one second later (TUM's evaluate_rpe.py). ``aligned`` says whether all
    pose errors were computed after one rigid alignment of the estimate onto the ground truth
    (``truth_from_estimate``, row-major (4, 4), else None), fitted on ``alignment_fit`` (one
    of ``ALIGNMENT_FITS``), which also gives ``ate_aligned_rmse_m``.
    """

    queries: int
    localized: int
    associated: int
    localized_share: float | None
    translation_m: ErrorStats
    rotation_deg: ErrorStats
    ate_rmse_m: float | None
    ate_aligned_rmse_m: float | None
    success_of_queries: dict[str, float | None]
    success_of_localized: dict[str, float | None]
    frames_over_1m: int
    frames_over_50cm: int = 0
    rpe_per_frame: RelativePoseError = field(default_factory=RelativePoseError)
    rpe_per_second: RelativePoseError = field(default_factory=RelativePoseError)
    aligned: bool = False
    truth_from_estimate: list[list[float]] | None = None
    alignment_fit: str = "positions"
    statuses: dict[str, int] = field(default_factory=dict)
    stages_of_localized: dict[str, float | None] = field(default_factory=dict)
    pose_sources: dict[str, int] = field(default_factory=dict)
    latency_ms: dict[str, float | None] = field(default_factory=dict)
    end_to_end_ms: dict[str, float | None] = field(default_factory=dict)
    stage_ms: dict[str, float | None] = field(default_factory=dict)
    landmarks_searched_mean: float | None = None
    descriptor_pairs_mean: float | None = None
    throughput_hz: float | None = None
    dropped: int = 0
    dropped_share: float = 0.0
    partial: int = 0

    def to_dict(self) -> dict:
        """A JSON-safe dict: nested records become dicts, any non-finite number None."""
        return _json_safe(asdict(self))


def evaluate(
    estimate_ns: np.ndarray,
    estimate_poses: np.ndarray,
    truth_ns: np.ndarray,
    truth_poses: np.ndarray,
    frame_log: Sequence[LocalizationResult] | None = None,
    wall_s: float | None = None,
    max_difference_ns: int = MAX_ASSOCIATION_NS,
    align: bool = False,
    rpe_delta_s: float = RPE_DELTA_S,
    align_on: str = "positions",
    alignment: np.ndarray | None = None,
) -> Evaluation:
    """Compare an estimated trajectory with ground truth.

    Args:
        estimate_ns, estimate_poses: (N,) timestamps (ns, increasing) and (N, 4, 4)
            ``world_from_cam`` estimates.
        truth_ns, truth_poses: (M,) and (M, 4, 4) ground truth.
        frame_log: The per-frame log of the run (statuses, stages, latencies); without it the
            number of queries is taken to be the number of estimates.
        wall_s: Duration of the run, for throughput.
        max_difference_ns: Association tolerance between estimate and truth timestamps.
        align: Fit one rigid transform of the estimate onto the ground truth (no scale) and
            score every pose error after it.
        rpe_delta_s: Interval of ``rpe_per_second``, in seconds.
        align_on: What that fit (and the aligned ATE) uses: "positions" (Umeyama) or
            "poses" (positions and orientations, ``geometry.align_poses``).
        alignment: A given ``truth_from_estimate`` (4, 4) instead of a fit on the run (a
            SLAM map's alignment onto the ground truth, ``map_alignment``): every error
            and the aligned ATE are after it, and ``alignment_fit`` is ``MAP_FIT``.

    Raises:
        ValueError: If ``align_on`` is not one of ``ALIGNMENT_FITS``.
        DatasetError: If there is no ground truth, nothing to evaluate, or estimates of which
            none has a ground-truth pose within ``max_difference_ns``.
    """
    if align_on not in ALIGNMENT_FITS:
        raise ValueError(f"align_on {align_on!r} is not one of {', '.join(ALIGNMENT_FITS)}")
    estimate_ns = np.asarray(estimate_ns, dtype=np.int64).reshape(-1)
    truth_ns = np.asarray(truth_ns, dtype=np.int64).reshape(-1)
    estimate_poses = np.asarray(estimate_poses, dtype=np.float64).reshape(-1, 4, 4)
    truth_poses = np.asarray(truth_poses, dtype=np.float64).reshape(-1, 4, 4)
    if len(truth_ns) == 0:
        raise DatasetError("no ground-truth poses to evaluate against")
    if len(estimate_ns) == 0 and frame_log is None:
        raise DatasetError("no estimated poses to evaluate (an empty trajectory and no frame log)")
    matched = associate_nearest(estimate_ns, truth_ns, max_difference_ns)
    has_truth = matched >= 0
    if len(estimate_ns) and not has_truth.any():
        raise DatasetError(
            f"none of the {len(estimate_ns)} estimates "
            f"({estimate_ns[0] / 1e9:.3f} s to {estimate_ns[-1] / 1e9:.3f} s) has a "
            f"ground-truth pose within {max_difference_ns / 1e6:g} ms (ground truth spans "
            f"{truth_ns.min() / 1e9:.3f} s to {truth_ns.max() / 1e9:.3f} s); "
            "wrong ground truth or timestamps in another unit?"
        )
    estimates = estimate_poses[has_truth]
    truths = truth_poses[matched[has_truth]]
    stamps = estimate_ns[has_truth]

    aligned_rmse, truth_from_estimate = None, None
    if alignment is not None:
        align, align_on = True, MAP_FIT
        truth_from_estimate = np.asarray(alignment, dtype=np.float64)
        residual = transform_points(truth_from_estimate, estimates[:, :3, 3]) - truths[:, :3, 3]
        aligned_rmse = (
            float(np.sqrt(np.mean(np.sum(residual**2, axis=1)))) if len(residual) else None
        )
    elif len(estimates) >= 3:
        truth_from_estimate = (
            align_poses(estimates, truths)
            if align_on == "poses"
            else align_rigid(estimates[:, :3, 3], truths[:, :3, 3])
        )
        residual = transform_points(truth_from_estimate, estimates[:, :3, 3]) - truths[:, :3, 3]
        aligned_rmse = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    unaligned_translation, _ = pose_errors_of(estimates, truths)
    if align:
        if truth_from_estimate is None:
            raise DatasetError(
                f"alignment needs at least 3 estimates with ground truth, got {len(estimates)}"
            )
        estimates = truth_from_estimate @ estimates
    translation, rotation = pose_errors_of(estimates, truths)

    queries = len(frame_log) if frame_log is not None else len(estimate_ns)
    localized = len(estimate_ns)
    successes = {
        threshold_name(metres, degrees): int(
            np.sum((translation <= metres) & (rotation <= degrees))
        )
        for metres, degrees in SUCCESS_THRESHOLDS
    }
    translation_stats = ErrorStats.of(translation)
    evaluation = Evaluation(
        queries=queries,
        localized=localized,
        associated=int(has_truth.sum()),
        localized_share=localized / queries if queries else None,
        translation_m=translation_stats,
        rotation_deg=ErrorStats.of(rotation),
        ate_rmse_m=ErrorStats.of(unaligned_translation).rmse,
        ate_aligned_rmse_m=aligned_rmse,
        success_of_queries={
            name: count / queries if queries else None for name, count in successes.items()
        },
        success_of_localized={
            name: count / len(translation) if len(translation) else None
            for name, count in successes.items()
        },
        frames_over_1m=int(np.sum(translation > 1.0)),
        frames_over_50cm=int(np.sum(translation > 0.5)),
        rpe_per_frame=relative_pose_error(estimates, truths, _consecutive_pairs(len(estimates))),
        rpe_per_second=relative_pose_error(
            estimates, truths, _pairs_at_interval(stamps, round(rpe_delta_s * 1e9))
        ),
        aligned=align,
        truth_from_estimate=None if truth_from_estimate is None else truth_from_estimate.tolist(),
        alignment_fit=align_on,
    )
    if frame_log is not None:
        _add_run_statistics(evaluation, frame_log, wall_s)
    return evaluation


def relative_pose_error(
    estimates: np.ndarray, truths: np.ndarray, pairs: np.ndarray
) -> RelativePoseError:
    """RPE of (N, 4, 4) poses over (P, 2) index pairs (i, j): the error of the estimated motion
    from i to j against the ground truth's, ``(truth_i^-1 truth_j)^-1 (est_i^-1 est_j)``."""
    if not len(pairs):
        return RelativePoseError()
    first, second = pairs[:, 0], pairs[:, 1]
    estimated = _relative(estimates[first], estimates[second])
    truth_rotations = nearest_rotation(truths[:, :3, :3])
    true_motion = _relative(
        _with_rotation(truths[first], truth_rotations[first]),
        _with_rotation(truths[second], truth_rotations[second]),
    )
    error = np.array([invert_pose(motion) for motion in true_motion]) @ estimated
    return RelativePoseError(
        pairs=len(pairs),
        translation_m=ErrorStats.of(np.linalg.norm(error[:, :3, 3], axis=1)),
        rotation_deg=ErrorStats.of(
            rotation_errors_deg(
                error[:, :3, :3], np.broadcast_to(np.eye(3), error[:, :3, :3].shape)
            )
        ),
    )


def _relative(a_from_i: np.ndarray, a_from_j: np.ndarray) -> np.ndarray:
    """(N, 4, 4) ``i_from_j`` of two pose stacks."""
    return np.array([invert_pose(first) for first in a_from_i]) @ a_from_j


def _with_rotation(poses: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    out = poses.copy()
    out[:, :3, :3] = rotations
    return out


def _consecutive_pairs(count: int) -> np.ndarray:
    return np.column_stack([np.arange(count - 1), np.arange(1, count)]).reshape(-1, 2)


def _pairs_at_interval(stamps_ns: np.ndarray, delta_ns: int) -> np.ndarray:
    """(P, 2) pairs (i, j): j is the estimate closest to ``stamps[i] + delta``, kept when the
    interval differs from ``delta`` by less than ``RPE_DELTA_TOLERANCE`` of it."""
    if len(stamps_ns) < 2 or delta_ns <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    wanted = stamps_ns + delta_ns
    after = np.clip(np.searchsorted(stamps_ns, wanted), 1, len(stamps_ns) - 1)
    before = after - 1
    closer = np.where(
        np.abs(stamps_ns[after] - wanted) < np.abs(stamps_ns[before] - wanted), after, before
    )
    first = np.arange(len(stamps_ns))
    keep = (closer > first) & (np.abs(stamps_ns[closer] - wanted) < RPE_DELTA_TOLERANCE * delta_ns)
    return np.column_stack([first[keep], closer[keep]])


def _add_run_statistics(
    evaluation: Evaluation, frame_log: Sequence[LocalizationResult], wall_s: float | None
) -> None:
    statuses = Counter(result.status.value for result in frame_log)
    evaluation.statuses = dict(statuses)
    processed = [result for result in frame_log if result.status is not Status.DROPPED]
    localized = [result for result in frame_log if result.status is Status.OK]
    stage_counts = Counter(result.stage.value for result in localized)
    evaluation.stages_of_localized = {
        stage.value: stage_counts.get(stage.value, 0) / len(localized) if localized else None
        for stage in (Stage.NEIGHBOURHOOD, Stage.EXPANDED, Stage.FULL, Stage.LOCAL_MAP)
    }
    evaluation.pose_sources = dict(Counter(result.pose_source.value for result in localized))
    evaluation.latency_ms = percentile_summary(
        [result.timings_ms.get("total", np.nan) for result in processed]
    )
    evaluation.end_to_end_ms = percentile_summary(
        [result.timings_ms.get("end_to_end", np.nan) for result in processed]
    )
    evaluation.stage_ms = {
        stage: percentile_summary([result.timings_ms.get(stage, np.nan) for result in processed])[
            "p50"
        ]
        for stage in TIMING_STAGES
    }
    searched = [
        result.landmarks_searched for result in processed if result.status is not Status.ERROR
    ]
    evaluation.landmarks_searched_mean = float(np.mean(searched)) if searched else None
    pairs = [result.descriptor_pairs for result in processed if result.status is not Status.ERROR]
    evaluation.descriptor_pairs_mean = float(np.mean(pairs)) if pairs else None
    evaluation.dropped = statuses.get(Status.DROPPED.value, 0)
    evaluation.dropped_share = evaluation.dropped / len(frame_log) if frame_log else 0.0
    evaluation.partial = sum(result.partial for result in frame_log)
    if wall_s:
        evaluation.throughput_hz = len(processed) / wall_s


def percentile_summary(values: Iterable[float]) -> dict[str, float | None]:
    """p50, p95, max, mean and count of the finite values (latencies, in any unit); None
    values (count 0) for none. The one summary of timings every report uses."""
    array = np.array([value for value in values if np.isfinite(value)], dtype=np.float64)
    if not len(array):
        return {**dict.fromkeys(("p50", "p95", "max", "mean")), "count": 0}
    return {
        "p50": float(np.percentile(array, 50)),
        "p95": float(np.percentile(array, 95)),
        "max": float(array.max()),
        "mean": float(array.mean()),
        "count": len(array),
    }


def _json_safe(value):
    """Replace non-finite floats by None and numpy scalars by Python ones, recursively."""
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(item) for item in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
