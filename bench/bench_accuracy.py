"""Accuracy sweeps on the 7-Scenes split (issue 9): camera model, verification threshold, pose
method, temporal terms, relocalization, and the matcher (vocabulary-guided against the
paper's brute force, for the RGB-D and the colour-only pose).

Database: frames 0:500 at 2 Hz (34 keyframes); queries: frames 500:1000, every frame, inline
backend, no real-time playback (accuracy, not latency, is measured here; the processing
latency p50 is recorded beside it). ``--reverse`` swaps the split (map 500:1000, queries
0:500): the split the temporal weights were chosen on is then not the one reported.

Each variant is a set of overrides:

- ``localize``: LocalizationConfig settings (verification threshold, pose method, ...);
- ``rig``: a ``CameraRig`` for the reader (the camera model), else the reader's default
  (given to the reader as ``rig.json`` in a folder of links to the dataset's files);
- ``use_prior``: False localizes every frame on its own (a kidnapped robot).

One database per distinct rig. The ``default`` sweep is the issue's acceptance: the default
pose and ``--pose landmark``.

    python -m bench.bench_accuracy --out bench/results/accuracy.json
    python -m bench.bench_accuracy --sweep default --sweep temporal
    python -m bench.bench_accuracy --reverse --sweep temporal \
        --out bench/results/accuracy_reverse.json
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

from bench.common import cell, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import RIG_FILE, FrameSelection, open_dataset, write_rig_file
from cloudvslam.datasets.seven_scenes import COLOR_FROM_DEPTH, DEFAULT_RIG, DEPTH_CAMERA
from cloudvslam.pipeline import localize_dataset
from cloudvslam.types import Camera, CameraRig

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
SPLITS = {False: ("0:500", "500:1000"), True: ("500:1000", "0:500")}

# The camera models compared: the published camera for both images (what the reader did before
# issue 9: depth read at the colour pixel, poses taken as the colour camera's); the 525 px
# colour camera DSAC*/ACE assume, with the LIRIS extrinsic; the calibrated default.
PUBLISHED_ONLY = CameraRig.registered(DEPTH_CAMERA)
DSAC_525 = CameraRig(
    Camera(640, 480, 525.0, 525.0, 320.0, 240.0), DEPTH_CAMERA, COLOR_FROM_DEPTH, "depth"
)


@dataclass(frozen=True)
class Variant:
    """One configuration of the sweep.

    Attributes:
        name: Row label.
        sweep: Which sweep it belongs to (a table per sweep).
        localize: LocalizationConfig overrides.
        rig: The reader's rig (None: its default).
        use_prior: False: every frame a relocalization.
    """

    name: str
    sweep: str
    localize: dict = field(default_factory=dict)
    rig: CameraRig | None = None
    use_prior: bool = True


def variants() -> list[Variant]:
    out = [
        Variant("default (auto: RGB-D pose)", "default"),
        Variant("--pose landmark (the paper)", "default", {"pose": {"mode": "landmark"}}),
        Variant("--pose pnp", "default", {"pose": {"mode": "pnp"}}),
        Variant(
            "no prior, retrieval top 10",
            "default",
            {"retrieval": {"mode": "always", "full_top_k": 10}},
            use_prior=False,
        ),
    ]
    for name, rig in (
        ("585 px for colour and depth, unregistered (old reader)", PUBLISHED_ONLY),
        ("525 px colour, registered (DSAC*/ACE rig)", DSAC_525),
        ("calibrated colour, registered (default rig)", None),
    ):
        out.append(Variant(f"{name}, default pose", "camera", rig=rig))
        out.append(Variant(f"{name}, pnp", "camera", {"pose": {"mode": "pnp"}}, rig=rig))
    for pixels in (4.0, 6.0, 8.0, 10.0):
        out.append(
            Variant(
                f"RANSAC {pixels:g} px", "verification", {"verify": {"reprojection_px": pixels}}
            )
        )
    no_temporal = {"previous_frame_weight": 0.0}
    out.append(Variant("pnp (LM + guided matching)", "pose", {"pose": {"mode": "pnp"}}))
    for weight in (1.0, 3.0, 10.0):
        out.append(
            Variant(
                f"rgbd, depth weight {weight:g}, no temporal term",
                "pose",
                {"pose": {"depth_weight": weight, **no_temporal}},
            )
        )
    out.append(
        Variant(
            "rgbd, one round of guided matching",
            "pose",
            {"pose": {"rgbd_rounds": 1, **no_temporal}},
        )
    )
    for weight in (0.0, 0.02, 0.05, 0.1, 0.2, 1.0):
        out.append(
            Variant(
                f"previous frame weight {weight:g}",
                "temporal",
                {"pose": {"previous_frame_weight": weight}},
            )
        )
    for sigma_mm in (4.0, 1.0, 0.5):
        out.append(
            Variant(
                f"motion prior {sigma_mm:g} mm / {0.06 * sigma_mm:g} deg, no previous frame",
                "temporal",
                {
                    "pose": {
                        "motion_sigma_m": sigma_mm / 1000,
                        "motion_sigma_deg": 0.06 * sigma_mm,
                        **no_temporal,
                    }
                },
            )
        )
    brute = {"match": {"strategy": "brute_force"}}
    for pose in ("rgbd", "pnp"):
        out.append(
            Variant(f"{pose}, vocabulary-guided (default)", "matching", {"pose": {"mode": pose}})
        )
        out.append(
            Variant(
                f"{pose}, brute force (the paper)", "matching", {"pose": {"mode": pose}, **brute}
            )
        )
    out.append(
        Variant(
            "motion prior 1 mm + previous frame 0.05",
            "temporal",
            {"pose": {"motion_sigma_m": 0.001, "motion_sigma_deg": 0.06}},
        )
    )
    return out


def _rig_key(rig: CameraRig | None) -> str:
    if rig is None:
        return "default"
    return json.dumps(
        {
            "color": vars(rig.color),
            "depth": None if rig.depth is None else vars(rig.depth),
            "poses_of": rig.poses_of,
            "extrinsic": None if rig.color_from_depth is None else rig.color_from_depth.tolist(),
        },
        sort_keys=True,
    )


def with_rig(dataset_path: Path, rig: CameraRig, folder: Path) -> Path:
    """The dataset seen through another rig: a folder of links to its files and a rig.json
    (the 7-Scenes reader takes the rig from there), so every command reads it unchanged."""
    folder.mkdir(parents=True)
    for entry in Path(dataset_path).iterdir():
        if entry.name.startswith("frame-"):
            (folder / entry.name).symlink_to(entry.resolve())
    write_rig_file(folder / RIG_FILE, rig)
    return folder


def run_variant(
    variant: Variant, dataset_path: Path, work: Path, databases: dict, reverse: bool
) -> dict:
    """Build (or reuse) the variant's database, localize the queries, return the metrics."""
    map_frames, query_frames = SPLITS[reverse]
    key = _rig_key(variant.rig)
    if key not in databases:
        source = dataset_path
        if variant.rig is not None:
            source = with_rig(dataset_path, variant.rig, work / f"dataset-{len(databases)}")
        path = work / f"map-{len(databases)}.db"
        built = build_database(
            open_dataset(source), path, selection=FrameSelection.parse(map_frames)
        )
        databases[key] = (path, built.landmarks, source)
    database, landmarks, source = databases[key]
    config = make_settings(LocalizationConfig, {"backend": {"name": "inline"}}, variant.localize)
    started = time.perf_counter()
    run = localize_dataset(
        source,
        database,
        work / f"run-{abs(hash((variant.name, variant.sweep)))}",
        config,
        FrameSelection.parse(query_frames),
        use_prior=variant.use_prior,
    )
    evaluation = run.evaluation
    return {
        "name": variant.name,
        "sweep": variant.sweep,
        "settings": variant.localize,
        "rig": key,
        "use_prior": variant.use_prior,
        "landmarks": landmarks,
        "map_bytes": database.stat().st_size,
        "within_5cm_5deg": evaluation.success_of_queries["5cm_5deg"],
        "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
        "median_translation_m": evaluation.translation_m.median,
        "median_rotation_deg": evaluation.rotation_deg.median,
        "max_translation_m": evaluation.translation_m.max,
        "frames_over_50cm": evaluation.frames_over_50cm,
        "frames_over_1m": evaluation.frames_over_1m,
        "ate_rmse_m": evaluation.ate_rmse_m,
        "ate_aligned_rmse_m": evaluation.ate_aligned_rmse_m,
        "rpe_per_frame_median_m": evaluation.rpe_per_frame.translation_m.median,
        "rpe_per_frame_median_deg": evaluation.rpe_per_frame.rotation_deg.median,
        "rpe_per_second_median_m": evaluation.rpe_per_second.translation_m.median,
        "localized_share": evaluation.localized_share,
        "pose_sources": evaluation.pose_sources,
        "latency_p50_ms": evaluation.latency_ms.get("p50"),
        "pose_p50_ms": evaluation.stage_ms.get("pose"),
        "wall_s": time.perf_counter() - started,
        "evaluation": evaluation.to_dict(),
    }


