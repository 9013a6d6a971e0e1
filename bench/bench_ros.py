"""ROS end to end on one machine: `ros play` of the 7-Scenes query frames at rate 1.0 into
`ros localize`, watched by `ros monitor`; publish stamp -> answer latency and drops, with the
inline backend, the process backend, and `--backend ros` with 3 worker nodes; then the same
over ROS 2 (`ros2 play | localize | monitor`, rclpy from the wheels): inline with the
sensor-data image QoS (the default) and with a reliable image subscription, and
`--backend ros2` with 3 worker nodes.

Database: frames 0:500 at 2 Hz; queries: frames 500:1000 at their recorded 30 Hz, stamped with
the time of publishing (`--stamp now`), so that stamp -> answer is the latency a robot sees.
Needs ROS 1 (scripts/setup_ros.sh) and ROS 2 (scripts/setup_ros2.sh); starts its own roscore
on a free port and stops it; ROS 2 runs on a random ROS_DOMAIN_ID, discovery on this machine.

    python -m bench.bench_ros --out bench/results/ros.json [--only ros|ros2]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table
from testing.processes import free_port, start_logged, stop_group

from bench.common import provenance, write_json
from cloudvslam.database import build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.ros2 import DISCOVERY_VARIABLES

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
CLIS = {
    "ros": [sys.executable, "-m", "cloudvslam.ros.cli"],
    "ros2": [sys.executable, "-m", "cloudvslam.ros2.cli"],
}
# name -> (front-end, localize arguments, worker nodes)
CONFIGURATIONS = {
    "ROS 1 inline": ("ros", ["--backend", "inline"], 0),
    "ROS 1 process, 3 workers": ("ros", ["--backend", "process", "--workers", "3"], 0),
    "ROS 1 ros, 3 worker nodes": ("ros", ["--backend", "ros", "--workers", "3"], 3),
    "ROS 2 inline, sensor QoS": ("ros2", ["--backend", "inline", "--image-qos", "sensor"], 0),
    "ROS 2 inline, reliable": ("ros2", ["--backend", "inline", "--image-qos", "reliable"], 0),
    "ROS 2 ros2, 3 worker nodes, reliable": (
        "ros2",
        ["--backend", "ros2", "--workers", "3", "--image-qos", "reliable"],
        3,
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
) -> dict:
    front, backend, worker_nodes = configuration
    ros = CLIS[front]
    processes = []
    slug = "".join(character if character.isalnum() else "_" for character in name)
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
        monitor = start_logged(
            [*ros, "monitor", "--idle-exit", "3", "--json", str(summary_file)],
            env,
            work / f"{slug}_monitor.log",
        )
        player = subprocess.run(
            [
                *ros,
                "play",
                str(dataset),
                "--frames",
                frames,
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
        monitor.wait(timeout=120)
        return json.loads(summary_file.read_text())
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--frames", default="500:1000")
    parser.add_argument("--out", type=Path, default=Path("bench/results/ros.json"))
    parser.add_argument("--only", choices=("ros", "ros2"), help="Run one ROS version only.")
    args = parser.parse_args()
    console = Console(width=160)
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-ros-"))
    database = work / "map.db"
    build_database(open_dataset(args.dataset), database, selection=FrameSelection(0, 500))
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
        for name, configuration in CONFIGURATIONS.items():
            if args.only and configuration[0] != args.only:
                continue
            console.print(f"running {name} ...")
            results[name] = run_configuration(
                name, configuration, database, args.dataset, args.frames, env, work
            )
    finally:
        stop(roscore)
    frames = len(FrameSelection.parse(args.frames).indices(len(open_dataset(args.dataset))))
    table = Table(
        title=f"play {args.frames} at rate 1.0 -> localize ({frames} frames, one machine)"
    )
    for column in (
        "front-end, backend",
        "answered",
        "not answered (dropped)",
        "stamp -> answer p50 / p95 / max (ms)",
        "in the node p50 / p95 (ms)",
        "partial",
        "retries",
    ):
        table.add_column(column, justify="right")
    for name, summary in results.items():
        latency, node = summary["stamp_to_answer_ms"], summary["node_latency_ms"]
        answered = sum(
            count for status, count in summary["statuses"].items() if status != "dropped"
        )
        # Not answered: dropped by the node, or lost before it (best-effort DDS transport).
        missing = frames - answered
        summary["not_answered"] = missing
        table.add_row(
            name,
            str(answered),
            f"{missing} ({missing / frames:.1%}); node counted {summary['dropped']}",
            f"{latency['p50']:.1f} / {latency['p95']:.1f} / {latency['max']:.1f}",
            f"{node['p50']:.1f} / {node['p95']:.1f}",
            str(summary["partial"]),
            str(summary["retries"]),
        )
    console.print(table)
    write_json(
        args.out,
        {
            "benchmark": "ros",
            **provenance("ros-rclpy", "ros-rmw-fastrtps-cpp", "rospy"),
            "frames": args.frames,
            "results": results,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
