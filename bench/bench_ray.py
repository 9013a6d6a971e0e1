"""The Ray backend on a two-node loopback cluster: fan-out cost against the process backend,
full-database search with 1, 2, 4 and 9 workers, bytes per frame of the robot/cloud split,
and a sizing model (how many nodes a database size and frame rate need).

1. Fan-out: 9 tasks of one tiny landmark each (100 descriptors against a 500-descriptor
   query: microseconds of compute), so a round's wall time is the backend's own cost. The
   process backend (9 processes) and the ray backend (9 actors over 2 nodes) run the same
   rounds in this one run; each round of the ray backend is a new frame (its query is put into
   the object store), and a second round of the same frame shows the cost without that put.
2. Full database: a generated map of 10,000 landmarks x 1000 descriptors (descriptors are
   noisy copies of 4096 "visual words", so distances look like ORB's; the query is a noisy
   copy of one landmark, so verification runs too), shipped once through the object store;
   one round searches all of it, split into the localizer's 9 parts, with 1, 2, 4 and 9
   workers. The machine has 2 cores, so the speedup saturates at 2 (or below, when the two
   vCPUs share a core); the model below says what more cores would give.
3. Robot/cloud split: serialized bytes per frame of what leaves the robot (features, or the
   image as JPEG, PNG or raw pixels) on 7-Scenes frames, and the extraction latency there and
   on the cluster.

Warm-up rounds first, then ``--repeats`` (``--rounds`` for the fan-out) timed ones; medians.

    python -m bench.bench_ray --out bench/results/ray.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table
from testing.ray_cluster import LoopbackCluster

from bench.common import provenance
from cloudvslam.assembly import task_settings_of
from cloudvslam.backends import SearchBackend
from cloudvslam.backends.inline import inline_backend
from cloudvslam.backends.process import ProcessTransport
from cloudvslam.backends.ray.runtime import NAMESPACE
from cloudvslam.backends.ray.transport import RayTransport
from cloudvslam.backends.ray.wire_stats import wire_bytes
from cloudvslam.config import FeatureSettings, LocalizationConfig
from cloudvslam.database import LandmarkMap
from cloudvslam.features import FeatureExtractor
from cloudvslam.image_codec import encode_image
from cloudvslam.search.planner import split
from cloudvslam.types import Camera, Features, Landmark, QueryFeatures, SearchTask

CAMERA = Camera(640, 480, 525.0, 525.0, 319.5, 239.5)
SEVEN_SCENES = Path(
    os.environ.get(
        "CLOUDVSLAM_7SCENES",
        Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "7scenes_redkitchen",
    )
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench/results/ray.json"))
    parser.add_argument("--rounds", type=int, default=200, help="timed fan-out rounds")
    parser.add_argument("--repeats", type=int, default=3, help="timed full-database rounds")
    parser.add_argument("--landmarks", type=int, default=10_000)
    parser.add_argument("--descriptors", type=int, default=1000, help="per landmark")
    parser.add_argument("--query", type=int, default=1000, help="query descriptors")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 9])
    parser.add_argument("--cores-per-node", type=int, default=8, help="for the sizing model")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    console = Console(width=140)
    settings = task_settings_of(LocalizationConfig())
    report: dict = {
        "benchmark": "ray_backend",
        **provenance("ray"),
        "statistic": "median",
        "seed": args.seed,
    }
    map_bytes = (args.landmarks * args.descriptors * (32 + 8 + 12)) * 1.2
    with LoopbackCluster(object_store_bytes=int(max(512 * 2**20, map_bytes))) as cluster:
        cluster.start(num_cpus=1, resources={"head": 1})
        cluster.add_node(num_cpus=1)
        os.environ.update(cluster.client_env())
        report["cluster"] = {
            "nodes": [{"ip": node.ip, "num_cpus": node.num_cpus} for node in cluster.nodes],
            "object_store_bytes_per_node": cluster.object_store_bytes,
        }
        fanout, split_report = bench_fanout(cluster, settings, args, console)
        report["fanout"] = fanout
        report["robot_cloud_split"] = split_report
        report["full_database"] = bench_full_database(cluster, settings, args, console)
    report["sizing_model"] = sizing_model(report, args, console)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    console.print(f"wrote {args.out}")


# ---- 1. fan-out ----------------------------------------------------------------------------


def tiny_map(seed: int) -> LandmarkMap:
    rng = np.random.default_rng(seed)
    landmarks = [
        Landmark(
            index,
            index,
            np.eye(4),
            CAMERA,
            Features(
                rng.uniform(0, 600, (100, 2)).astype(np.float32),
                rng.integers(0, 256, (100, 32), dtype=np.uint8),
            ),
        )
        for index in range(9)
    ]
    return LandmarkMap.from_landmarks(landmarks)


def random_query(rng: np.random.Generator, rows: int, index: int = 0) -> QueryFeatures:
    return QueryFeatures(
        index,
        index,
        CAMERA,
        Features(
            rng.uniform(0, 600, (rows, 2)).astype(np.float32),
            rng.integers(0, 256, (rows, 32), dtype=np.uint8),
        ),
    )


def ray_backend(cluster, settings, workers, landmark_map, **options) -> SearchBackend:
    transport = RayTransport(
        "in-memory", settings, workers, cluster.address, landmark_map=landmark_map, **options
    )
    return SearchBackend(transport, networked=True)


def time_rounds(backend, queries, tasks, repeat_same_frame: bool) -> dict:
    """Per-round wall time and wall time minus the slowest task's compute (the overhead)."""
    walls, overheads, second = [], [], []
    for query in queries:
        started = time.perf_counter()
        answer = backend.search(query, tasks)
        wall = (time.perf_counter() - started) * 1e3
        compute = max(
            (result.matching_ms + result.verification_ms for result in answer.results), default=0
        )
        walls.append(wall)
        overheads.append(wall - compute)
        if repeat_same_frame:
            started = time.perf_counter()
            backend.search(query, tasks)
            second.append((time.perf_counter() - started) * 1e3)
    summary = {
        "rounds": len(walls),
        "wall_ms_median": statistics.median(walls),
        "wall_ms_p95": float(np.percentile(walls, 95)),
        "overhead_ms_median": statistics.median(overheads),
    }
    if second:
        summary["same_frame_wall_ms_median"] = statistics.median(second)
    return summary


