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

With --viz-overhead, a section measures what the viewer costs (issue 23 §3): the same frames
localized with and without ``--viz rrd``'s session (its logger thread, its search trace), runs
alternating in this one process, and the per-frame times (p50, p90) of each side and their
difference. --only-viz-overhead runs that section alone.

    python -m bench.bench_localization --out bench/results/localization.json
    python -m bench.bench_localization --only-viz-overhead --queries 500:600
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
from cloudvslam.playback import RunRecord
from cloudvslam.types import TIMING_STAGES as STAGES
from cloudvslam.types import Status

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


# The viewer's cost is measured on these (name, settings): offline runs for the per-frame
# times, a real-time run at the recorded 30 Hz for the drops.
VIZ_CONFIGURATIONS = (
    ("inline", {"backend": {"name": "inline"}}),
    ("process-2", {"backend": {"name": "process", "workers": 2}}),
    (
        "process-2 realtime",
        {"backend": {"name": "process", "workers": 2}, "playback": {"realtime": True}},
    ),
)


def localize_watched(
    dataset: Path,
    database: Path,
    out: Path,
    config: LocalizationConfig,
    selection: FrameSelection,
    watched: bool,
) -> tuple[RunRecord, float, float]:
    """One run, with the viewer (``--viz rrd``: a recording in ``out``) or without; its record,
    the seconds the viewer took after the run to log what was left, and the CPU seconds of
    the viewer's logger thread (0 and 0 without)."""
    if not watched:
        return localize_dataset(dataset, database, out, config, selection).record, 0.0, 0.0
    from cloudvslam.viz.session import start_viz

    session = start_viz("rrd", out, dataset, database, selection, config.search.plane)
    run = localize_dataset(
        dataset,
        database,
        out,
        config,
        selection,
        progress=session.logger.progress,
        search_trace=session.logger.search_recorder,
    )
    started = time.perf_counter()
    session.close(out)
    return run.record, time.perf_counter() - started, session.logger.cpu_s


def frame_times_ms(records: list[RunRecord], stage: str) -> np.ndarray:
    """The ``stage`` time (ms) of every processed frame of ``records``."""
    return np.array(
        [
            result.timings_ms[stage]
            for record in records
            for result in record.results
            if result.status is not Status.DROPPED and stage in result.timings_ms
        ]
    )


def viz_overhead_row(name, settings, args, database: Path, work: Path, console) -> dict:
    """One configuration run ``--viz-repeats`` times each way, alternating (the order flips
    every repeat, so that a drift of the machine falls on both sides)."""
    config = make_settings(LocalizationConfig, settings)
    selection = FrameSelection.parse(args.queries)
    warm_up = FrameSelection(selection.start, (selection.start or 0) + 20)
    records: dict[bool, list[RunRecord]] = {False: [], True: []}
    drains, logger_cpu_ms = [], []
    for watched in (False, True):  # imports, worker start-up, Rerun's first recording
        out = work / f"viz-warm-up-{name}-{watched}"
        localize_watched(args.dataset, database, out, config, warm_up, watched)
    for repeat in range(args.viz_repeats):
        for watched in (False, True) if repeat % 2 == 0 else (True, False):
            console.print(f"running {name}, {'with' if watched else 'without'} the viewer ...")
            out = work / f"viz-{name}-{repeat}-{watched}"
            record, drain_s, cpu_s = localize_watched(
                args.dataset, database, out, config, selection, watched
            )
            records[watched].append(record)
            if watched:
                drains.append(drain_s)
                logger_cpu_ms.append(1e3 * cpu_s / max(1, record.processed))
    row: dict = {"name": name, "settings": settings, "repeats": args.viz_repeats}
    for watched, side in ((False, "without"), (True, "with")):
        totals = frame_times_ms(records[watched], "total")
        row[side] = {
            "frames": len(totals),
            "total_ms_p50": float(np.percentile(totals, 50)),
            "total_ms_p90": float(np.percentile(totals, 90)),
            "end_to_end_ms_p50": float(np.median(frame_times_ms(records[watched], "end_to_end"))),
            "frames_per_s": float(np.mean([record.throughput_hz for record in records[watched]])),
            "dropped": int(
                sum(len(record.results) - record.processed for record in records[watched])
            ),
        }
    row["difference_ms_p50"] = row["with"]["total_ms_p50"] - row["without"]["total_ms_p50"]
    row["difference_ms_p90"] = row["with"]["total_ms_p90"] - row["without"]["total_ms_p90"]
    row["drain_after_run_s_max"] = max(drains)
    row["logger_cpu_ms_per_frame"] = float(np.mean(logger_cpu_ms))
    return row


