"""Is the pose covariance honest? Squared Mahalanobis distances of the errors on 7-Scenes.

For every localized query, ``d2 = e^T Sigma^-1 e`` with ``e`` the error against the ground
truth in ROS's PoseWithCovariance convention (``rgbd_pose.world_pose_error``: camera centre
in the world frame, rotation vector on the left) and ``Sigma`` the covariance the localizer
wrote to ``frames.csv`` (both in the dataset's convention, the depth camera's). With an
honest covariance ``d2`` follows chi-square with 6 degrees of freedom: median 5.35, 95 %
below 12.59.

Two covariances are reported per pose source:

- ``information``: the localizer's own (``rgbd_pose.pose_covariance``: the robust sandwich
  of the last solve's normal equations), which knows only the query's noise; the map's
  points count as exact;
- ``+ floor``: plus the library's default floor (``pose.covariance_floor``, the
  ``PoseSettings.rgbd_floor_m`` ... defaults: what the localizer publishes), an error the
  information cannot see: the
  map's own (its keyframes' published poses) and the ground truth's (the slowly varying bias
  of 7-Scenes' KinectFusion poses against the colour images, ``bench.bench_bias``). The two
  sigmas are chosen on the database half, never on what is reported: a map of frames 0:250,
  queries 250:500, with the same ``--pose``; each so that the position block's (and the
  rotation block's) median d2 is chi-square(3)'s median 2.37 (one floor per pose mode: the
  colour-only pose has errors of its own that its information does not see either). The
  bench prints the fitted sigmas beside the defaults, which were set from this fit.

Reported split: database frames 0:500 at 2 Hz, queries 500:1000, every frame, inline
backend (as ``bench.bench_accuracy``).

    python -m bench.bench_covariance --json bench/results/covariance.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from scipy.optimize import brentq
from scipy.stats import chi2

from bench.common import cell, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig, PoseSettings, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.pipeline import localize_dataset
from cloudvslam.pose import covariance_floor
from cloudvslam.results import FRAME_LOG_FILE, read_frame_log
from cloudvslam.rgbd_pose import world_pose_error
from cloudvslam.types import PoseSource

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
CALIBRATION_SPLIT = ("0:250", "250:500")
REPORTED_SPLIT = ("0:500", "500:1000")
MODES = ("rgbd", "pnp")
CHI2_6_MEDIAN = float(chi2.ppf(0.5, 6))  # 5.35
CHI2_6_95 = float(chi2.ppf(0.95, 6))  # 12.59
CHI2_3_MEDIAN = float(chi2.ppf(0.5, 3))  # 2.37
NO_FLOOR = {"rgbd_floor_m": 0.0, "rgbd_floor_deg": 0.0, "pnp_floor_m": 0.0, "pnp_floor_deg": 0.0}


@dataclass(frozen=True)
class Errors:
    """The localized frames of one run, grouped by nothing yet.

    Attributes:
        sources: (N,) pose source names.
        errors: (N, 6) ROS-convention errors against the ground truth.
        covariances: (N, 6, 6) the logged covariances.
    """

    sources: np.ndarray
    errors: np.ndarray
    covariances: np.ndarray


def localize_split(
    dataset: Path, work: Path, split: tuple[str, str], mode: str, databases: dict
) -> Errors:
    """Build (or reuse) the split's map, localize its queries with ``mode``, and read the
    errors and covariances back from the run's frames.csv."""
    map_frames, query_frames = split
    if map_frames not in databases:
        path = work / f"map-{map_frames.replace(':', '-')}.db"
        build_database(open_dataset(dataset), path, selection=FrameSelection.parse(map_frames))
        databases[map_frames] = path
    # The information alone: the library's floors off (the bench adds them, or fits them).
    config = make_settings(
        LocalizationConfig, {"backend": {"name": "inline"}}, {"pose": {"mode": mode, **NO_FLOOR}}
    )
    out = work / f"run-{mode}-{query_frames.replace(':', '-')}"
    localize_dataset(
        dataset, databases[map_frames], out, config, FrameSelection.parse(query_frames)
    )
    truth = open_dataset(dataset)
    sources, errors, covariances = [], [], []
    for result in read_frame_log(out / FRAME_LOG_FILE):
        reference = truth.ground_truth(result.frame_index)
        if result.world_from_cam is None or result.world_covariance is None or reference is None:
            continue
        sources.append(result.pose_source.value)
        errors.append(world_pose_error(result.world_from_cam, reference))
        covariances.append(result.world_covariance)
    return Errors(
        np.array(sources), np.array(errors).reshape(-1, 6), np.array(covariances).reshape(-1, 6, 6)
    )