def bench_fanout(cluster, settings, args, console) -> tuple[dict, dict]:
    landmark_map = tiny_map(args.seed)
    tasks = [SearchTask(part, (int(landmark_map.ids[part]),)) for part in range(9)]
    empty = [SearchTask(part, ()) for part in range(9)]  # no landmark: the round's cost alone
    rng = np.random.default_rng(args.seed)
    warmup = [random_query(rng, 500, index) for index in range(20)]
    timed = [random_query(rng, 500, index) for index in range(args.rounds)]
    results: dict = {"tasks": 9, "landmark_descriptors": 100, "query_descriptors": 500}

    def measure(name: str, backend: SearchBackend, repeat_same_frame: bool) -> None:
        backend.warm_up(landmark_map)
        time_rounds(backend, warmup, tasks, False)
        results[name] = time_rounds(backend, timed, tasks, repeat_same_frame)
        results[name]["empty_tasks"] = time_rounds(backend, timed, empty, False)

    measure("inline", inline_backend(landmark_map, settings), False)
    process = SearchBackend(ProcessTransport(landmark_map, settings, 9))
    try:
        measure("process", process, True)
    finally:
        process.close()
    # The same 9 workers all on the head node: what the second node's hop costs.
    one_node = ray_backend(cluster, settings, 9, landmark_map, node_resource="head")
    try:
        measure("ray_one_node", one_node, True)
    finally:
        one_node.close()
    two_nodes = ray_backend(cluster, settings, 9, landmark_map)
    try:
        nodes = sorted({worker["node"] for worker in two_nodes.describe()["workers"]})
        measure("ray", two_nodes, True)
        results["ray"]["nodes"] = nodes
    finally:
        two_nodes.close()
    results["ray_over_process_overhead"] = (
        results["ray"]["overhead_ms_median"] / results["process"]["overhead_ms_median"]
    )

    table = Table(title="fan-out of a 9-part round (same rounds, same run)")
    columns = (
        "backend",
        "tiny tasks: round ms p50",
        "p95",
        "overhead ms",
        "same frame again",
        "empty tasks: round ms p50",
        "p95",
    )
    for column in columns:
        table.add_column(column, justify="right")
    names = {
        "inline": "inline",
        "process": "process (9)",
        "ray_one_node": "ray (9, 1 node)",
        "ray": "ray (9, 2 nodes)",
    }
    for name, label in names.items():
        entry = results[name]
        again = entry.get("same_frame_wall_ms_median")
        table.add_row(
            label,
            f"{entry['wall_ms_median']:.2f}",
            f"{entry['wall_ms_p95']:.2f}",
            f"{entry['overhead_ms_median']:.2f}",
            "-" if again is None else f"{again:.2f}",
            f"{entry['empty_tasks']['wall_ms_median']:.2f}",
            f"{entry['empty_tasks']['wall_ms_p95']:.2f}",
        )
    console.print(table)
    console.print(
        f"ray / process fan-out overhead: {results['ray_over_process_overhead']:.2f}x "
        f"(ray workers on {', '.join(nodes)})"
    )
    return results, bench_split(console)


