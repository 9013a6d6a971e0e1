"""What every benchmark records: the machine, the versions, and the JSON file it writes."""

from __future__ import annotations

import importlib.metadata
import os
import platform
import subprocess
import tempfile
from pathlib import Path

from cloudvslam import results

# Where bench_offload and bench_localization keep the maps they build (--work).
DEFAULT_WORK = Path(tempfile.gettempdir()) / "offload"


def machine() -> dict:
    """CPU model, cores, memory and Python of this machine."""
    model = ""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    memory_gib = 0.0
    meminfo = Path("/proc/meminfo")
    if meminfo.is_file():
        memory_gib = int(meminfo.read_text().split()[1]) / 2**20
    return {
        "cpu": model or platform.processor(),
        "cores": os.cpu_count(),
        "memory_gib": round(memory_gib, 1),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def versions(*packages: str) -> dict:
    found = {}
    for package in ("cloudvslam", "numpy", "opencv-python-headless", *packages):
        try:
            found[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            found[package] = None
    return found


def commit() -> dict:
    """The git commit the benchmark ran at, and whether the work tree had changes."""
    folder = Path(__file__).resolve().parents[1]

    def git(*arguments: str) -> str:
        try:
            return subprocess.run(
                ["git", *arguments], cwd=folder, capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {"commit": git("rev-parse", "HEAD") or None, "dirty": bool(git("status", "--porcelain"))}


def provenance(*packages: str) -> dict:
    """What every benchmark's JSON starts with: machine, versions, commit."""
    return {"machine": machine(), "versions": versions(*packages), "git": commit()}


def markdown(columns, rows) -> list[str]:
    """A Markdown table: its header of ``columns``, then one line per row of cells."""
    lines = ["| " + " | ".join(columns) + " |", "|" + " --- |" * len(columns)]
    return lines + ["| " + " | ".join(cells) + " |" for cells in rows]


def cell(value, spec: str) -> str:
    """A table cell: ``value`` formatted by ``spec``, ``-`` for None."""
    return "-" if value is None else format(value, spec)


def write_json(path: Path, data: dict) -> None:
    """Write a benchmark's results (numpy values and paths included), creating the folder."""
    path.parent.mkdir(parents=True, exist_ok=True)
    results.write_json(path, data)


def verified_pair(kernel, query, reference, reference_points, camera, threshold_px: float):
    """Match a query's features against one keyframe's (2-NN, ratio 0.8) and verify them by
    RANSAC PnP on the keyframe's 3D points: (matches, verification) when at least 40 inliers
    cover 8 cells of the image, else None. The keyframe-pair check of bench_bias and
    bench_calibration."""
    import numpy as np

    from cloudvslam.matching import covered_cells, ratio_test, verify_pnp

    knn = kernel.knn2(
        query.descriptors, reference.descriptors, np.array([0, len(reference)], np.int64)
    )
    matches = ratio_test(
        knn.best_index[0], knn.best_distance[0], knn.second_distance[0], 0, 0.8, 64
    )
    if len(matches) < 30:
        return None
    verified = verify_pnp(
        query.keypoints_uv, reference_points, matches, camera, threshold_px, 200, 0.999, 12
    )
    if verified.cam_from_world is None or verified.count < 40:
        return None
    inliers = query.keypoints_uv[matches.query_indices[verified.inliers]]
    if covered_cells(inliers, camera) < 8:
        return None
    return matches, verified


def building_inputs(work: Path, size: int, frames: int, console) -> tuple[Path, Path]:
    """The synthetic building's map (its first lap at 2 Hz, as bench_retrieval builds it) and
    a query sequence of ``frames`` frames of its second lap at 30 Hz, both kept in ``work``
    for later runs (the 20,000-landmark map of size 54 takes minutes to build)."""
    from bench.bench_retrieval import build_building_database
    from cloudvslam.datasets.tum import write_tum_sequence
    from cloudvslam.synth import SynthSettings, generate_frames
    from cloudvslam.synth.generate import make_scene, make_trajectory

    work.mkdir(parents=True, exist_ok=True)
    database = work / f"building-{size}.db"
    if not database.is_file():
        build_building_database(database, size, 1000, 2, console)
    queries = work / f"building-{size}-queries"
    if not (queries / "rgb.txt").is_file():
        settings = SynthSettings(scene="building", size=size, fps=30.0, laps=2, seed=7)
        start = make_trajectory(settings, make_scene(settings)).lap_start_indices[1]
        write_tum_sequence(queries, generate_frames(settings, range(start, start + frames)))
    return database, queries
