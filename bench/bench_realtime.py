"""Real time on this CPU: the 7-Scenes split per native kernel path, offline and played at 30
and 60 Hz, the matching work against brute force, and the building's whole-database search.

Database: 7-Scenes redkitchen frames 0:500 at 2 Hz; queries 500:1000 (all 500 counted: a
dropped or lost frame is a failure). Each native path runs with ``CLOUDVSLAM_NATIVE_PATH``
forced, so that a CPU with AVX-512 also measures the AVX2 case; by default the path ``auto``
picks and, where that is not it, ``avx2``. Per path:

- offline, inline, default pose, one frame at a time (``playback.pipeline = false``) and
  pipelined (the default: the next frame's features meanwhile): per-frame time (features to
  pose) p50 / p95 and per stage, and the wall time per frame (reading included);
- offline, inline, ``match.strategy = brute_force`` (auto path only): descriptor pairs and
  accuracy of the paper's brute force against the default vocabulary-guided matching, in the
  same run of this script;
- real time at 30 Hz (rate 1.0), inline and process backend (2 workers): dropped share and
  share of all queries within 10 cm, 10 deg, each the median of ``--runs`` runs;
- real time at 60 Hz (rate 2.0): frames answered by the process backend over inline, the
  two alternated, the median of the per-run ratios;
- the synthetic building (about 20,000 landmarks), every frame searched over the whole map
  (no prior, no retrieval): per-frame p50, and whether the best landmark of every frame equals
  brute force's.

Every run is ``cloudvslam localize`` in a process of its own, with the native path forced
through the environment, as a user would run it. Every row names the CPU model and its SIMD
flags.

    python -m bench.bench_realtime --out bench/results/realtime.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.common import DEFAULT_WORK, building_inputs, markdown, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.kernels import make_kernel, supported_paths
from cloudvslam.kernels.native import PATH_ENVIRONMENT_VARIABLE
from cloudvslam.kernels.report import describe_kernels
from cloudvslam.results import read_frame_log
from cloudvslam.types import Status

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
QUERIES = FrameSelection(500, 1000)
PROCESS = {"name": "process", "workers": 2}


def run(dataset, database, out: Path, settings: dict, selection, use_prior=True) -> dict:
    """One ``cloudvslam localize`` in a process of its own (as a user runs it: start-up is
    reported as ``ready_s``, not counted in the frames), and the figures this benchmark
    reports, read back from its results folder."""
    out.mkdir(parents=True)
    config = out / "settings.toml"
    config.write_text(toml_of(settings))
    command = [
        *(sys.executable, "-m", "cloudvslam.cli", "localize", str(dataset)),
        *("--db", str(database), "--out", str(out / "run"), "--frames", str(selection)),
        *("--config", str(config)),
        *([] if use_prior else ["--no-prior"]),
    ]
    subprocess.run(command, check=True, capture_output=True, text=True)
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    evaluation, counts = metrics["evaluation"], metrics["run"]
    results = read_frame_log(out / "run" / "frames.csv")
    return {
        "settings": settings,
        "command": " ".join(command),
        "total_ms": {key: evaluation["latency_ms"][key] for key in ("p50", "p95")},
        "stage_ms_p50": evaluation["stage_ms"],
        "answered": sum(item.status is not Status.DROPPED for item in results),
        "dropped_share": evaluation["dropped_share"],
        "within_5cm_5deg": evaluation["success_of_queries"]["5cm_5deg"],
        "within_10cm_10deg": evaluation["success_of_queries"]["10cm_10deg"],
        "pairs_per_frame": evaluation["descriptor_pairs_mean"],
        "ready_s": counts["ready_s"],
        "wall_ms_per_frame": counts["wall_s"] * 1e3 / len(results),
        "best_landmarks": [item.best_landmark_id for item in results],
    }


def toml_of(settings: dict) -> str:
    """Sections of settings as TOML (the values here are numbers, booleans and strings)."""
    lines = []
    for section, values in settings.items():
        lines.append(f"[{section}]")
        lines += [f"{key} = {json.dumps(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


def median_of(runs: list[dict], key: str) -> float:
    return float(statistics.median(item[key] for item in runs))


def path_rows(args, path: str, database: Path, work: Path, console: Console) -> dict:
    """Every 7-Scenes figure of one native path (the path forced for the whole row)."""
    os.environ[PATH_ENVIRONMENT_VARIABLE] = path
    folder = work / path
    console.print(f"{path}: offline, inline, one frame at a time ...")
    single = run(
        args.dataset, database, folder / "single", {"playback": {"pipeline": False}}, QUERIES
    )
    console.print(f"{path}: offline, inline ...")
    offline = run(args.dataset, database, folder / "offline", {}, QUERIES)
    rows: dict = {"path": path, "offline_one_at_a_time": single, "offline": offline}
    if path == args.paths[0]:
        console.print(f"{path}: offline, inline, brute force ...")
        rows["offline_brute_force"] = run(
            args.dataset,
            database,
            folder / "brute",
            {"match": {"strategy": "brute_force"}},
            QUERIES,
        )
    for rate in (1.0, 2.0):
        for backend in ({"name": "inline"}, PROCESS):
            name = f"{backend['name']}-{rate:g}"
            rows[name] = []
        for attempt in range(args.runs):  # inline and process alternated, run by run
            for backend in ({"name": "inline"}, PROCESS):
                name = f"{backend['name']}-{rate:g}"
                console.print(f"{path}: real time {rate:g}x, {backend['name']}, run {attempt + 1}")
                settings = {"backend": backend, "playback": {"realtime": True, "rate": rate}}
                out = folder / f"{name}-{attempt}"
                rows[name].append(run(args.dataset, database, out, settings, QUERIES))
    ratios = [
        process["answered"] / inline["answered"]
        for inline, process in zip(rows["inline-2"], rows["process-2"], strict=True)
    ]
    rows["process_over_inline_at_60_hz"] = {"per_run": ratios, "median": statistics.median(ratios)}
    return rows


def building_rows(args, path: str, work: Path, console: Console) -> dict:
    """The whole-database search of the building, vocabulary-guided and brute force."""
    os.environ[PATH_ENVIRONMENT_VARIABLE] = path
    building, queries = building_inputs(args.work, 54, args.building_queries, console)
    selection = FrameSelection(0, args.building_queries)
    found = {}
    for strategy in ("vocabulary", "brute_force"):
        console.print(f"{path}: building, whole database, {strategy} ...")
        settings = {"retrieval": {"mode": "never"}, "match": {"strategy": strategy}}
        found[strategy] = run(
            queries, building, work / path / f"building-{strategy}", settings, selection, False
        )
    vocabulary, brute = found["vocabulary"], found["brute_force"]
    return {
        "path": path,
        "vocabulary": vocabulary,
        "brute_force": brute,
        "same_best_landmark": vocabulary["best_landmarks"] == brute["best_landmarks"],
    }


PATH_COLUMNS = (
    "native path",
    "frame p50 / p95, one at a time (ms)",
    "pipelined: frame p50 / p95, wall per frame (ms)",
    "within 5 / 10 cm (offline)",
    "pairs per frame",
    "30 Hz dropped, inline / process",
    "30 Hz within 10 cm, inline / process",
    "60 Hz answered, process / inline",
)
BUILDING_COLUMNS = (
    "native path",
    "queries",
    "per-frame p50, vocabulary-guided / brute force (ms)",
    "pairs per frame",
    "same best landmark as brute force",
)
STAGE_LABELS = (("offline_one_at_a_time", "one at a time"), ("offline", "pipelined"))


def path_cells(row: dict) -> list[str]:
    """One native path's 7-Scenes figures, a cell per ``PATH_COLUMNS``."""
    offline, single = row["offline"], row["offline_one_at_a_time"]
    return [
        row["path"],
        f"{single['total_ms']['p50']:.1f} / {single['total_ms']['p95']:.1f}",
        f"{offline['total_ms']['p50']:.1f} / {offline['total_ms']['p95']:.1f}, "
        f"{offline['wall_ms_per_frame']:.1f}",
        f"{offline['within_5cm_5deg']:.1%} / {offline['within_10cm_10deg']:.1%}",
        f"{offline['pairs_per_frame']:.3g}",
        f"{median_of(row['inline-1'], 'dropped_share'):.1%} / "
        f"{median_of(row['process-1'], 'dropped_share'):.1%}",
        f"{median_of(row['inline-1'], 'within_10cm_10deg'):.1%} / "
        f"{median_of(row['process-1'], 'within_10cm_10deg'):.1%}",
        f"{row['process_over_inline_at_60_hz']['median']:.2f}x",
    ]