# ---- 3. robot/cloud split ------------------------------------------------------------------


def split_frames() -> tuple[list[np.ndarray], str]:
    if (SEVEN_SCENES / "frame-000000.color.jpg").is_file():
        from cloudvslam.datasets import open_dataset

        dataset = open_dataset(SEVEN_SCENES)
        indices = range(500, 1000, 17)
        return [dataset.load_frame(i, with_depth=False).color_bgr for i in indices], str(
            SEVEN_SCENES
        )
    from cloudvslam.synth import SynthSettings, synthesize

    folder = Path(tempfile.mkdtemp(prefix="bench-ray-"))
    synthesize(folder / "scene", SynthSettings(scene="room", laps=1, lap_seconds=3.0))
    from cloudvslam.datasets import open_dataset

    dataset = open_dataset(folder / "scene")
    return [dataset.load_frame(i, with_depth=False).color_bgr for i in range(0, 60, 2)], "synth"


def bench_split(console) -> dict:
    """What the robot computes and sends per frame for each split: ORB and the features, or
    the image encoded (the master in the cloud then decodes and runs ORB)."""
    images, source = split_frames()
    extractor = FeatureExtractor.from_settings(FeatureSettings())
    local_ms, feature_bytes = [], []
    for index, image in enumerate(images):
        started = time.perf_counter()
        features = extractor.extract(image)
        local_ms.append((time.perf_counter() - started) * 1e3)
        feature_bytes.append(wire_bytes(QueryFeatures(index, index, CAMERA, features)))
    report: dict = {
        "frames": len(images),
        "source": source,
        "image_shape": list(images[0].shape),
        "robot": {
            "sends": "keypoints + descriptors",
            "bytes_per_frame": statistics.mean(feature_bytes),
            "robot_ms_median": statistics.median(local_ms),
        },
    }
    for codec in ("jpeg", "png", "raw"):
        sizes, encode_ms = [], []
        for image in images:
            started = time.perf_counter()
            encoded = encode_image(image, codec)
            encode_ms.append((time.perf_counter() - started) * 1e3)
            sizes.append(encoded.nbytes)
        report[f"cloud_{codec}"] = {
            "sends": f"the image, {codec}" + (" quality 90" if codec == "jpeg" else ""),
            "bytes_per_frame": statistics.mean(sizes),
            "robot_ms_median": statistics.median(encode_ms),
        }
    table = Table(
        title=f"robot/cloud split: what the robot computes and sends per frame ({source})"
    )
    for column in ("ORB on", "sends", "bytes/frame", "vs features", "robot ms (ORB or encoding)"):
        table.add_column(column, justify="right")
    base = report["robot"]["bytes_per_frame"]
    for key in ("robot", "cloud_jpeg", "cloud_png", "cloud_raw"):
        entry = report[key]
        table.add_row(
            key.replace("_", " "),
            entry["sends"],
            f"{entry['bytes_per_frame'] / 1e3:.1f} kB",
            f"{entry['bytes_per_frame'] / base:.2f}x",
            f"{entry['robot_ms_median']:.1f}",
        )
    console.print(table)
    return report


