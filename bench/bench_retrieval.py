"""Whole-database relocalization on a large synthetic building: bag-of-words retrieval
against exact brute force, and the 7-Scenes split without a prior.

Part 1 (issue 5, item 1): a synthetic building (``cloudvslam synth --scene building``) of
``--size`` segments, walked once at 2 frames per second, gives one landmark per frame
(size 54: 20,203 landmarks). Query frames come from the second, offset lap. For each query,
relocalization runs as ``localize --no-prior`` does (retrieval keeps the top K landmarks of the
whole map, which are matched and verified as before), and the exact brute-force answer is
computed: every landmark matched (native kernel, 2 threads), landmarks verified in order of
decreasing match count until no unverified one can win (inliers <= matches).

Part 2 (issue 5, item 2): 7-Scenes, database 0:500, queries 500:1000 with no prior, retrieval
against brute-force whole-database search.

    python -m bench.bench_retrieval --out bench/results/retrieval.json
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from bench.common import provenance, write_json
from cloudvslam.assembly import task_settings_of
from cloudvslam.backends.inline import inline_backend
from cloudvslam.building import landmark_from_frame
from cloudvslam.config import (
    FeatureSettings,
    KeyframeSettings,
    LocalizationConfig,
    VocabularySettings,
    make_settings,
)
from cloudvslam.database import DatabaseWriter, LandmarkDatabase, LandmarkMap
from cloudvslam.datasets import FrameSelection
from cloudvslam.features import FeatureExtractor
from cloudvslam.kernels import make_kernel
from cloudvslam.localization import Localizer
from cloudvslam.matching import ratio_test
from cloudvslam.pipeline import localize_dataset
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.search.task import TaskRunner, TaskSettings
from cloudvslam.synth import SynthSettings, generate_frames, make_scene, make_trajectory
from cloudvslam.types import Candidate, QueryFeatures, SearchTask

SEVEN_SCENES = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
CHUNK = 400


def building_settings(size: int, laps: int) -> SynthSettings:
    return SynthSettings(scene="building", size=size, fps=2.0, laps=laps, seed=7)


def _render_chunk(job: tuple[int, int, int, int]) -> list:
    """Worker: render frames [start, stop) of lap 1 and turn them into landmarks."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    size, n_features, start, stop = job
    extractor = FeatureExtractor(n_features=n_features)
    landmarks = []
    for frame in generate_frames(building_settings(size, laps=1), range(start, stop)):
        landmark = landmark_from_frame(frame, frame.index, extractor, KeyframeSettings())
        if landmark is not None:
            landmarks.append(landmark)
    return landmarks


def build_building_database(
    path: Path, size: int, n_features: int, workers: int, console: Console
) -> dict:
    settings = building_settings(size, laps=1)
    frames = len(make_trajectory(settings, make_scene(settings)).world_from_cam)
    jobs = [
        (size, n_features, start, min(start + CHUNK, frames)) for start in range(0, frames, CHUNK)
    ]
    timings = {}
    started = time.perf_counter()
    features = FeatureSettings(n_features=n_features)
    with (
        DatabaseWriter(path, features, KeyframeSettings(), overwrite=True) as writer,
        Progress(console=console) as progress,
        multiprocessing.get_context("spawn").Pool(workers) as pool,
    ):
        task = progress.add_task("render + ORB + write", total=frames)
        for landmarks in pool.imap(_render_chunk, jobs):
            for landmark in landmarks:
                writer.add(landmark)
            progress.advance(task, CHUNK)
        timings["render_extract_write_s"] = time.perf_counter() - started
        indexed = time.perf_counter()
        phases: dict[str, object] = {}

        def update(phase: str, done: int, total: int) -> None:
            if phase not in phases:
                phases[phase] = progress.add_task(phase, total=total)
            progress.update(phases[phase], completed=done, total=total)

        vocabulary = writer.index(VocabularySettings(), update)
        timings["vocabulary_and_index_s"] = time.perf_counter() - indexed
    timings["total_build_s"] = time.perf_counter() - started
    timings["frames"] = frames
    timings["vocabulary_words"] = vocabulary.num_words
    timings["vocabulary_shape"] = f"k={vocabulary.branching}, L={vocabulary.depth}"
    return timings


def brute_force_best(
    runner: TaskRunner, kernel, landmark_map: LandmarkMap, query: QueryFeatures, batch=2000
):
    """The exact best candidate over every landmark, and the time it took."""
    started = time.perf_counter()
    counts = np.zeros(len(landmark_map), dtype=np.int64)
    match = runner.settings.match
    for first in range(0, len(landmark_map), batch):
        rows = np.arange(first, min(first + batch, len(landmark_map)))
        descriptors, offsets = landmark_map.gather(rows)
        knn = kernel.knn2(query.features.descriptors, descriptors, offsets)
        for segment, row in enumerate(rows):
            counts[row] = len(
                ratio_test(
                    knn.best_index[segment],
                    knn.best_distance[segment],
                    knn.second_distance[segment],
                    int(offsets[segment]),
                    match.ratio,
                    match.max_distance,
                )
            )
    order = np.argsort(-counts, kind="stable")
    best: Candidate | None = None
    verified = 0
    for start in range(0, len(order), 25):
        block = order[start : start + 25]
        if best is not None and counts[block[0]] <= best.inliers:
            break  # no unverified landmark has enough matches to win
        task = SearchTask(0, tuple(int(landmark_map.ids[row]) for row in block))
        result = runner.run(query, task)
        verified += len(block)
        for candidate in result.candidates:
            if best is None or candidate.rank_key() < best.rank_key():
                best = candidate
    return best, time.perf_counter() - started, verified


