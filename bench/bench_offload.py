"""The paper's experiment: a robot-class CPU that keeps up only because it offloads.

The robot is emulated for real (``scripts/emulate_robot.sh``): its process runs under a CPU
budget (a cgroup quota: 100 %, 50 %, 25 % of one core) behind a WiFi-like link (30 Mbit/s,
3 +- 1 ms, 0.1 % loss, both ways) to a cloud of two Ray nodes. The camera (reading and decoding
the dataset) is a process of its own outside the budget (``cloudvslam camera``), so the robot
pays only for what it computes. Rows, on the 7-Scenes split at rate 1.0 (30 Hz):

- robot only, full resolution: ``localize --backend inline`` in the budget;
- robot only, downscaled: the same with ORB on the image downscaled 0.5 and the map built at
  that scale (the authors' earlier remedy);
- offloaded, features on the robot: ORB in the budget, the features sent to ``cloudvslam
  serve`` (the master in the cloud, searching on 1, 2, 4, 9 Ray workers);
- offloaded images: the robot JPEG-encodes (quality 90) and sends the image; ORB, search and
  pose run in the cloud.

Per row: frames/s, dropped, end-to-end latency (camera release to result back on the robot),
within (5 cm, 5 deg) and (10 cm, 10 deg) of ALL queries (a dropped frame is a failure), robot
CPU per frame (the robot process's own CPU while frames ran, and its cgroup's), bytes per frame
each way on the link. The reference is the unconstrained inline run: every frame (offline) and
in real time with no budget and no link.

Every row uses the RGB pose (``--pose pnp``, the default of ``--pose`` here): the paper's robot
has a colour camera, and ``cloudvslam camera`` delivers colour frames only. (Offloading an RGB-D
pose costs the link the depth too: per keypoint, 8 bytes, with ``--extract-on robot``; the
lossless depth image, about 0.6 MB, with ``--extract-on cloud``.)

Then the paper's exhaustive search (``--retrieval never``) at the smallest budget, and a fleet:
robots at 10 Hz each served at once, against the number of cloud workers.

    python -m bench.bench_offload --out bench/results/offload.json   # root, cgroup v1

Everything shares this machine's 2 cores: the cloud, the camera, the link's delay daemon (where
the kernel lacks netem) and the robot. The JSON records the commit and every command.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table
from testing.processes import stop_group
from testing.ray_cluster import LoopbackCluster

from bench.common import DEFAULT_WORK, building_inputs, provenance, write_json
from cloudvslam.emulation import EmulationSettings, RobotEmulation

REPOSITORY = Path(__file__).resolve().parents[1]
SEVEN_SCENES = Path(
    os.environ.get(
        "CLOUDVSLAM_7SCENES", REPOSITORY.parent / "shared" / "datasets" / "7scenes_redkitchen"
    )
)
CLI = [sys.executable, "-m", "cloudvslam.cli"]
SERVE_PORT = 7447
START_TIMEOUT_S = 300.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/offload.json"))
    parser.add_argument("--plot", type=Path, default=None, help="PNG (default: beside --out)")
    parser.add_argument("--dataset", type=Path, default=SEVEN_SCENES)
    parser.add_argument("--map-frames", default="0:500")
    parser.add_argument("--frames", default="500:800", help="the queries")
    parser.add_argument("--budgets", type=float, nargs="+", default=[1.0, 0.5, 0.25])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 9])
    parser.add_argument("--fleet-robots", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--fleet-workers", type=int, nargs="+", default=[2, 9])
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK)
    parser.add_argument("--pose", default="pnp", help="the pose of every row (see above)")
    parser.add_argument(
        "--from-json",
        type=Path,
        default=None,
        help="measure nothing: the table, targets and plot again from a report this wrote",
    )
    parser.add_argument("--skip", nargs="*", default=[], help="sections: paper, building, fleet")
    parser.add_argument(
        "--building-size", type=int, default=54, help="synthetic building (54: ~20,000 landmarks)"
    )
    parser.add_argument("--building-frames", type=int, default=300, help="queries at 30 Hz")
    args = parser.parse_args()
    if args.from_json is not None:
        report = json.loads(args.from_json.read_text())
        report["targets"] = targets(report, min(row["budget"] for row in report["rows"]))
        console = Console(width=170)
        print_rows(report, console)
        write_json(args.from_json, report)
        plot = args.plot or args.from_json.with_suffix(".png")
        plot_rows(report, plot)
        console.print(f"rewrote {args.from_json} (targets) and {plot}; measured nothing")
        return
    if os.geteuid() != 0:
        sys.exit("bench_offload emulates a robot with cgroups and namespaces: run it as root")
    console = Console(width=170)
    args.work.mkdir(parents=True, exist_ok=True)
    report: dict = {"benchmark": "offload", **provenance("ray"), "arguments": _jsonable(args)}
    maps = build_maps(args, console)
    report["maps"] = {name: str(path) for name, path in maps.items()}
    report["reference"] = reference_rows(args, maps, console)
    rows: list[dict] = []
    settings = EmulationSettings(prefix="cvb")
    with RobotEmulation(settings) as emulation:
        report["link"] = emulation.status()["link"]
        cloud = [str(emulation.script), "run", "--prefix", settings.prefix, "cloud", "--"]
        # 2 GB object stores: the 20,000-landmark building map is about 1 GB.
        with LoopbackCluster(command_prefix=cloud, object_store_bytes=2 * 1024**3) as cluster:
            cluster.start(num_cpus=1, resources={"head": 1})
            cluster.add_node(num_cpus=1)
            os.environ.update(cluster.client_env())
            report["rows"] = rows  # written after each section: a late failure keeps the rest
            rows += robot_only_rows(args, maps, emulation, console)
            write_json(args.out, report)
            for workers in args.workers:
                with serving(cluster, emulation, maps["full"], workers, args) as address:
                    for budget in args.budgets:
                        set_budget(emulation, budget)
                        for extract_on in ("robot", "cloud"):
                            rows.append(
                                run_row(
                                    args,
                                    emulation,
                                    f"offloaded, {'features' if extract_on == 'robot' else 'JPEG'}",
                                    budget,
                                    [
                                        "--backend",
                                        "remote",
                                        "--address",
                                        address,
                                        "--extract-on",
                                        extract_on,
                                    ],
                                    console,
                                    workers=workers,
                                )
                            )
                write_json(args.out, report)
            if "paper" not in args.skip:
                rows += paper_rows(args, maps, emulation, cluster, console)
                write_json(args.out, report)
            if "building" not in args.skip:
                rows += building_rows(args, emulation, cluster, console)
                write_json(args.out, report)
            if "fleet" not in args.skip:
                report["fleet"] = fleet_rows(args, maps, emulation, cluster, console)
    report["targets"] = targets(report, min(args.budgets))
    print_rows(report, console)
    write_json(args.out, report)
    plot = args.plot or args.out.with_suffix(".png")
    plot_rows(report, plot)
    console.print(f"wrote {args.out} and {plot}")


# ---- inputs --------------------------------------------------------------------------------


def build_maps(args, console) -> dict[str, Path]:
    """The map at full resolution and at half (ORB on the image downscaled 0.5)."""
    maps = {"full": args.work / "map.db", "half": args.work / "map-half.db"}
    for name, path in maps.items():
        if path.is_file():
            continue
        extra = ["--downscale", "0.5"] if name == "half" else []
        _run(
            [
                *CLI,
                "build-db",
                str(args.dataset),
                "--frames",
                args.map_frames,
                "--out",
                str(path),
                *extra,
            ]
        )
        console.print(f"built {path}")
    return maps


def reference_rows(args, maps, console) -> dict:
    """Unconstrained inline: every frame, and real time on the whole machine."""
    rows = {}
    for name, extra in (("offline", []), ("realtime", ["--realtime"])):
        out = args.work / f"reference-{name}"
        shutil.rmtree(out, ignore_errors=True)
        _run(
            [
                *CLI,
                "localize",
                str(args.dataset),
                "--db",
                str(maps["full"]),
                "--frames",
                args.frames,
                "--out",
                str(out),
                "--pose",
                args.pose,
                *extra,
            ]
        )
        rows[name] = summary_of(out)
        console.print(f"reference {name}: {rows[name]['within_10cm_10deg']:.1%} within 10 cm")
    return rows


# ---- the rows ------------------------------------------------------------------------------


def set_budget(emulation: RobotEmulation, budget: float) -> None:
    emulation.settings = EmulationSettings(**{**vars(emulation.settings), "budget": budget})
    emulation.up()  # updates the quota in place


def robot_only_rows(args, maps, emulation, console) -> list[dict]:
    rows = []
    for budget in args.budgets:
        set_budget(emulation, budget)
        for name, database in (
            ("robot only", maps["full"]),
            ("robot only, downscaled 0.5", maps["half"]),
        ):
            rows.append(run_row(args, emulation, name, budget, ["--db", str(database)], console))
    return rows


def paper_rows(args, maps, emulation, cluster, console) -> list[dict]:
    """The paper's exhaustive neighbourhood search (no retrieval), robot only and offloaded."""
    exhaustive = ["--retrieval", "never"]
    return robot_and_cloud_rows(
        args, emulation, cluster, console, maps["full"], "exhaustive search", exhaustive
    )


