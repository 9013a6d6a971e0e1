"""Map density: accuracy, latency and map size against the keyframe rate and keyframes by motion.

Two sequences: the 7-Scenes split (map 0:500, queries 500:1000) and a synthetic room (the
first lap maps, the second, offset lap queries). For each keyframe choice: landmarks, map file
size, share within (5 cm, 5 deg) and (10 cm, 10 deg) of all queries, median errors, RPE per
frame, processing latency p50 and the pose and search stages, inline backend, every query,
default localization settings.

    python -m bench.bench_map_density --out bench/results/map_density.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.common import cell, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.config import BuildConfig, LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.pipeline import localize_dataset

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"

KEYFRAME_CHOICES: list[tuple[str, dict]] = [
    ("0.5 Hz", {"rate_hz": 0.5}),
    ("1 Hz", {"rate_hz": 1.0}),
    ("2 Hz (default)", {"rate_hz": 2.0}),
    ("4 Hz", {"rate_hz": 4.0}),
    ("motion: 20 cm or 20 deg", {"min_distance_m": 0.2, "min_angle_deg": 20.0}),
    ("motion: 10 cm or 10 deg", {"min_distance_m": 0.1, "min_angle_deg": 10.0}),
    ("motion: 5 cm or 5 deg", {"min_distance_m": 0.05, "min_angle_deg": 5.0}),
]


def synthetic_room(work: Path) -> tuple[Path, FrameSelection, FrameSelection]:
    """Two laps of the synthetic room at 15 Hz, 320 x 240 (the first maps, the second queries)."""
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings(
        scene="room",
        width=320,
        height=240,
        fx=262.5,
        fy=262.5,
        cx=159.5,
        cy=119.5,
        fps=15.0,
        lap_seconds=24.0,
        laps=2,
    )
    folder = work / "room"
    summary = synthesize(folder, settings, workers=1)
    lap = summary.lap_start_indices[1]
    return folder, FrameSelection(0, lap), FrameSelection(lap, summary.frames)


def run(
    dataset_path: Path, map_frames: FrameSelection, queries: FrameSelection, work: Path, name: str
) -> list[dict]:
    rows = []
    for label, keyframes in KEYFRAME_CHOICES:
        database = work / f"{name}-{len(rows)}.db"
        build = make_settings(BuildConfig, {"keyframes": keyframes})
        started = time.perf_counter()
        built = build_database(open_dataset(dataset_path), database, build, map_frames)
        build_s = time.perf_counter() - started
        config = make_settings(LocalizationConfig, {"backend": {"name": "inline"}})
        result = localize_dataset(
            dataset_path, database, work / f"{name}-run-{len(rows)}", config, queries
        )
        evaluation = result.evaluation
        rows.append(
            {
                "sequence": name,
                "keyframes": label,
                "settings": keyframes,
                "landmarks": built.landmarks,
                "map_bytes": database.stat().st_size,
                "build_s": build_s,
                "within_5cm_5deg": evaluation.success_of_queries["5cm_5deg"],
                "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
                "median_translation_m": evaluation.translation_m.median,
                "median_rotation_deg": evaluation.rotation_deg.median,
                "frames_over_50cm": evaluation.frames_over_50cm,
                "rpe_per_frame_median_m": evaluation.rpe_per_frame.translation_m.median,
                "localized_share": evaluation.localized_share,
                "latency_p50_ms": evaluation.latency_ms.get("p50"),
                "search_p50_ms": evaluation.stage_ms.get("search"),
                "pose_p50_ms": evaluation.stage_ms.get("pose"),
                "landmarks_searched_mean": evaluation.landmarks_searched_mean,
            }
        )
        print(rows[-1])
    return rows


def print_table(console: Console, rows: list[dict], title: str) -> None:
    table = Table(title=title)
    for column in (
        "keyframes",
        "landmarks",
        "map MB",
        "5cm 5deg",
        "10cm 10deg",
        "median cm",
        "median deg",
        "RPE mm",
        "latency ms",
        "search ms",
        "pose ms",
    ):
        table.add_column(column, justify="left" if column == "keyframes" else "right")
    for row in rows:
        table.add_row(
            row["keyframes"],
            str(row["landmarks"]),
            f"{row['map_bytes'] / 1e6:.1f}",
            cell(row["within_5cm_5deg"], ".1%"),
            cell(row["within_10cm_10deg"], ".1%"),
            cell(row["median_translation_m"] and row["median_translation_m"] * 100, ".2f"),
            cell(row["median_rotation_deg"], ".2f"),
            cell(row["rpe_per_frame_median_m"] and row["rpe_per_frame_median_m"] * 1000, ".1f"),
            cell(row["latency_p50_ms"], ".1f"),
            cell(row["search_p50_ms"], ".1f"),
            cell(row["pose_p50_ms"], ".1f"),
        )
    console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/map_density.json"))
    parser.add_argument("--skip-7scenes", action="store_true")
    parser.add_argument("--skip-synthetic", action="store_true")
    args = parser.parse_args()
    console = Console(width=200)
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-density-"))
    report: dict = {**provenance(), "choices": KEYFRAME_CHOICES}
    if not args.skip_7scenes:
        rows = run(args.dataset, FrameSelection(0, 500), FrameSelection(500, 1000), work, "7scenes")
        report["seven_scenes"] = rows
        print_table(console, rows, "7-Scenes redkitchen, map 0:500, queries 500:1000")
    if not args.skip_synthetic:
        folder, map_frames, queries = synthetic_room(work)
        rows = run(folder, map_frames, queries, work, "room")
        report["synthetic_room"] = rows
        print_table(console, rows, "synthetic room (320 x 240, 15 Hz), lap 1 maps, lap 2 queries")
    write_json(args.out, report)
    console.print(f"written to {args.out}")


if __name__ == "__main__":
    main()
