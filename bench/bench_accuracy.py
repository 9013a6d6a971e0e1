"""Accuracy sweeps on the 7-Scenes split (issue 9): verification threshold, pose method,
camera model, map density.

Database: frames 0:500 (keyframes at 2 Hz unless the variant says otherwise); queries:
frames 500:1000, every frame, inline backend, no real-time playback (accuracy, not latency,
is measured here; latency p50 is recorded beside it). Each variant is a set of overrides:

- ``build``: BuildConfig settings (keyframe rate, ...), one database per distinct value;
- ``localize``: LocalizationConfig settings (verification threshold, pose method, ...);
- ``dataset``: keyword arguments of ``open_dataset`` (camera rig, depth registration).

A variant whose settings or dataset options this version of cloudvslam does not know (a
``ConfigError`` or ``TypeError`` when they are applied) is recorded as skipped with the
reason, so the same sweep runs unchanged once the camera rig and the RGB-D pose exist.

    python -m bench.bench_accuracy --out bench/results/accuracy.json
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.common import provenance, write_json
from cloudvslam.config import BuildConfig, LocalizationConfig, make_settings
from cloudvslam.database import build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.pipeline import localize_dataset

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
MAP_FRAMES = "0:500"
QUERY_FRAMES = "500:1000"


@dataclass(frozen=True)
class Variant:
    """One configuration of the sweep.

    Attributes:
        name: Row label.
        sweep: Which sweep it belongs to (a table per sweep).
        build: BuildConfig overrides.
        localize: LocalizationConfig overrides.
        dataset: ``open_dataset`` keyword arguments beyond the path.
    """

    name: str
    sweep: str
    build: dict = field(default_factory=dict)
    localize: dict = field(default_factory=dict)
    dataset: dict = field(default_factory=dict)


def variants() -> list[Variant]:
    """The sweeps. Names of settings not yet in LocalizationConfig / BuildConfig / the 7-Scenes
    reader are the ones phase B of issue 9 adds (see its design notes): ``pose.method``
    (``pnp``, ``rgbd_joint``, ``rgbd_rigid``) with ``pose.depth_weight``, the reader's
    ``register_depth`` and ``color_intrinsics``, and keyframes by motion."""
    registered = {"register_depth": True}
    joint = {"pose": {"method": "rgbd_joint", "depth_weight": 3.0}}
    out = [
        # Camera model (PnP pose, today's verification).
        Variant("585 px, depth read at the colour pixel (published reader)", "camera"),
        Variant(
            "525 px colour, unregistered depth",
            "camera",
            dataset={"intrinsics": _intrinsics(525.0, 525.0, 320.0, 240.0)},
        ),
        Variant("525 px colour, registered depth", "camera", dataset=registered),
        Variant(
            "calibrated colour (532.4 px, k1 -0.133, k2 0.088), registered",
            "camera",
            dataset={
                **registered,
                "color_intrinsics": {
                    "fx": 532.4,
                    "fy": 532.8,
                    "cx": 319.8,
                    "cy": 240.0,
                    "k1": -0.133,
                    "k2": 0.088,
                },
            },
        ),
    ]
    # Verification threshold on the corrected geometry.
    for pixels in (4.0, 6.0, 8.0, 10.0):
        out.append(
            Variant(
                f"RANSAC threshold {pixels:g} px",
                "verification",
                localize={"verify": {"reprojection_px": pixels}, **joint},
                dataset=registered,
            )
        )
    # Pose methods with the query's registered depth.
    out += [
        Variant("pnp (LM + guided matching)", "pose", dataset=registered),
        Variant("landmark (the paper)", "pose", localize={"pose": {"mode": "landmark"}}),
        Variant(
            "rgbd_rigid (3-point RANSAC + rigid fit)",
            "pose",
            localize={"pose": {"method": "rgbd_rigid"}},
            dataset=registered,
        ),
    ]
    for weight in (1.0, 3.0, 10.0):
        out.append(
            Variant(
                f"rgbd_joint, depth weight {weight:g}",
                "pose",
                localize={"pose": {"method": "rgbd_joint", "depth_weight": weight}},
                dataset=registered,
            )
        )
    # Map density.
    for rate in (0.5, 1.0, 2.0, 4.0):
        out.append(
            Variant(
                f"keyframes at {rate:g} Hz",
                "density",
                build={"keyframes": {"rate_hz": rate}},
                localize=joint,
                dataset=registered,
            )
        )
    out.append(
        Variant(
            "keyframes by motion (10 cm or 10 deg)",
            "density",
            build={"keyframes": {"min_translation_m": 0.10, "min_rotation_deg": 10.0}},
            localize=joint,
            dataset=registered,
        )
    )
    return out


def _intrinsics(fx: float, fy: float, cx: float, cy: float):
    from cloudvslam.datasets import Intrinsics

    return Intrinsics(fx, fy, cx, cy)


def _key(settings: dict) -> str:
    return json.dumps(settings, sort_keys=True, default=str)


def run_variant(variant: Variant, dataset_path: Path, work: Path, databases: dict) -> dict:
    """Build (or reuse) the variant's database, localize the queries, return the metrics."""
    try:
        build_config = make_settings(BuildConfig, variant.build)
        localize_config = make_settings(
            LocalizationConfig, {"backend": {"name": "inline"}}, variant.localize
        )
        dataset = open_dataset(dataset_path, **variant.dataset)
    except (ConfigError, TypeError) as error:
        return {"name": variant.name, "sweep": variant.sweep, "skipped": str(error)}
    build_key = _key({"build": variant.build, "dataset": variant.dataset})
    if build_key not in databases:
        path = work / f"map-{len(databases)}.db"
        built = build_database(
            dataset, path, build_config, FrameSelection.parse(MAP_FRAMES), overwrite=True
        )
        databases[build_key] = (path, built.landmarks)
    database, landmarks = databases[build_key]
    started = time.perf_counter()
    options = dict(variant.dataset)
    intrinsics = options.pop("intrinsics", None)
    try:
        run = localize_dataset(
            dataset_path,
            database,
            work / f"run-{len(databases)}-{abs(hash(variant.name))}",
            localize_config,
            FrameSelection.parse(QUERY_FRAMES),
            intrinsics,
            **options,
        )
    except TypeError as error:
        return {"name": variant.name, "sweep": variant.sweep, "skipped": str(error)}
    evaluation = run.evaluation
    return {
        "name": variant.name,
        "sweep": variant.sweep,
        "settings": {"build": variant.build, "localize": variant.localize},
        "dataset_options": {key: str(value) for key, value in variant.dataset.items()},
        "landmarks": landmarks,
        "map_bytes": database.stat().st_size,
        "within_5cm_5deg": evaluation.success_of_queries["5cm_5deg"],
        "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
        "median_translation_m": evaluation.translation_m.median,
        "median_rotation_deg": evaluation.rotation_deg.median,
        "max_translation_m": evaluation.translation_m.max,
        "frames_over_50cm": evaluation.frames_over_50cm,
        "rpe_per_frame_median_m": evaluation.rpe_per_frame.translation_m.median,
        "rpe_per_frame_median_deg": evaluation.rpe_per_frame.rotation_deg.median,
        "rpe_per_second_median_m": evaluation.rpe_per_second.translation_m.median,
        "localized_share": evaluation.localized_share,
        "latency_p50_ms": evaluation.latency_ms.get("p50"),
        "pose_p50_ms": evaluation.stage_ms.get("pose"),
        "wall_s": time.perf_counter() - started,
        "evaluation": evaluation.to_dict(),
    }