# ---- 2. full database ----------------------------------------------------------------------


def generated_map(landmarks: int, descriptors: int, seed: int) -> LandmarkMap:
    """Noisy copies of 4096 random words (about 1 bit in 16 flipped), grouped per landmark."""
    rng = np.random.default_rng(seed)
    total = landmarks * descriptors
    words = rng.integers(0, 256, (4096, 32), dtype=np.uint8)
    block = words[rng.integers(0, len(words), total)]
    noise = rng.integers(0, 256, (total, 32), dtype=np.uint8)
    for _ in range(3):
        noise &= rng.integers(0, 256, (total, 32), dtype=np.uint8)
    block ^= noise
    del noise
    poses = np.tile(np.eye(4), (landmarks, 1, 1))
    poses[:, 0, 3] = np.arange(landmarks) * 0.1
    landmark_map = LandmarkMap(
        ids=np.arange(landmarks, dtype=np.int64),
        world_from_cam=poses,
        timestamps_ns=np.arange(landmarks, dtype=np.int64),
        camera_index=np.zeros(landmarks, dtype=np.int32),
        cameras=[CAMERA],
        offsets=np.arange(0, total + 1, descriptors, dtype=np.int64),
        keypoints_uv=rng.uniform(0, 600, (total, 2)).astype(np.float32),
        descriptors=block,
        points_world=np.full((total, 3), np.nan, np.float32),
        has_points=np.zeros(landmarks, dtype=bool),
    )
    return landmark_map