def building_cells(row: dict) -> list[str]:
    """One native path's building figures, a cell per ``BUILDING_COLUMNS``."""
    vocabulary, brute = row["vocabulary"], row["brute_force"]
    return [
        row["path"],
        str(len(vocabulary["best_landmarks"])),
        f"{vocabulary['total_ms']['p50']:.0f} / {brute['total_ms']['p50']:.0f}",
        f"{vocabulary['pairs_per_frame']:.3g} / {brute['pairs_per_frame']:.3g}",
        "yes, every query" if row["same_best_landmark"] else "NO",
    ]


def stage_names(rows: list[dict]) -> list[str]:
    return list(rows[0]["offline"]["stage_ms_p50"])


def stage_rows(rows: list[dict]) -> list[list[str]]:
    """Per native path, one frame at a time and pipelined: the offline stage p50s (ms)."""
    names = stage_names(rows)
    return [
        [f"{row['path']}, {label}", *(f"{row[key]['stage_ms_p50'][name]:.1f}" for name in names)]
        for row in rows
        for key, label in STAGE_LABELS
    ]


def matching_work(row: dict) -> str:
    """The default matcher's work and accuracy against brute force, in one run (auto path)."""
    brute, default = row["offline_brute_force"], row["offline"]
    share = default["pairs_per_frame"] / brute["pairs_per_frame"]
    return (
        f"matching work, {row['path']} path: vocabulary-guided "
        f"{default['pairs_per_frame']:.3g} pairs/frame against brute force "
        f"{brute['pairs_per_frame']:.3g} ({share:.1%}); "
        f"within 5 cm {default['within_5cm_5deg']:.1%} against {brute['within_5cm_5deg']:.1%}, "
        f"within 10 cm {default['within_10cm_10deg']:.1%} against "
        f"{brute['within_10cm_10deg']:.1%}"
    )


