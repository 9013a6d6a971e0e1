"""The core issue's benchmark on the 7-Scenes split: latency per stage, search statistics,
throughput per backend and worker count, real-time playback, and the matching kernel.

Database: frames 0:500 at 2 Hz; queries: frames 500:1000. Every configuration runs the same
500 queries after one warm-up pass of 20 frames; offline runs process every frame (throughput
= frames / wall time), real-time runs play the frames at their recorded 30 Hz and drop what
arrives while the localizer is busy.

A last section searches the whole database for every frame (no prior, no retrieval: the
paper's third step, after the neighbourhood searches failed), inline against the process
backend with 2 workers, on the 7-Scenes map and on the 20,000-landmark synthetic building
(kept in --work, shared with bench_offload).

    python -m bench.bench_localization --out bench/results/localization.json
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from bench.common import DEFAULT_WORK, building_inputs, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.database import LandmarkMap
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.kernels import make_kernel
from cloudvslam.pipeline import localize_dataset
from cloudvslam.types import TIMING_STAGES as STAGES

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"


def run_configuration(
    name, dataset, database, out, settings, selection, warm_up, use_prior: bool = True
):
    config = make_settings(LocalizationConfig, settings)
    # Warm-up: imports, worker start-up, caches; not measured.
    localize_dataset(dataset, database, out / f"{name}-warmup", config, warm_up, None, use_prior)
    run = localize_dataset(dataset, database, out / name, config, selection, None, use_prior)
    evaluation = run.evaluation
    return {
        "name": name,
        "settings": settings,
        "stage_ms_p50": {stage: evaluation.stage_ms.get(stage) for stage in STAGES},
        "latency_ms": evaluation.latency_ms,
        "end_to_end_ms": evaluation.end_to_end_ms,
        "landmarks_searched_mean": evaluation.landmarks_searched_mean,
        "resolved": evaluation.stages_of_localized,
        "throughput_hz": evaluation.throughput_hz,
        "dropped_share": evaluation.dropped_share,
        "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
        "median_error_m": evaluation.translation_m.median,
        "frames_over_1m": evaluation.frames_over_1m,
    }


def kernel_rate(database: Path, repeats: int = 5) -> dict:
    """Pairs per second of the kernels on this workload: one query against every landmark."""
    landmark_map = LandmarkMap.load(database)
    rng = np.random.default_rng(0)
    query = landmark_map.descriptors[rng.choice(len(landmark_map.descriptors), 2000, replace=False)]
    pairs = len(query) * len(landmark_map.descriptors)
    rates = {}
    for name in ("native", "faiss", "numpy"):
        try:
            kernel = make_kernel(name)
        except Exception as error:  # an unavailable kernel is reported, not fatal
            rates[name] = {"error": str(error)}
            continue
        kernel.knn2(query, landmark_map.descriptors, landmark_map.offsets)
        times = []
        for _ in range(1 if name == "numpy" else repeats):
            started = time.perf_counter()
            kernel.knn2(query, landmark_map.descriptors, landmark_map.offsets)
            times.append(time.perf_counter() - started)
        rates[name] = {
            "pairs_per_s": pairs / float(np.median(times)),
            "seconds": float(np.median(times)),
        }
    rates["auto"] = make_kernel("auto").name
    rates["pairs_per_call"] = pairs
    return rates


def whole_database_rows(args, database: Path, work: Path, console: Console) -> list[dict]:
    """Every frame searches the whole map (no prior, no retrieval), inline and on 2 workers."""
    building, building_queries = building_inputs(
        args.work, args.building_size, args.building_queries, console
    )
    first = FrameSelection.parse(args.queries).start or 0
    maps = [
        ("7-Scenes", args.dataset, database, FrameSelection(first, first + args.whole_queries)),
        ("building", building_queries, building, FrameSelection(0, args.building_queries)),
    ]
    settings = {"retrieval": {"mode": "never"}}
    rows = []
    for scene, dataset, scene_map, selection in maps:
        warm_up = FrameSelection(selection.start, selection.start + 1)  # worker start-up
        runs = {}
        for backend in ({"name": "inline"}, {"name": "process", "workers": 2}):
            name = f"{scene}, whole database, {backend['name']}"
            console.print(f"running {name} ...")
            runs[backend["name"]] = run_configuration(
                name,
                dataset,
                scene_map,
                work,
                {**settings, "backend": backend},
                selection,
                warm_up,
                use_prior=False,
            )
        inline, process = runs["inline"], runs["process"]
        rows.append(
            {
                "scene": scene,
                "queries": f"{selection.start}:{selection.stop}",
                "landmarks_searched_mean": inline["landmarks_searched_mean"],
                "inline": inline,
                "process_2": process,
                "search_stage_speedup": inline["stage_ms_p50"]["search"]
                / process["stage_ms_p50"]["search"],
                "throughput_speedup": process["throughput_hz"] / inline["throughput_hz"],
            }
        )
    table = Table(
        title="whole-database search (no prior, no retrieval): inline vs process, 2 workers"
    )
    for column in (
        "scene",
        "queries",
        "landmarks/frame",
        "search p50 ms inline / process",
        "frames/s inline / process",
        "search speed-up",
        "throughput speed-up",
        "within 10 cm inline / process",
    ):
        table.add_column(column, justify="right")
    for row in rows:
        inline, process = row["inline"], row["process_2"]
        table.add_row(
            row["scene"],
            row["queries"],
            f"{row['landmarks_searched_mean']:.0f}",
            f"{inline['stage_ms_p50']['search']:.1f} / {process['stage_ms_p50']['search']:.1f}",
            f"{inline['throughput_hz']:.2f} / {process['throughput_hz']:.2f}",
            f"{row['search_stage_speedup']:.2f}x",
            f"{row['throughput_speedup']:.2f}x",
            f"{inline['within_10cm_10deg']:.1%} / {process['within_10cm_10deg']:.1%}",
        )
    console.print(table)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/localization.json"))
    parser.add_argument("--queries", default="500:1000", help="query frames START:STOP[:STEP]")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="the building's map")
    parser.add_argument("--building-size", type=int, default=54, help="54: ~20,000 landmarks")
    parser.add_argument(
        "--whole-queries", type=int, default=100, help="7-Scenes queries of the whole search"
    )
    parser.add_argument(
        "--building-queries", type=int, default=10, help="building queries of the whole search"
    )
    args = parser.parse_args()
    console = Console(width=200)
    selection = FrameSelection.parse(args.queries)
    warm_up = FrameSelection(selection.start, (selection.start or 0) + 20)
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-bench-"))
    database = work / "map.db"
    built = build_database(open_dataset(args.dataset), database, selection=FrameSelection(0, 500))
    console.print(f"database: {built.landmarks} landmarks in {built.seconds:.1f} s")

    configurations = [
        ("inline", {"backend": {"name": "inline"}}),
        ("process-1", {"backend": {"name": "process", "workers": 1}}),
        ("process-2", {"backend": {"name": "process", "workers": 2}}),
        ("process-9", {"backend": {"name": "process", "workers": 9}}),
        ("inline realtime", {"backend": {"name": "inline"}, "playback": {"realtime": True}}),
        (
            "process-2 realtime",
            {"backend": {"name": "process", "workers": 2}, "playback": {"realtime": True}},
        ),
        (
            "process-9 realtime",
            {"backend": {"name": "process", "workers": 9}, "playback": {"realtime": True}},
        ),
        ("inline, landmark pose", {"backend": {"name": "inline"}, "pose": {"mode": "landmark"}}),
        # The paper's search exactly: every landmark of the neighbourhood matched, no retrieval.
        ("inline, paper search", {"backend": {"name": "inline"}, "retrieval": {"mode": "never"}}),
        (
            "process-2, paper search",
            {"backend": {"name": "process", "workers": 2}, "retrieval": {"mode": "never"}},
        ),
        (
            "process-9 realtime, paper search",
            {
                "backend": {"name": "process", "workers": 9},
                "playback": {"realtime": True},
                "retrieval": {"mode": "never"},
            },
        ),
    ]
    results = []
    for name, settings in configurations:
        console.print(f"running {name} ...")
        results.append(
            run_configuration(name, args.dataset, database, work, settings, selection, warm_up)
        )

    stage_table = Table(
        title="median latency per stage (ms); matching and verification summed over the tasks"
    )
    stage_table.add_column("configuration")
    for stage in STAGES:
        stage_table.add_column(stage, justify="right")
    for result in results:
        stage_table.add_row(result["name"], *(f"{result['stage_ms_p50'][s]:.1f}" for s in STAGES))
    console.print(stage_table)

    table = Table(title=f"7-Scenes redkitchen, database 0:500 at 2 Hz, queries {args.queries}")
    for column in (
        "configuration",
        "total p50/p95 ms",
        "end-to-end p50 ms",
        "frames/s",
        "dropped",
        "landmarks/frame",
        "first / expanded / full",
        "within 10 cm, 10 deg",
        "median error",
    ):
        table.add_column(column, justify="right")
    for result in results:
        resolved = result["resolved"]
        table.add_row(
            result["name"],
            f"{result['latency_ms']['p50']:.1f} / {result['latency_ms']['p95']:.1f}",
            f"{result['end_to_end_ms']['p50']:.1f}",
            f"{result['throughput_hz']:.1f}",
            f"{result['dropped_share']:.1%}",
            f"{result['landmarks_searched_mean']:.1f}",
            " / ".join(f"{resolved[stage]:.1%}" for stage in ("neighbourhood", "expanded", "full")),
            f"{result['within_10cm_10deg']:.1%}",
            f"{result['median_error_m'] * 100:.1f} cm",
        )
    console.print(table)

    by_name = {result["name"]: result for result in results}
    inline, process = by_name["inline, paper search"], by_name["process-2, paper search"]
    speedup = {
        "search_stage": inline["stage_ms_p50"]["search"] / process["stage_ms_p50"]["search"],
        "frame_total": inline["latency_ms"]["p50"] / process["latency_ms"]["p50"],
        "throughput": process["throughput_hz"] / inline["throughput_hz"],
    }
    console.print(
        "process backend, 2 workers, against inline on the paper's exhaustive search: "
        f"search stage {speedup['search_stage']:.2f}x faster, frame total "
        f"{speedup['frame_total']:.2f}x, throughput {speedup['throughput']:.2f}x"
    )

    whole = whole_database_rows(args, database, work, console)

    kernels = kernel_rate(database)
    kernel_table = Table(
        title=f"matching kernel on this workload ({kernels['pairs_per_call']:.2e} pairs per call)"
    )
    kernel_table.add_column("kernel")
    kernel_table.add_column("pairs/s", justify="right")
    for name in ("native", "faiss", "numpy"):
        rate = kernels[name].get("pairs_per_s")
        kernel_table.add_row(
            name + (" (chosen)" if name == kernels["auto"] else ""),
            f"{rate:.2e}" if rate else "n/a",
        )
    console.print(kernel_table)
    console.print(
        "Chosen: the native AVX-512 VPOPCNTDQ kernel, the fastest exact option measured "
        "(python -m bench.bench_kernels compares faiss, OpenCV, numpy, simsimd, numkong, usearch); "
        "it is single-threaded inside each worker, the workers are the parallelism."
    )
    write_json(
        args.out,
        {
            "benchmark": "localization",
            **provenance("faiss-cpu"),
            "repeats": 1,
            "process_2_over_inline_paper_search": speedup,
            "whole_database_search": whole,
            "queries": args.queries,
            "warm_up_frames": 20,
            "configurations": results,
            "kernels": kernels,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
