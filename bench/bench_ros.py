"""ROS end to end on one machine: `ros play` of the 7-Scenes query frames at rate 1.0 into
`ros localize`, watched by `ros monitor`; publish stamp -> answer latency and drops, with the
inline backend, the process backend, and `--backend ros` with 3 worker nodes.

Database: frames 0:500 at 2 Hz; queries: frames 500:1000 at their recorded 30 Hz, stamped with
the time of publishing (`--stamp now`), so that stamp -> answer is the latency a robot sees.
Needs ROS 1 (scripts/setup_ros.sh); starts its own roscore on a free port and stops it.

    python -m bench.bench_ros --out bench/results/ros.json
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from bench.common import provenance, write_json
from cloudvslam.database import build_database
from cloudvslam.datasets import FrameSelection, open_dataset

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
ROS = [sys.executable, "-m", "cloudvslam.ros.cli"]
CONFIGURATIONS = {
    "inline": ["--backend", "inline"],
    "process, 3 workers": ["--backend", "process", "--workers", "3"],
    "ros, 3 worker nodes": ["--backend", "ros", "--workers", "3"],
}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def start(command: list[str], env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen(
        command, env=env, stdout=log.open("w"), stderr=subprocess.STDOUT, start_new_session=True
    )


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGINT)
        try:
            process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


def run_configuration(
    name: str, backend: list[str], database: Path, dataset: Path, frames: str, env: dict, work: Path
) -> dict:
    processes = []
    try:
        if "ros" in backend:
            for worker in range(3):
                processes.append(
                    start(
                        [*ROS, "worker", "--id", str(worker), "--db", str(database)],
                        env,
                        work / f"worker{worker}.log",
                    )
                )
        localizer = start(
            [*ROS, "localize", "--db", str(database), *backend], env, work / "localize.log"
        )
        processes.append(localizer)
        summary_file = work / f"{name.split(',')[0]}.json"
        monitor = start(
            [*ROS, "monitor", "--idle-exit", "3", "--json", str(summary_file)],
            env,
            work / "monitor.log",
        )
        player = subprocess.run(
            [
                *ROS,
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--frames", default="500:1000")
    parser.add_argument("--out", type=Path, default=Path("bench/results/ros.json"))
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
    }
    roscore = start(["roscore", "-p", str(port)], env, work / "roscore.log")
    results = {}
    try:
        time.sleep(3)
        for name, backend in CONFIGURATIONS.items():
            console.print(f"running {name} ...")
            results[name] = run_configuration(
                name, backend, database, args.dataset, args.frames, env, work
            )
    finally:
        stop(roscore)
    frames = len(FrameSelection.parse(args.frames).indices(len(open_dataset(args.dataset))))
    table = Table(
        title=f"ros play {args.frames} at rate 1.0 -> ros localize ({frames} frames, one machine)"
    )
    for column in (
        "backend",
        "answered",
        "dropped",
        "stamp -> answer p50 / p95 / max (ms)",
        "in the node p50 / p95 (ms)",
        "partial",
        "retries",
    ):
        table.add_column(column, justify="right")
    for name, summary in results.items():
        latency, node = summary["stamp_to_answer_ms"], summary["node_latency_ms"]
        table.add_row(
            name,
            str(sum(count for status, count in summary["statuses"].items() if status != "dropped")),
            f"{summary['dropped']} ({summary['dropped'] / frames:.1%})",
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
            **provenance(),
            "frames": args.frames,
            "results": results,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