def part_one(args, console: Console) -> dict:
    work = Path(args.work or tempfile.mkdtemp(prefix="cloudvslam-building-"))
    work.mkdir(parents=True, exist_ok=True)
    database = work / f"building-{args.size}.db"
    build = {}
    if not (args.reuse and database.is_file()):
        build = build_building_database(database, args.size, args.features, args.workers, console)
    landmark_map = LandmarkMap.load(database)
    with LandmarkDatabase(database) as store:
        retriever = Retriever.from_database(store)
        extractor = FeatureExtractor.from_settings(store.feature_settings)
    file_bytes = database.stat().st_size
    index_bytes = sum(h.words.nbytes + h.counts.nbytes for h in retriever.index._histograms)
    console.print(f"database: {len(landmark_map)} landmarks, {file_bytes / 1e9:.2f} GB on disk")

    settings = building_settings(args.size, laps=2)
    lap = build.get("frames") or len(landmark_map)
    rng = np.random.default_rng(1)
    query_indices = sorted(
        rng.choice(np.arange(lap, 2 * lap), size=args.queries, replace=False).tolist()
    )
    queries = list(generate_frames(settings, query_indices))

    results = {}
    kernel = make_kernel("native", threads=2)
    reference_runner = TaskRunner(
        landmark_map,
        TaskSettings(
            candidates=25, verify=LocalizationConfig().verify.model_copy(update={"verify_top": 25})
        ),
    )
    queries = [
        QueryFeatures(
            frame.index, frame.timestamp_ns, frame.camera, extractor.extract(frame.color_bgr)
        )
        for frame in queries
    ]
    # The exhaustive answers take seconds per query: their answers (not their timings) are kept
    # beside the database for --reuse. The brute-force latency is always timed in this run, on
    # the first --timed-brute-force queries, so cached and fresh timings never mix.
    cache = work / f"brute-force-{args.size}-{args.queries}.json"
    cached = json.loads(cache.read_text()) if args.reuse and cache.is_file() else {}
    references, brute_times = [], []
    with Progress(console=console) as progress:
        task = progress.add_task("exhaustive brute force", total=len(queries))
        for position, query in enumerate(queries):
            key = str(query.frame_index)
            timed = position < args.timed_brute_force
            if key not in cached or timed:
                best, seconds, verified = brute_force_best(
                    reference_runner, kernel, landmark_map, query
                )
                cached[key] = {
                    "landmark_id": None if best is None else best.landmark_id,
                    "inliers": 0 if best is None else best.inliers,
                    "verified": verified,
                }
                if timed:
                    brute_times.append(seconds)
            entry = cached[key]
            references.append((query, entry["landmark_id"], entry["verified"]))
            progress.advance(task)
    cache.write_text(json.dumps(cached))
    for top_k in args.top_k:
        config = make_settings(
            LocalizationConfig, {"retrieval": {"mode": "always", "full_top_k": top_k}}
        )
        localizer = Localizer.from_config(
            landmark_map,
            inline_backend(landmark_map, task_settings_of(config)),
            extractor,
            config,
            retriever,
        )
        latencies, retrieval_ms, agree = [], [], 0
        localizer.localize_features(references[0][0], use_prior=False)  # warm-up
        for query, reference, _ in references:
            started = time.perf_counter()
            result = localizer.localize_features(query, use_prior=False)
            latencies.append((time.perf_counter() - started) * 1e3)  # features excluded
            retrieval_ms.append(result.timings_ms["retrieval"])
            agree += reference is not None and result.best_landmark_id == reference
        # Of every query: one brute force could not answer (or retrieval lost) is a miss.
        results[f"top_{top_k}"] = {
            "latency_ms_p50": float(np.median(latencies)),
            "latency_ms_p95": float(np.percentile(latencies, 95)),
            "retrieval_ms_p50": float(np.median(retrieval_ms)),
            "same_best_as_brute_force": agree / len(references),
            "queries": len(references),
        }
    return {
        "landmarks": len(landmark_map),
        "queries": len(queries),
        "build": build,
        "memory_per_landmark_bytes": {
            "in_memory_map": landmark_map.nbytes() / len(landmark_map),
            "bow_index": index_bytes / len(landmark_map),
            "database_file": file_bytes / len(landmark_map),
        },
        "brute_force": {
            "latency_ms_p50": 1e3 * float(np.median(brute_times)),
            "timed_queries": len(brute_times),
            "verified_mean": float(np.mean([verified for *_, verified in references])),
            "reference_found": sum(reference is not None for _, reference, _ in references),
        },
        "retrieval": results,
    }


