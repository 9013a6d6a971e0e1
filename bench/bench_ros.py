"""ROS end to end on one machine: `ros play` of the 7-Scenes query frames at rate 1.0 into
`ros localize`, watched by `ros monitor`; publish stamp -> answer latency and drops, with the
inline backend, the process backend, and `--backend ros` with 3 worker nodes; then the same
over ROS 2 (`ros2 play | localize | monitor`, rclpy from the wheels): inline with the
sensor-data image QoS (the default; also one frame at a time, without the feature stage
running ahead) and with a reliable image subscription, `--backend ros2`
with 3 worker nodes, and inline over JPEG (`--compressed`) at 15 Hz. The localizer subscribes
to depth too (its default, the RGB-D pose).

Every frame the player sent is accounted for: answered (a status other than dropped), dropped
by the node while busy, lost before it (gaps in the player's count). "Processing in the node"
(features, search, pose) is compared with `cloudvslam localize` on the same frames, run in
this benchmark, one frame at a time (its total_ms).

Database: frames 0:500 at 2 Hz; queries: frames 500:1000 at their recorded 30 Hz, stamped with
the time of publishing (`--stamp now`), so that stamp -> answer is the latency a robot sees.
Needs ROS 1 (scripts/setup_ros.sh) and ROS 2 (scripts/setup_ros2.sh); starts its own roscore
on a free port and stops it; ROS 2 runs on a random ROS_DOMAIN_ID, discovery on this machine.
With --runs N every configuration runs N times; the table shows each one's median run (by
frames answered).

    python -m bench.bench_ros --out bench/results/ros.json [--only ros|ros2] [--runs 3]
        [--config "ROS 2 inline, sensor QoS" ...]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table
from testing.processes import free_port, start_logged, stop_group

from bench.common import markdown, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.kernels.report import describe_kernels
from cloudvslam.results import read_frame_log
from cloudvslam.ros import COLOR_TOPIC
from cloudvslam.ros2 import DISCOVERY_VARIABLES

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
CLOUDVSLAM = [sys.executable, "-m", "cloudvslam.cli"]
CLIS = {
    "ros": [sys.executable, "-m", "cloudvslam.ros.cli"],
    "ros2": [sys.executable, "-m", "cloudvslam.ros2.cli"],
}
# The localizer without its feature stage ahead (`[playback] pipeline = false`), written into
# the benchmark's folder: "{work}" in an argument is that folder.
ONE_FRAME_AT_A_TIME = "{work}/one_frame_at_a_time.toml"
# name -> (front-end, localize arguments, worker nodes[, play arguments, frame step])
COMPRESSED_15_HZ = (["--compressed", "jpeg", "--no-raw"], 2)
CONFIGURATIONS: dict[str, tuple] = {
    "ROS 1 inline": ("ros", ["--backend", "inline"], 0),
    "ROS 1 inline, one frame at a time": (
        "ros",
        ["--backend", "inline", "--config", ONE_FRAME_AT_A_TIME],
        0,
    ),
    "ROS 1 process, 3 workers": ("ros", ["--backend", "process", "--workers", "3"], 0),
    "ROS 1 ros, 3 worker nodes": ("ros", ["--backend", "ros", "--workers", "3"], 3),
    "ROS 2 inline, sensor QoS": ("ros2", ["--backend", "inline", "--image-qos", "sensor"], 0),
    "ROS 2 inline, sensor QoS, one frame at a time": (
        "ros2",
        ["--backend", "inline", "--image-qos", "sensor", "--config", ONE_FRAME_AT_A_TIME],
        0,
    ),
    "ROS 2 inline, reliable": ("ros2", ["--backend", "inline", "--image-qos", "reliable"], 0),
    "ROS 2 ros2, 3 worker nodes, reliable": (
        "ros2",
        ["--backend", "ros2", "--workers", "3", "--image-qos", "reliable"],
        3,
    ),
    "ROS 2 inline, sensor QoS, JPEG at 15 Hz": (
        "ros2",
        ["--backend", "inline", "--image-qos", "sensor", "--compressed"],
        0,
        *COMPRESSED_15_HZ,
    ),
}


def stop(process: subprocess.Popen) -> None:
    stop_group(process, signal.SIGINT)


def run_configuration(
    name: str,
    configuration: tuple[str, list[str], int],
    database: Path,
    dataset: Path,
    frames: str,
    env: dict,
    work: Path,
    attempt: int = 0,
) -> dict:
    """One run of a configuration (run ``attempt``: its logs and summary are files of its own);
    the monitor's summary, with the count the player published."""
    front, backend, worker_nodes, *play = configuration
    backend = [argument.replace("{work}", str(work)) for argument in backend]
    play_arguments, step = play if play else ([], 1)
    ros = CLIS[front]
    processes = []
    slug = "".join(character if character.isalnum() else "_" for character in name)
    slug = f"{slug}_run{attempt}"
    try:
        for worker in range(worker_nodes):
            processes.append(
                start_logged(
                    [*ros, "worker", "--id", str(worker), "--db", str(database)],
                    env,
                    work / f"{slug}_worker{worker}.log",
                )
            )
        localizer = start_logged(
            [*ros, "localize", "--db", str(database), *backend], env, work / f"{slug}_localize.log"
        )
        processes.append(localizer)
        wait_for_ready(work / f"{slug}_localize.log", localizer)
        summary_file = work / f"{slug}.json"
        # The monitor watches the topic the localizer takes (the player waits for both).
        topic = f"{COLOR_TOPIC}/compressed" if "--compressed" in play_arguments else COLOR_TOPIC
        watch = ["--image-topic", topic, "--idle-exit", "3", "--json", str(summary_file)]
        monitor = start_logged(
            [*ros, "monitor", *watch],
            env,
            work / f"{slug}_monitor.log",
        )
        player = subprocess.run(
            [
                *ros,
                "play",
                str(dataset),
                "--frames",
                f"{frames}:{step}" if step > 1 else frames,
                *play_arguments,
                "--rate",
                "1.0",
                "--stamp",
                "now",
                "--wait-subscribers",
                "2",
                "--wait-timeout",
                "120",
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        if player.returncode != 0:
            raise RuntimeError(f"ros play failed: {player.stderr[-2000:]}")
        if monitor.wait(timeout=120) != 0:
            log = work / f"{slug}_monitor.log"
            raise RuntimeError(f"ros monitor failed: {log.read_text()[-2000:]}")
        summary = json.loads(summary_file.read_text())
        summary["played"] = int(player.stderr.split("published ")[1].split()[0])
        return summary
    finally:
        for process in reversed(processes):
            stop(process)


def wait_for_ready(log: Path, process: subprocess.Popen, timeout_s: float = 240) -> None:
    """The docs' recipe: the localizer prints a line starting with "ready:" once subscribed."""
    give_up = time.monotonic() + timeout_s
    while "\nready: " not in "\n" + log.read_text():
        if process.poll() is not None or time.monotonic() > give_up:
            raise RuntimeError(f"the localizer did not get ready:\n{log.read_text()[-2000:]}")
        time.sleep(0.2)


def offline_processing_ms(dataset: Path, database: Path, frames: str, work: Path) -> float:
    """The median total_ms per frame of `cloudvslam localize` on the same frames (every frame,
    one at a time), in its own process as a user runs it."""
    out = work / "offline"
    command = [*CLOUDVSLAM, "localize", str(dataset), "--db", str(database), "--frames", frames]
    subprocess.run(
        [*command, "-o", str(out)],
        check=True,
        capture_output=True,
        timeout=1800,
    )
    return statistics.median(
        row.timings_ms["total"]
        for row in read_frame_log(out / "frames.csv")
        if "total" in row.timings_ms
    )


def median_run(runs: list[dict]) -> dict:
    """The run of median frames answered (the lower middle one of an even count)."""
    ordered = sorted(runs, key=answered)
    chosen = dict(ordered[(len(ordered) - 1) // 2])
    chosen["answered_runs"] = [answered(run) for run in runs]
    return chosen


def answered(summary: dict) -> int:
    return sum(count for status, count in summary["statuses"].items() if status != "dropped")


def results_table(title: str, results: dict, offline_ms: float) -> Table:
    table = Table(title=title)
    for column in (
        "front-end, backend",
        "played",
        "answered (runs)",
        "dropped while busy / lost before the node / unaccounted",
        "stamp -> answer p50 / p95 (ms)",
        "in the node p50 / p95 (ms)",
        "processing p50 (ms), x localize",
        "partial",
        "retries",
    ):
        table.add_column(column, justify="right")
    for name, summary in results.items():
        played, done = summary["played"], answered(summary)
        unaccounted = played - done - summary["dropped"] - summary["lost"]
        summary["unaccounted"] = unaccounted
        latency, node = summary["stamp_to_answer_ms"], summary["node_latency_ms"]
        processing = summary["node_processing_ms"]["p50"]
        summary["processing_ratio"] = processing / offline_ms
        table.add_row(
            name,
            str(played),
            f"{done} ({done / played:.1%}; {', '.join(map(str, summary['answered_runs']))})",
            f"{summary['dropped']} / {summary['lost']} / {unaccounted}",
            f"{latency['p50']:.1f} / {latency['p95']:.1f}",
            f"{node['p50']:.1f} / {node['p95']:.1f}",
            f"{processing:.1f}, {processing / offline_ms:.2f}x",
            str(summary["partial"]),
            str(summary["retries"]),
        )
    return table


def markdown_table(data: dict) -> list[str]:
    """The docs' table of a run's JSON (bench/doc_figures.py renders docs/results.md's from
    it): one row a configuration, the median run's figures and every run's answered count."""
    results, offline_ms = data["results"], data["offline_processing_ms"]
    played = {summary["played"] for summary in results.values()}
    played_text = str(played.pop()) if len(played) == 1 else "played"
    columns = [
        "front-end, backend",
        f"answered of {played_text} (the {data['runs']} runs)",
        "dropped while busy / lost before the node",
        "stamp -> answer p50 / p95 (ms)",
        "in the node p50 / p95 (ms)",
        "processing p50, x localize",
    ]
    rows = []
    for name, summary in results.items():
        done, latency = answered(summary), summary["stamp_to_answer_ms"]
        node, processing = summary["node_latency_ms"], summary["node_processing_ms"]["p50"]
        runs = ", ".join(map(str, summary["answered_runs"]))
        rows.append(
            [
                name,
                f"{done}, {100 * done / summary['played']:.1f} % ({runs})",
                f"{summary['dropped']} / {summary['lost']}",
                f"{latency['p50']:.1f} / {latency['p95']:.1f}",
                f"{node['p50']:.1f} / {node['p95']:.1f}",
                f"{processing:.1f} ms, {processing / offline_ms:.2f}x",
            ]
        )
    lines = markdown(columns, rows)
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--frames", default="500:1000")
    parser.add_argument("--out", type=Path, default=Path("bench/results/ros.json"))
    parser.add_argument("--only", choices=("ros", "ros2"), help="Run one ROS version only.")
    parser.add_argument("--runs", type=int, default=1, help="Runs of each configuration.")
    parser.add_argument(
        "--config",
        action="append",
        choices=sorted(CONFIGURATIONS),
        help="Run this configuration (repeat); default all.",
    )
    args = parser.parse_args()
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    console = Console(width=200)
    report = describe_kernels()
    cpu = f"{report.cpu_model} ({', '.join(report.simd_flags)}), {os.cpu_count()} cores"
    console.print(f"CPU: {cpu}; kernel {report.auto_kernel} {report.native_path or ''}")
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-ros-"))
    Path(ONE_FRAME_AT_A_TIME.format(work=work)).write_text("[playback]\npipeline = false\n")
    database = work / "map.db"
    build_database(open_dataset(args.dataset), database, selection=FrameSelection(0, 500))
    chosen = {
        name: configuration
        for name, configuration in CONFIGURATIONS.items()
        if (not args.only or configuration[0] == args.only)
        and (not args.config or name in args.config)
    }
    console.print("cloudvslam localize on the same frames, for the processing time ...")
    offline_ms = offline_processing_ms(args.dataset, database, args.frames, work)
    port = free_port()
    env = {
        **os.environ,
        "ROS_MASTER_URI": f"http://127.0.0.1:{port}",
        "ROS_IP": "127.0.0.1",
        "ROS_HOME": str(work / "ros"),
        "ROS_LOG_DIR": str(work / "ros" / "log"),
        "ROS_DOMAIN_ID": str(random.Random(os.getpid()).randint(1, 100)),
    }
    for variable in DISCOVERY_VARIABLES:
        env.pop(variable, None)  # the nodes' default: on loopback only
    # The master as docs/ros.md starts it: alone, on loopback.
    roscore = start_logged([*CLIS["ros"], "core", "--port", str(port)], env, work / "roscore.log")
    results = {}
    try:
        time.sleep(3)
        for name, configuration in chosen.items():
            runs = []
            for run in range(args.runs):
                console.print(f"running {name} ({run + 1} of {args.runs}) ...")
                runs.append(
                    run_configuration(
                        name, configuration, database, args.dataset, args.frames, env, work, run
                    )
                )
            results[name] = median_run(runs)
    finally:
        stop(roscore)
    title = (
        f"play {args.frames} at rate 1.0 -> localize, one machine, {cpu}; median of "
        f"{args.runs} run(s); cloudvslam localize {offline_ms:.1f} ms per frame"
    )
    console.print(results_table(title, results, offline_ms))
    write_json(
        args.out,
        {
            "benchmark": "ros",
            **provenance("ros-rclpy", "ros-rmw-fastrtps-cpp", "ros-fastdds", "rospy"),
            "cpu": {"model": report.cpu_model, "simd_flags": report.simd_flags},
            "frames": args.frames,
            "runs": args.runs,
            "offline_processing_ms": offline_ms,
            "results": results,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