def _cell(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def print_tables(console: Console, results: list[dict]) -> None:
    for sweep in dict.fromkeys(result["sweep"] for result in results):
        table = Table(
            title=f"7-Scenes redkitchen, map {MAP_FRAMES}, queries {QUERY_FRAMES}: {sweep}"
        )
        for column in (
            "variant",
            "5cm 5deg",
            "10cm 10deg",
            "median cm",
            "median deg",
            "max m",
            "> 0.5 m",
            "RPE/frame mm",
            "latency ms",
            "landmarks",
            "map MB",
        ):
            table.add_column(column, justify="left" if column == "variant" else "right")
        for result in (item for item in results if item["sweep"] == sweep):
            if "skipped" in result:
                table.add_row(result["name"], f"skipped: {result['skipped'][:60]}")
                continue
            median_m, rpe_m = result["median_translation_m"], result["rpe_per_frame_median_m"]
            table.add_row(
                result["name"],
                _cell(result["within_5cm_5deg"], ".1%"),
                _cell(result["within_10cm_10deg"], ".1%"),
                _cell(None if median_m is None else median_m * 100, ".2f"),
                _cell(result["median_rotation_deg"], ".2f"),
                _cell(result["max_translation_m"], ".2f"),
                str(result["frames_over_50cm"]),
                _cell(None if rpe_m is None else rpe_m * 1000, ".1f"),
                _cell(result["latency_p50_ms"], ".1f"),
                str(result["landmarks"]),
                f"{result['map_bytes'] / 1e6:.1f}",
            )
        console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/accuracy.json"))
    parser.add_argument(
        "--sweep", action="append", help="run only these sweeps (camera, verification, ...)"
    )
    args = parser.parse_args()
    console = Console(width=200)
    chosen = [v for v in variants() if not args.sweep or v.sweep in args.sweep]
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-accuracy-"))
    databases: dict = {}
    results = []
    for variant in chosen:
        console.print(f"running {variant.sweep}: {variant.name} ...")
        results.append(run_variant(variant, args.dataset, work, databases))
    print_tables(console, results)
    write_json(
        args.out,
        {
            **provenance(),
            "dataset": str(args.dataset),
            "map_frames": MAP_FRAMES,
            "query_frames": QUERY_FRAMES,
            "results": results,
        },
    )
    console.print(f"written to {args.out}")


if __name__ == "__main__":
    main()