def squared_distances(errors: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """(N,) ``e^T Sigma^-1 e`` of (N, 6) errors under (N, 6, 6) covariances (or any block)."""
    return np.einsum("ni,ni->n", errors, np.linalg.solve(covariances, errors[..., None])[..., 0])


def calibrate_floor(errors: Errors) -> tuple[float, float]:
    """The floor's two sigmas: each the one that brings its block's median d2 to
    chi-square(3)'s median (0 if the information alone is already wide enough)."""
    sigmas = []
    for block in (slice(0, 3), slice(3, 6)):
        error = errors.errors[:, block]
        covariance = errors.covariances[:, block, block]

        def excess(sigma: float, error=error, covariance=covariance) -> float:
            widened = covariance + sigma**2 * np.eye(3)
            return float(np.median(squared_distances(error, widened))) - CHI2_3_MEDIAN

        sigmas.append(0.0 if excess(0.0) <= 0 else brentq(excess, 0.0, 1.0, xtol=1e-7))
    return sigmas[0], sigmas[1]


def summarize(d2: np.ndarray, errors: np.ndarray, covariances: np.ndarray) -> dict:
    quantiles = np.quantile(d2, [0.25, 0.5, 0.75, 0.95]) if len(d2) else [None] * 4
    return {
        "frames": len(d2),
        "d2_q25": quantiles[0],
        "d2_median": quantiles[1],
        "d2_q75": quantiles[2],
        "d2_q95": quantiles[3],
        "share_below_chi2_50": float(np.mean(d2 < CHI2_6_MEDIAN)) if len(d2) else None,
        "share_below_chi2_95": float(np.mean(d2 < CHI2_6_95)) if len(d2) else None,
        "median_position_error_mm": float(np.median(np.linalg.norm(errors[:, :3], axis=1)) * 1e3),
        "median_rotation_error_deg": float(
            np.degrees(np.median(np.linalg.norm(errors[:, 3:], axis=1)))
        ),
        "median_sigma_position_mm": float(
            np.median(np.sqrt(np.trace(covariances[:, :3, :3], axis1=1, axis2=2) / 3)) * 1e3
        ),
        "median_sigma_rotation_deg": float(
            np.degrees(np.median(np.sqrt(np.trace(covariances[:, 3:, 3:], axis1=1, axis2=2) / 3)))
        ),
    }


def evaluate(errors: Errors, mode: str) -> list[dict]:
    """Rows of the table for one run: per pose source, the information alone and with the
    library's default floor (``pose.covariance_floor``: what the localizer publishes)."""
    rows = []
    for source in sorted(set(errors.sources.tolist())):
        chosen = errors.sources == source
        error, covariance = errors.errors[chosen], errors.covariances[chosen]
        floor = covariance_floor(PoseSettings(), PoseSource(source))
        for variant, used in (("information", covariance), ("+ floor", covariance + floor)):
            summary = summarize(squared_distances(error, used), error, used)
            rows.append({"mode": mode, "source": source, "covariance": variant, **summary})
    return rows


def print_table(console: Console, rows: list[dict], title: str) -> None:
    table = Table(title=title)
    for column in (
        "--pose",
        "source",
        "covariance",
        "frames",
        "d2 q25",
        "d2 median",
        "d2 q75",
        "d2 q95",
        "< 5.35",
        "< 12.59",
        "err mm",
        "sigma mm",
        "err deg",
        "sigma deg",
    ):
        table.add_column(column, justify="left" if column in ("--pose", "covariance") else "right")
    for row in rows:
        table.add_row(
            row["mode"],
            row["source"],
            row["covariance"],
            str(row["frames"]),
            cell(row["d2_q25"], ".2f"),
            cell(row["d2_median"], ".2f"),
            cell(row["d2_q75"], ".2f"),
            cell(row["d2_q95"], ".1f"),
            cell(row["share_below_chi2_50"], ".1%"),
            cell(row["share_below_chi2_95"], ".1%"),
            cell(row["median_position_error_mm"], ".1f"),
            cell(row["median_sigma_position_mm"], ".2f"),
            cell(row["median_rotation_error_deg"], ".2f"),
            cell(row["median_sigma_rotation_deg"], ".3f"),
        )
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="The floors are chosen on map 0:250 / queries 250:500; map 0:500 / queries "
        "500:1000 is reported.",
    )
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET, help="7-Scenes scene")
    parser.add_argument("--json", type=Path, help="write the results as JSON to this file")
    parser.add_argument(
        "--mode", action="append", choices=MODES, help="pose modes to run (default: both)"
    )
    args = parser.parse_args()
    console = Console(width=200)
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-covariance-"))
    databases: dict = {}
    started = time.perf_counter()
    rows, calibration_rows, floors = [], [], {}
    for mode in args.mode or MODES:
        console.print(f"--pose {mode}: the floor from map 0:250, queries 250:500 ...")
        calibration = localize_split(args.dataset, work, CALIBRATION_SPLIT, mode, databases)
        sigma_m, sigma_rad = calibrate_floor(calibration)
        defaults = PoseSettings()
        default_m = getattr(defaults, f"{mode}_floor_m")
        default_deg = getattr(defaults, f"{mode}_floor_deg")
        floors[mode] = {
            "fitted_sigma_m": sigma_m,
            "fitted_sigma_deg": float(np.degrees(sigma_rad)),
            "default_sigma_m": default_m,
            "default_sigma_deg": default_deg,
        }
        console.print(
            f"  floor fitted: {sigma_m * 1e3:.2f} mm, {np.degrees(sigma_rad):.3f} deg "
            f"(the defaults, PoseSettings.{mode}_floor_*: {default_m * 1e3:.2f} mm, "
            f"{default_deg:.3f} deg)"
        )
        calibration_rows += evaluate(calibration, mode)
        console.print(f"--pose {mode}: map 0:500, queries 500:1000 ...")
        reported = localize_split(args.dataset, work, REPORTED_SPLIT, mode, databases)
        rows += evaluate(reported, mode)
    info = provenance("scipy")
    floor_text = "; ".join(
        f"{mode} {floor['default_sigma_m'] * 1e3:.2f} mm {floor['default_sigma_deg']:.3f} deg"
        for mode, floor in floors.items()
    )
    title = (
        f"7-Scenes redkitchen, map {REPORTED_SPLIT[0]}, queries {REPORTED_SPLIT[1]}: "
        f"d2 = e^T S^-1 e (chi2(6): median 5.35, 95 % 12.59); floors {floor_text}; "
        f"{info['machine']['cpu']}, commit "
        f"{(info['git']['commit'] or '?')[:7]}{' (dirty)' if info['git']['dirty'] else ''}"
    )
    print_table(console, rows, title)
    print_table(
        console, calibration_rows, "calibration split (map 0:250, queries 250:500), for reference"
    )
    if args.json is not None:
        write_json(
            args.json,
            {
                **info,
                "dataset": str(args.dataset),
                "calibration_split": CALIBRATION_SPLIT,
                "reported_split": REPORTED_SPLIT,
                "floors": floors,
                "chi2_6_median": CHI2_6_MEDIAN,
                "chi2_6_95": CHI2_6_95,
                "results": rows,
                "calibration": calibration_rows,
                "wall_s": time.perf_counter() - started,
            },
        )
        console.print(f"written to {args.json}")


if __name__ == "__main__":
    main()