def markdown_table(data: dict) -> list[str]:
    """The docs' per-path table of a run's JSON, and its matching-work line (bench/doc_figures.py
    renders docs/results.md's from it)."""
    rows = data["paths"]
    lines = markdown(PATH_COLUMNS, [path_cells(row) for row in rows])
    if "offline_brute_force" in rows[0]:
        lines += ["", matching_work(rows[0]) + "."]
    return lines


def stage_table(data: dict) -> list[str]:
    """The docs' table of offline stage p50s of a run's JSON."""
    rows = data["paths"]
    return markdown(["", *stage_names(rows)], stage_rows(rows))


def building_table(data: dict) -> list[str]:
    """The docs' building table of a run's JSON."""
    return markdown(BUILDING_COLUMNS, [building_cells(row) for row in data["building"]])


def rich_table(title: str, columns, rows: list[list[str]]) -> Table:
    table = Table(title=title)
    for column in columns:
        table.add_column(column, justify="right")
    for cells in rows:
        table.add_row(*cells)
    return table


def print_tables(console: Console, cpu: str, rows: list[dict], buildings: list[dict]) -> None:
    title = f"7-Scenes split, 500 queries, default (RGB-D) pose; {cpu}"
    console.print(rich_table(title, PATH_COLUMNS, [path_cells(row) for row in rows]))
    if "offline_brute_force" in rows[0]:
        console.print(matching_work(rows[0]))
    title = "offline stage p50 (ms); matching and verification summed over tasks"
    console.print(rich_table(title, ["native path", *stage_names(rows)], stage_rows(rows)))
    if buildings:
        title = "building, ~20,000 landmarks, whole-database search per frame"
        cells = [building_cells(row) for row in buildings]
        console.print(rich_table(title, BUILDING_COLUMNS, cells))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/realtime.json"))
    parser.add_argument("--runs", type=int, default=3, help="real-time runs per configuration")
    parser.add_argument(
        "--paths", default="", help="native paths, comma-separated (default: auto's and avx2)"
    )
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="the building's map")
    parser.add_argument("--building-queries", type=int, default=10)
    parser.add_argument("--no-building", action="store_true", help="skip the building")
    args = parser.parse_args()
    console = Console(width=200)
    paths = supported_paths()
    auto = make_kernel("native").path if paths else "none"
    args.paths = (
        args.paths.split(",")
        if args.paths
        else [auto, *(["avx2"] * ("avx2" in paths and auto != "avx2"))]
    )
    report = describe_kernels()
    cpu = f"{report.cpu_model} ({', '.join(report.simd_flags)})"
    console.print(f"CPU: {cpu}; native paths {', '.join(paths)}; measuring {', '.join(args.paths)}")
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-realtime-"))
    database = work / "map.db"
    build_database(open_dataset(args.dataset), database, selection=FrameSelection(0, 500))
    rows = [path_rows(args, path, database, work, console) for path in args.paths]
    buildings = (
        []
        if args.no_building
        else [building_rows(args, path, work, console) for path in args.paths]
    )
    write_json(
        args.out,
        {
            "benchmark": "realtime",
            **provenance("faiss-cpu"),
            "cpu": {"model": report.cpu_model, "simd_flags": report.simd_flags, "paths": paths},
            "queries": str(QUERIES),
            "runs": args.runs,
            "statistic": "median of runs (real time); one run offline",
            "paths": rows,
            "building": buildings,
        },
    )
    print_tables(console, cpu, rows, buildings)
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