def structured_query(landmark_map: LandmarkMap, rows: int, seed: int) -> QueryFeatures:
    """A noisy view of one landmark: its descriptors with a few bits flipped, its keypoints
    moved a little (so the fundamental-matrix verification finds inliers)."""
    rng = np.random.default_rng(seed + 1)
    target = landmark_map.landmark(len(landmark_map) // 3)
    count = min(rows, len(target.features))
    descriptors = target.features.descriptors[:count].copy()
    descriptors ^= (
        rng.integers(0, 256, descriptors.shape, dtype=np.uint8)
        & rng.integers(0, 256, descriptors.shape, dtype=np.uint8)
        & rng.integers(0, 256, descriptors.shape, dtype=np.uint8)
        & rng.integers(0, 256, descriptors.shape, dtype=np.uint8)
    )
    keypoints = target.features.keypoints_uv[:count] * 0.98 + 5.0
    if count < rows:
        extra = random_query(rng, rows - count)
        descriptors = np.vstack([descriptors, extra.features.descriptors])
        keypoints = np.vstack([keypoints, extra.features.keypoints_uv])
    return QueryFeatures(0, 0, CAMERA, Features(keypoints.astype(np.float32), descriptors))


def bench_full_database(cluster, settings, args, console) -> dict:
    started = time.perf_counter()
    landmark_map = generated_map(args.landmarks, args.descriptors, args.seed)
    query = structured_query(landmark_map, args.query, args.seed)
    generate_s = time.perf_counter() - started
    tasks = split([int(i) for i in landmark_map.ids], 9)  # the localizer's full_parts
    pairs = args.query * args.landmarks * args.descriptors
    report: dict = {
        "landmarks": args.landmarks,
        "descriptors_per_landmark": args.descriptors,
        "query_descriptors": args.query,
        "pairs_per_round": pairs,
        "parts": len(tasks),
        "map_bytes": landmark_map.nbytes(),
        "generate_s": generate_s,
        "warmup_rounds": 1,
        "repeats": args.repeats,
        "runs": [],
    }
    import ray

    for workers in args.workers:
        started = time.perf_counter()
        backend = ray_backend(cluster, settings, workers, landmark_map)
        start_s = time.perf_counter() - started
        try:
            backend.search(query, tasks)  # warm-up: pages the map in on every node
            walls, compute_per_worker, matching_rates = [], [], []
            for _ in range(args.repeats):
                begun = time.perf_counter()
                answer = backend.search(query, tasks)
                walls.append(time.perf_counter() - begun)
                per_worker: dict[str, float] = {}
                for result in answer.results:
                    per_worker[result.worker] = (
                        per_worker.get(result.worker, 0.0)
                        + (result.matching_ms + result.verification_ms) / 1e3
                    )
                    if result.matching_ms > 0:
                        task_pairs = args.query * args.descriptors * result.landmarks_searched
                        matching_rates.append(task_pairs / (result.matching_ms / 1e3))
                compute_per_worker.append(max(per_worker.values()))
            best = [c for r in answer.results for c in r.candidates]
            best_id = min(best, key=lambda c: c.rank_key()).landmark_id if best else None
            stats = ray.get(
                [
                    ray.get_actor(name, namespace=NAMESPACE).stats.remote()
                    for name in backend.transport.worker_names()
                ]
            )
        finally:
            backend.close()
        wall = statistics.median(walls)
        run = {
            "workers": workers,
            "start_s": start_s,
            "latency_s_median": wall,
            "latency_s_all": walls,
            "throughput_frames_per_s": 1.0 / wall,
            "slowest_worker_compute_s_median": statistics.median(compute_per_worker),
            "fanout_and_wait_s_median": wall - statistics.median(compute_per_worker),
            "matching_pairs_per_s_per_task_median": statistics.median(matching_rates),
            "best_landmark": best_id,
            "expected_landmark": len(landmark_map) // 3,
            "nodes": sorted({entry["node_ip"] for entry in stats}),
            "memory_per_actor": [
                {"actor": entry["label"], "threads": entry["threads"], **entry["memory"]}
                for entry in stats
            ],
        }
        report["runs"].append(run)
    base = report["runs"][0]["latency_s_median"]
    for run in report["runs"]:
        run["speedup_over_1"] = base / run["latency_s_median"]

    table = Table(
        title=(
            f"full-database search: {args.landmarks} landmarks x {args.descriptors} descriptors, "
            f"{args.query}-descriptor query ({pairs:.1e} pairs), {len(tasks)} parts, 2 cores"
        )
    )
    columns = (
        "workers",
        "nodes",
        "latency s",
        "frames/s",
        "speedup",
        "slowest worker s",
        "fan-out+wait s",
        "Gpairs/s/task",
        "RSS / PSS / USS MiB per node actor",
    )
    for column in columns:
        table.add_column(column, justify="right")
    for run in report["runs"]:
        memory = run["memory_per_actor"]
        table.add_row(
            str(run["workers"]),
            str(len(run["nodes"])),
            f"{run['latency_s_median']:.2f}",
            f"{run['throughput_frames_per_s']:.2f}",
            f"{run['speedup_over_1']:.2f}",
            f"{run['slowest_worker_compute_s_median']:.2f}",
            f"{run['fanout_and_wait_s_median']:.3f}",
            f"{run['matching_pairs_per_s_per_task_median'] / 1e9:.2f}",
            " / ".join(
                f"{statistics.median(entry[key] for entry in memory) / 2**20:.0f}"
                for key in ("rss", "pss", "uss")
            ),
        )
    console.print(table)
    console.print(
        f"the map ({landmark_map.nbytes() / 2**20:.0f} MiB) sits once per node in Ray's object "
        "store; RSS counts the pages of it an actor touched, USS is what it holds alone"
    )
    return report


# ---- 4. sizing model -----------------------------------------------------------------------


def sizing_model(report: dict, args, console) -> dict:
    """time per round ~ pairs / (kernel rate x workers running at once) + fan-out per round."""
    runs = report["full_database"]["runs"]
    rate = runs[0]["matching_pairs_per_s_per_task_median"]
    fanout_s = report["fanout"]["ray"]["overhead_ms_median"] / 1e3
    cores = os.cpu_count() or 1
    parallel = max(run["latency_s_median"] for run in runs) / min(
        run["latency_s_median"] for run in runs
    )
    predicted = []
    for run in runs:
        running = min(run["workers"], cores)
        model_s = report["full_database"]["pairs_per_round"] / (rate * running) + fanout_s
        predicted.append(
            {"workers": run["workers"], "model_s": model_s, "measured_s": run["latency_s_median"]}
        )
    sizes = [1_000, 10_000, 100_000]
    rates_hz = [2.0, 10.0, 30.0]
    query = args.query
    needs = []
    for landmarks in sizes:
        for hz in rates_hz:
            pairs = query * landmarks * args.descriptors
            budget = 1.0 / hz - fanout_s  # one full search per frame, keeping up with the camera
            workers = math.inf if budget <= 0 else math.ceil(pairs / (rate * budget))
            nodes = math.inf if workers == math.inf else math.ceil(workers / args.cores_per_node)
            needs.append(
                {
                    "landmarks": landmarks,
                    "frame_rate_hz": hz,
                    "pairs": pairs,
                    "workers": workers,
                    "nodes": nodes,
                }
            )
    model = {
        "formula": (
            "T(W) = Q*L*D / (r * min(W, cores)) + f;  workers = ceil(Q*L*D / (r * (1/F - f)))"
        ),
        "kernel_pairs_per_s_per_worker": rate,
        "fanout_s_per_round": fanout_s,
        "cores_here": cores,
        "measured_parallelism_here": parallel,
        "cores_per_node": args.cores_per_node,
        "descriptors_per_landmark": args.descriptors,
        "query_descriptors": query,
        "predicted_vs_measured": predicted,
        "full_search_every_frame": needs,
        "note": (
            "a full search runs only when the neighbourhood rounds fail (relocalization) and, "
            "with retrieval on, matches only its top_k landmarks; neighbourhood rounds match a "
            "few landmarks per part, so these counts are the worst case"
        ),
    }
    table = Table(title="sizing model: T(W) = pairs / (r x min(W, cores)) + fan-out")
    for column in ("workers", "model s", "measured s"):
        table.add_column(column, justify="right")
    for entry in predicted:
        table.add_row(
            str(entry["workers"]), f"{entry['model_s']:.2f}", f"{entry['measured_s']:.2f}"
        )
    console.print(table)
    console.print(
        f"r = {rate / 1e9:.2f} Gpairs/s per worker (one core), fan-out f = {fanout_s * 1e3:.1f} ms"
        f" per round, {cores} cores here (measured parallelism {parallel:.2f}x)"
    )
    table = Table(
        title=(
            f"workers (cores) and {args.cores_per_node}-core nodes for a full search every frame "
            f"({query}-descriptor query, {args.descriptors} descriptors per landmark)"
        )
    )
    for column in ("landmarks", "frame rate", "pairs per frame", "workers", "nodes"):
        table.add_column(column, justify="right")
    for entry in needs:
        table.add_row(
            f"{entry['landmarks']:,}",
            f"{entry['frame_rate_hz']:g} Hz",
            f"{entry['pairs']:.1e}",
            str(entry["workers"]),
            str(entry["nodes"]),
        )
    console.print(table)
    return model


if __name__ == "__main__":
    main()