def print_tables(console: Console, results: list[dict], split: tuple[str, str]) -> None:
    for sweep in dict.fromkeys(result["sweep"] for result in results):
        table = Table(title=f"7-Scenes redkitchen, map {split[0]}, queries {split[1]}: {sweep}")
        for column in (
            "variant",
            "localized",
            "5cm 5deg",
            "10cm 10deg",
            "median cm",
            "median deg",
            "max m",
            "> 0.5 m",
            "RPE/frame mm",
            "latency ms",
            "pose ms",
        ):
            table.add_column(column, justify="left" if column == "variant" else "right")
        for result in (item for item in results if item["sweep"] == sweep):
            median_m, rpe_m = result["median_translation_m"], result["rpe_per_frame_median_m"]
            table.add_row(
                result["name"],
                cell(result["localized_share"], ".1%"),
                cell(result["within_5cm_5deg"], ".1%"),
                cell(result["within_10cm_10deg"], ".1%"),
                cell(None if median_m is None else median_m * 100, ".2f"),
                cell(result["median_rotation_deg"], ".2f"),
                cell(result["max_translation_m"], ".2f"),
                str(result["frames_over_50cm"]),
                cell(None if rpe_m is None else rpe_m * 1000, ".1f"),
                cell(result["latency_p50_ms"], ".1f"),
                cell(result["pose_p50_ms"], ".1f"),
            )
        console.print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/accuracy.json"))
    parser.add_argument(
        "--sweep",
        action="append",
        help="run only these sweeps (default, camera, verification, pose, temporal, matching)",
    )
    parser.add_argument("--reverse", action="store_true", help="map 500:1000, queries 0:500")
    args = parser.parse_args()
    console = Console(width=200)
    chosen = [v for v in variants() if not args.sweep or v.sweep in args.sweep]
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-accuracy-"))
    databases: dict = {}
    results = []
    for variant in chosen:
        console.print(f"running {variant.sweep}: {variant.name} ...")
        results.append(run_variant(variant, args.dataset, work, databases, args.reverse))
        result = results[-1]
        console.print(
            f"  5cm {result['within_5cm_5deg']:.1%} 10cm {result['within_10cm_10deg']:.1%} "
            f"RPE {result['rpe_per_frame_median_m'] * 1000:.2f} mm"
        )
    split = SPLITS[args.reverse]
    print_tables(console, results, split)
    write_json(
        args.out,
        {
            **provenance(),
            "dataset": str(args.dataset),
            "map_frames": split[0],
            "query_frames": split[1],
            "default_rig": _rig_key(DEFAULT_RIG),
            "results": results,
        },
    )
    console.print(f"written to {args.out}")


if __name__ == "__main__":
    main()