def part_two(console: Console) -> dict:
    if not SEVEN_SCENES.is_dir():
        return {"skipped": f"{SEVEN_SCENES} not found"}
    from cloudvslam.building import build_database
    from cloudvslam.datasets import open_dataset

    work = Path(tempfile.mkdtemp(prefix="cloudvslam-7s-"))
    database = work / "map.db"
    build_database(open_dataset(SEVEN_SCENES), database, selection=FrameSelection(0, 500))
    rows = {}
    for name, retrieval in (
        ("brute force", {"mode": "never"}),
        ("retrieval top 10", {"mode": "always", "full_top_k": 10}),
    ):
        config = make_settings(LocalizationConfig, {"retrieval": retrieval})
        evaluation = localize_dataset(
            SEVEN_SCENES,
            database,
            work / name.replace(" ", "_"),
            config,
            FrameSelection(500, 1000),
            use_prior=False,
        ).evaluation
        search_ms = evaluation.stage_ms
        rows[name] = {
            "within_10cm_10deg": evaluation.success_of_queries["10cm_10deg"],
            "frames_over_1m": evaluation.frames_over_1m,
            "median_error_m": evaluation.translation_m.median,
            "latency_ms_p50": evaluation.latency_ms["p50"],
            "features_ms_p50": search_ms["features"],
            "landmarks_searched_mean": evaluation.landmarks_searched_mean,
        }
        console.print(f"7-Scenes --no-prior, {name}: done")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=54, help="building size (54: 20,203 landmarks)")
    parser.add_argument("--features", type=int, default=1000, help="ORB features per landmark")
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--top-k", type=int, nargs="+", default=[20, 50])
    parser.add_argument("--workers", type=int, default=2, help="processes rendering the building")
    parser.add_argument("--work", type=Path, default=None, help="folder for the building database")
    parser.add_argument(
        "--reuse", action="store_true", help="reuse the building database in --work"
    )
    parser.add_argument(
        "--timed-brute-force",
        type=int,
        default=10,
        help="queries whose exhaustive search is timed in this run (answers may be cached)",
    )
    parser.add_argument("--skip-7scenes", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("bench/results/retrieval.json"))
    args = parser.parse_args()
    console = Console(width=160)
    building = part_one(args, console)
    seven_scenes = {} if args.skip_7scenes else part_two(console)

    table = Table(
        title=f"whole-database relocalization, synthetic building, "
        f"{building['landmarks']} landmarks, {building['queries']} queries"
    )
    for column in (
        "method",
        "latency p50 (ms, no features)",
        "p95",
        "retrieval p50 (ms)",
        "same best landmark as brute force",
    ):
        table.add_column(column, justify="right")
    brute = building["brute_force"]
    table.add_row("exhaustive brute force", f"{brute['latency_ms_p50']:.0f}", "", "", "(reference)")
    for name, row in building["retrieval"].items():
        table.add_row(
            f"retrieval, {name.replace('_', ' ')}",
            f"{row['latency_ms_p50']:.1f}",
            f"{row['latency_ms_p95']:.1f}",
            f"{row['retrieval_ms_p50']:.1f}",
            f"{row['same_best_as_brute_force']:.1%}",
        )
    console.print(table)
    memory = building["memory_per_landmark_bytes"]
    console.print(
        f"memory per landmark: {memory['in_memory_map'] / 1e3:.1f} kB in memory, "
        f"{memory['bow_index'] / 1e3:.1f} kB bag-of-words, {memory['database_file'] / 1e3:.1f} kB "
        f"on disk; build: {building['build']}"
    )
    if seven_scenes and "skipped" not in seven_scenes:
        table = Table(title="7-Scenes redkitchen, queries 500:1000, --no-prior")
        for column in (
            "search",
            "within 10 cm, 10 deg",
            "> 1 m",
            "median error",
            "latency p50 (ms)",
            "of it features",
            "landmarks/frame",
        ):
            table.add_column(column, justify="right")
        for name, row in seven_scenes.items():
            table.add_row(
                name,
                f"{row['within_10cm_10deg']:.1%}",
                str(row["frames_over_1m"]),
                f"{row['median_error_m'] * 100:.1f} cm",
                f"{row['latency_ms_p50']:.1f}",
                f"{row['features_ms_p50']:.1f}",
                f"{row['landmarks_searched_mean']:.1f}",
            )
        console.print(table)
    write_json(
        args.out,
        {
            "benchmark": "retrieval",
            **provenance(),
            "arguments": {k: str(v) for k, v in vars(args).items()},
            "building": building,
            "seven_scenes_no_prior": seven_scenes,
        },
    )
    console.print(f"JSON written to {args.out}")


if __name__ == "__main__":
    main()