def viz_overhead_rows(args, database: Path, work: Path, console: Console) -> list[dict]:
    """The viewer's cost on each of ``VIZ_CONFIGURATIONS``, and its table."""
    rows = [
        viz_overhead_row(name, settings, args, database, work, console)
        for name, settings in VIZ_CONFIGURATIONS
    ]
    table = Table(
        title=f"the viewer's cost (--viz rrd), queries {args.queries}, {args.viz_repeats} runs "
        "each way, alternating; per-frame total (features to pose) in ms"
    )
    for column in (
        "configuration",
        "frames each way",
        "p50 without / with",
        "p90 without / with",
        "p50 difference",
        "p90 difference",
        "end-to-end p50 without / with",
        "frames/s without / with",
        "dropped without / with",
        "logging after the run (s)",
        "logger CPU per frame (ms)",
    ):
        table.add_column(column, justify="right")
    for row in rows:
        without, watched = row["without"], row["with"]
        table.add_row(
            row["name"],
            f"{without['frames']} / {watched['frames']}",
            f"{without['total_ms_p50']:.1f} / {watched['total_ms_p50']:.1f}",
            f"{without['total_ms_p90']:.1f} / {watched['total_ms_p90']:.1f}",
            f"{row['difference_ms_p50']:+.2f}",
            f"{row['difference_ms_p90']:+.2f}",
            f"{without['end_to_end_ms_p50']:.1f} / {watched['end_to_end_ms_p50']:.1f}",
            f"{without['frames_per_s']:.1f} / {watched['frames_per_s']:.1f}",
            f"{without['dropped']} / {watched['dropped']}",
            f"{row['drain_after_run_s_max']:.2f}",
            f"{row['logger_cpu_ms_per_frame']:.1f}",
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
    parser.add_argument(
        "--viz-overhead", action="store_true", help="also measure the viewer's per-frame cost"
    )
    parser.add_argument(
        "--only-viz-overhead", action="store_true", help="measure the viewer's cost only"
    )
    parser.add_argument("--viz-repeats", type=int, default=2, help="runs each way per setting")
    args = parser.parse_args()
    console = Console(width=200)
    selection = FrameSelection.parse(args.queries)
    warm_up = FrameSelection(selection.start, (selection.start or 0) + 20)
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-bench-"))
    database = work / "map.db"
    built = build_database(open_dataset(args.dataset), database, selection=FrameSelection(0, 500))
    console.print(f"database: {built.landmarks} landmarks in {built.seconds:.1f} s")
    if args.only_viz_overhead:
        write_json(
            args.out,
            {
                "benchmark": "localization, the viewer's cost",
                **provenance("rerun-sdk"),
                "queries": args.queries,
                "viz_overhead": viz_overhead_rows(args, database, work, console),
            },
        )
        console.print(f"JSON written to {args.out}")
        return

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
    viz = viz_overhead_rows(args, database, work, console) if args.viz_overhead else None
    console.print(
        "Chosen: the native AVX-512 VPOPCNTDQ kernel, the fastest exact option measured "
        "(python -m bench.bench_kernels compares faiss, OpenCV, numpy, simsimd, numkong, usearch); "
        "it is single-threaded inside each worker, the workers are the parallelism."
    )
    write_json(
        args.out,
        {
            "benchmark": "localization",
            **provenance("faiss-cpu", "rerun-sdk"),
            "repeats": 1,
            "process_2_over_inline_paper_search": speedup,
            "whole_database_search": whole,
            "queries": args.queries,
            "warm_up_frames": 20,
            "configurations": results,
            "kernels": kernels,
            "viz_overhead": viz,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