def building_rows(args, emulation, cluster, console) -> list[dict]:
    """The synthetic building, where the search itself is heavy: robot only and offloaded."""
    database, queries = building_inputs(
        args.work, args.building_size, args.building_frames, console
    )
    row_args = argparse.Namespace(**{**vars(args), "dataset": queries, "frames": "0:"})
    return robot_and_cloud_rows(row_args, emulation, cluster, console, database, "building", [])


def robot_and_cloud_rows(args, emulation, cluster, console, database, name, extra) -> list[dict]:
    """At the smallest budget: robot only, and images offloaded to 2 and 9 cloud workers."""
    budget = min(args.budgets)
    set_budget(emulation, budget)
    rows = [
        run_row(
            args, emulation, f"robot only, {name}", budget, ["--db", str(database), *extra], console
        )
    ]
    for workers in (2, 9):
        with serving(cluster, emulation, database, workers, args, extra) as address:
            remote = ["--backend", "remote", "--address", address, "--extract-on", "cloud"]
            rows.append(
                run_row(
                    args, emulation, f"offloaded JPEG, {name}", budget, remote, console, workers
                )
            )
    return rows


def run_row(args, emulation, mode, budget, options, console, workers=None) -> dict:
    """One row: a camera process and the robot process, at rate 1.0 through the budget."""
    label = f"{mode} @{budget:g}" + (f" w{workers}" if workers else "")
    out = args.work / "runs" / label.replace(" ", "_").replace(",", "").replace("@", "b")
    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    socket_path = Path(tempfile.gettempdir()) / f"cvb-camera-{os.getpid()}.sock"
    camera = subprocess.Popen(
        emulation.command(
            "camera",
            [
                *CLI,
                "camera",
                str(args.dataset),
                "--frames",
                args.frames,
                "--socket",
                str(socket_path),
                "--wait",
                str(START_TIMEOUT_S),
            ],
        ),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    link_before, cpu_before = emulation.link_counters(), emulation.robot_cpu_seconds()
    throttled_before = emulation.throttling()
    robot = [
        *CLI,
        "localize",
        str(args.dataset),
        "--frames",
        args.frames,
        "--out",
        str(out),
        "--camera",
        str(socket_path),
        "--pose",
        args.pose,
        *options,
    ]
    try:
        _run(emulation.command("robot", robot))
    finally:
        _stop(camera)
    link, cpu = emulation.link_counters(), emulation.robot_cpu_seconds()
    throttled = emulation.throttling()
    row = summary_of(out)
    processed = max(1, row["processed"])
    row.update(
        mode=mode,
        budget=budget,
        workers=workers,
        command=robot,
        robot_cgroup_cpu_s=cpu - cpu_before,
        throttled_periods=throttled.throttled_periods - throttled_before.throttled_periods,
        up_bytes_per_frame=(link.robot_to_cloud.bytes - link_before.robot_to_cloud.bytes)
        / processed,
        down_bytes_per_frame=(link.cloud_to_robot.bytes - link_before.cloud_to_robot.bytes)
        / processed,
    )
    console.print(
        f"{label}: {row['throughput_hz']:.1f} frames/s, {row['dropped_share']:.1%} dropped, "
        f"{row['within_10cm_10deg']:.1%} within 10 cm, robot {row['robot_cpu_ms_per_frame']:.1f} "
        f"ms CPU/frame"
    )
    return row


@contextlib.contextmanager
def serving(cluster, emulation, database, workers, args, extra=()):
    """``cloudvslam serve`` in the cloud namespace, on the Ray cluster, until the block ends."""
    address = f"{emulation.cloud_address}:{SERVE_PORT}"
    log = args.work / f"serve-w{workers}.log"
    command = [
        *CLI,
        "serve",
        "--db",
        str(database),
        "--listen",
        address,
        "--insecure",  # the emulated link is a closed network of this machine's namespaces
        *_on_the_cluster(cluster, workers, args),
    ]
    with open(log, "w") as output:
        process = subprocess.Popen(
            emulation.command("cloud", [*command, *extra]),
            stdout=output,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        give_up = time.monotonic() + START_TIMEOUT_S
        while "ready:" not in log.read_text():
            if process.poll() is not None or time.monotonic() > give_up:
                raise RuntimeError(f"serve did not start: {log.read_text()[-2000:]}")
            time.sleep(0.2)
        yield address
    finally:
        _stop(process)


def fleet_rows(args, maps, emulation, cluster, console) -> list[dict]:
    """Robots at 10 Hz each (every third frame of the 30 Hz queries), served at once by one
    cluster: how many keep at most 10 % dropped each, against the number of workers. The
    fleet's masters run beside the cluster, in the cloud namespace (no robot budget)."""
    rows = []
    for workers in args.fleet_workers:
        for robots in args.fleet_robots:
            robots_file = args.work / f"robots-{robots}.toml"
            start, stop = (int(part) for part in args.frames.split(":")[:2])
            entries = []
            for number in range(robots):
                scale = 0.5 if number % 2 else 1.0  # every other robot has the small camera
                entries.append(
                    f'[[robot]]\nname = "robot{number}"\ndataset = "{args.dataset}"\n'
                    f'frames = "{start}:{stop}:3"\nscale = {scale}\n'
                )
            robots_file.write_text("\n".join(entries))
            out = args.work / f"fleet-w{workers}-r{robots}"
            shutil.rmtree(out, ignore_errors=True)
            _run(
                emulation.command(
                    "cloud",
                    [
                        *CLI,
                        "fleet",
                        "--robots",
                        str(robots_file),
                        "--db",
                        str(maps["full"]),
                        "--out",
                        str(out),
                        *_on_the_cluster(cluster, workers, args),
                    ],
                )
            )
            per_robot = [summary_of(out / f"robot{number}") for number in range(robots)]
            served = sum(row["dropped_share"] <= 0.10 for row in per_robot)
            rows.append(
                {
                    "workers": workers,
                    "robots": robots,
                    "served_at_10hz": served,
                    "per_robot": per_robot,
                }
            )
            console.print(
                f"fleet w{workers} r{robots}: {served} served, dropped "
                + ", ".join(f"{row['dropped_share']:.0%}" for row in per_robot)
            )
    return rows


# ---- results -------------------------------------------------------------------------------


def summary_of(folder: Path) -> dict:
    metrics = json.loads((folder / "metrics.json").read_text())
    evaluation, run = metrics["evaluation"], metrics["run"]
    return {
        "queries": evaluation["queries"],
        "processed": run.get("processed", evaluation["queries"] - evaluation["dropped"]),
        "throughput_hz": evaluation["throughput_hz"],
        "dropped_share": evaluation["dropped_share"],
        "end_to_end_ms": evaluation["end_to_end_ms"],
        "within_5cm_5deg": evaluation["success_of_queries"]["5cm_5deg"],
        "within_10cm_10deg": evaluation["success_of_queries"]["10cm_10deg"],
        "robot_cpu_ms_per_frame": run.get("cpu_ms_per_processed_frame"),
    }


def targets(report: dict, budget: float) -> dict:
    rows = [row for row in report["rows"] if row["budget"] == budget]
    robot_only = next(row for row in rows if row["mode"] == "robot only")
    # The targets are the 7-Scenes split's (the rows of the reference): not the exhaustive
    # search's, nor the synthetic building's (another scene, another robot-only row).
    offloaded = [row for row in rows if row["mode"] in ("offloaded, features", "offloaded, JPEG")]
    best = max(offloaded, key=lambda row: (row["throughput_hz"], row["within_10cm_10deg"]))
    reference = report["reference"]["realtime"]["within_10cm_10deg"]
    return {
        "budget": budget,
        "best_offloaded": f"{best['mode']}, {best['workers']} workers",
        "throughput_ratio": best["throughput_hz"] / max(robot_only["throughput_hz"], 1e-9),
        "throughput_ratio_target": 3.0,
        "dropped_share": best["dropped_share"],
        "dropped_target": 0.10,
        "accuracy_points_vs_realtime_reference": 100 * (best["within_10cm_10deg"] - reference),
        "accuracy_points_vs_offline_reference": 100
        * (best["within_10cm_10deg"] - report["reference"]["offline"]["within_10cm_10deg"]),
        "accuracy_target_points": -1.0,
    }


def print_rows(report: dict, console) -> None:
    table = Table(
        title="robot versus cloud: 7-Scenes at 30 Hz, robot under a CPU budget and a WiFi-like link"
    )
    columns = (
        "mode",
        "budget",
        "workers",
        "frames/s",
        "dropped",
        "e2e p50 / p95 ms",
        "within 5 cm",
        "within 10 cm",
        "robot ms CPU/frame",
        "up kB/frame",
        "down kB/frame",
    )
    for column in columns:
        table.add_column(column, justify="right")
    for name, row in report["reference"].items():
        table.add_row(f"reference inline, {name}", "-", "-", *_cells(row), "-", "-")
    for row in report["rows"]:
        table.add_row(
            row["mode"],
            f"{row['budget']:.0%}",
            str(row["workers"] or "-"),
            *_cells(row),
            f"{row['up_bytes_per_frame'] / 1e3:.1f}",
            f"{row['down_bytes_per_frame'] / 1e3:.1f}",
        )
    console.print(table)
    goal = report["targets"]
    console.print(
        f"at {goal['budget']:.0%} of a core: best offloaded ({goal['best_offloaded']}) "
        f"{goal['throughput_ratio']:.1f}x robot-only throughput (target 3x), "
        f"{goal['dropped_share']:.1%} dropped (target <= 10 %), "
        f"{goal['accuracy_points_vs_realtime_reference']:+.1f} points within 10 cm against the "
        f"unconstrained real-time inline run ({goal['accuracy_points_vs_offline_reference']:+.1f} "
        "against every frame offline; target >= -1)"
    )
    if report.get("fleet"):
        fleet = Table(title="fleet: robots at 10 Hz each, served at once (<= 10 % dropped each)")
        for column in (
            "workers",
            "robots",
            "served",
            "dropped per robot",
            "within 10 cm per robot",
        ):
            fleet.add_column(column, justify="right")
        for row in report["fleet"]:
            fleet.add_row(
                str(row["workers"]),
                str(row["robots"]),
                str(row["served_at_10hz"]),
                ", ".join(f"{r['dropped_share']:.0%}" for r in row["per_robot"]),
                ", ".join(f"{r['within_10cm_10deg']:.0%}" for r in row["per_robot"]),
            )
        console.print(fleet)


def _cells(row: dict) -> list[str]:
    latency = row["end_to_end_ms"]
    cpu = row.get("robot_cpu_ms_per_frame")
    return [
        f"{row['throughput_hz']:.1f}",
        f"{row['dropped_share']:.1%}",
        f"{latency['p50']:.0f} / {latency['p95']:.0f}" if latency.get("p50") is not None else "-",
        f"{row['within_5cm_5deg']:.1%}",
        f"{row['within_10cm_10deg']:.1%}",
        "-" if cpu is None else f"{cpu:.1f}",
    ]


def plot_rows(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (throughput_axes, accuracy_axes) = plt.subplots(1, 2, figsize=(13, 5), dpi=110)
    modes = {}
    for row in report["rows"]:
        if "exhaustive" in row["mode"] or "building" in row["mode"]:
            continue  # the 7-Scenes split only: other searches and scenes are in the table
        key = row["mode"] + (f", {row['workers']} workers" if row["workers"] else "")
        modes.setdefault(key, []).append(row)
    for key, rows in modes.items():
        rows = sorted(rows, key=lambda row: row["budget"])
        budgets = [100 * row["budget"] for row in rows]
        style = "-o" if key.startswith("robot") else "--s"
        throughput_axes.plot(budgets, [row["throughput_hz"] for row in rows], style, label=key)
        accuracy_axes.plot(
            budgets, [100 * row["within_10cm_10deg"] for row in rows], style, label=key
        )
    throughput_axes.axhline(30, color="0.6", linewidth=0.8)
    reference = report["reference"]["realtime"]["within_10cm_10deg"]
    accuracy_axes.axhline(100 * reference, color="0.6", linewidth=0.8, label="inline, no budget")
    throughput_axes.set(xlabel="robot CPU budget (% of one core)", ylabel="frames/s (camera 30)")
    accuracy_axes.set(
        xlabel="robot CPU budget (% of one core)", ylabel="% of queries within 10 cm, 10 deg"
    )
    throughput_axes.legend(fontsize=7)
    accuracy_axes.legend(fontsize=7)
    figure.suptitle("robot only against offloading to the cloud (7-Scenes, 30 Hz, 30 Mbit/s link)")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)


# ---- processes -----------------------------------------------------------------------------


def _on_the_cluster(cluster, workers: int, args) -> list[str]:
    """The options of a command whose search runs on the benchmark's Ray cluster."""
    return [
        "--backend",
        "ray",
        "--address",
        cluster.address,
        "--workers",
        str(workers),
        "--pose",
        args.pose,
    ]


def _run(command: list[str]) -> None:
    completed = subprocess.run(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    if completed.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed: {completed.stderr[-3000:]}")


def _stop(process: subprocess.Popen) -> None:
    stop_group(process, signal.SIGTERM, 30)


def _jsonable(args) -> dict:
    return {
        key: str(value) if isinstance(value, Path) else value for key, value in vars(args).items()
    }


if __name__ == "__main__":
    main()
