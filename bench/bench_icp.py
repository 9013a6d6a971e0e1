"""Depth ICP libraries against the mapper's former numpy alignment, on real keyframe pairs.

Issue 22 asks to measure two maintained compiled ICP libraries and move the mapper's depth
alignment (``mapping.depth_alignment.align_depth``) onto one. Each pair of depth images is
aligned from the same start (the published relative pose, moved 2.2 cm and 1.1 deg as a PnP
fit might be) by:

- ``numpy``: the projective-association point-to-plane ICP the mapper used before (its module
  is read from git at ``BASELINE_COMMIT``, so this bench keeps no second copy of it);
- ``small_gicp``: the mapper's alignment now (``align_depth``: GICP on a voxel grid, k-d tree
  pairing, a coarse then a fine correspondence distance), with the default
  ``DepthAlignmentSettings``;
- ``small_gicp plane``: small_gicp's point-to-plane ICP in one pass on the same clouds (what
  the mapper tried first: 4.84 cm keyframe ATE on 7-Scenes 0:500 against GICP's 2.02 cm);
- ``kiss-icp`` (optional, ``pip install kiss-icp``; 1.3.0 measured): its point-to-point
  registration against a voxel hash map with its robust kernel. It returns a pose and no
  Hessian, so it cannot give the information a pose-graph edge needs; it is timed for
  comparison only. Open3D (0.20.0 on PyPI, with a web-viewer stack of some 30 packages) was
  not measured: kiss-icp is the second library.

Pairs: keyframe-like steps of 7-Scenes redkitchen 0:500 (every 15th frame, near where
``--poses slam`` puts its keyframes) and of the synthetic corridor (one lap at 2 Hz, written
to a temporary folder). Reported per library: time per pair (p50, p90; after one warm-up
pair), the pose difference to the numpy answer (p50, max; pairs both accepted), and to the
published pose (p50; 7-Scenes' is KinectFusion's, the corridor's is exact). A refused pair
(``DepthFit.problem``) counts in the times.

    python -m bench.bench_icp --json bench/results/icp.json
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from bench.common import cell, provenance, write_json
from cloudvslam.datasets import open_dataset
from cloudvslam.geometry import invert_pose, pose_errors, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.mapping.depth_alignment import DepthMap, align_depth, camera_points, subsample_depth
from cloudvslam.mapping.settings import DepthAlignmentSettings

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
# The last commit whose mapper aligned depth in numpy.
BASELINE_COMMIT = "de6f8eb"
BASELINE_PATH = "src/cloudvslam/mapping/depth_alignment.py"
# Settings the numpy alignment had and the library has not (its defaults at that commit).
BASELINE_ONLY = {"max_depth_jump": 0.05, "min_normal_cosine": 0.8, "huber_scale": 2.0}
KEYFRAME_STEP = 15
KEYFRAME_FRAMES = 500
# A PnP-like error of the start: 2.2 cm and 1.1 deg (as in tests/mapping).
START_ERROR = pose_from_rt(
    rotation_from_quat_xyzw(np.array([0.006, 0.004, -0.005, 1.0])), np.array([0.015, -0.01, 0.012])
)

Aligner = Callable[[DepthMap, DepthMap, np.ndarray], np.ndarray | None]


@dataclass(frozen=True)
class DepthPair:
    scene: str
    first: int
    second: int
    reference: DepthMap
    query: DepthMap
    truth: np.ndarray  # (4, 4) published reference_from_query
    start: np.ndarray  # (4, 4) reference_from_query to start from


def simd_flags() -> list[str]:
    """The vector instruction sets this CPU reports (what the compiled libraries can use)."""
    cpuinfo = Path("/proc/cpuinfo")
    wanted = ("sse4_2", "avx", "avx2", "fma", "avx512f", "asimd", "neon")
    for line in cpuinfo.read_text().splitlines() if cpuinfo.is_file() else []:
        if line.startswith(("flags", "Features")):
            present = set(line.split(":", 1)[1].split())
            return [flag for flag in wanted if flag in present]
    return []


def baseline_module() -> types.ModuleType:
    """The numpy alignment as it was at ``BASELINE_COMMIT``, loaded from git."""
    folder = Path(__file__).resolve().parents[1]
    source = subprocess.run(
        ["git", "show", f"{BASELINE_COMMIT}:{BASELINE_PATH}"],
        cwd=folder,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    module = types.ModuleType("numpy_depth_alignment")
    sys.modules[module.__name__] = module  # dataclasses look their module up there
    exec(compile(source, f"{BASELINE_COMMIT}:{BASELINE_PATH}", "exec"), module.__dict__)
    return module


def numpy_aligner(settings: DepthAlignmentSettings) -> Aligner:
    module = baseline_module()
    old = types.SimpleNamespace(**settings.model_dump(), **BASELINE_ONLY)

    def align(reference: DepthMap, query: DepthMap, start: np.ndarray) -> np.ndarray | None:
        old_reference = module.DepthMap(reference.depth_m, reference.camera)
        old_query = module.DepthMap(query.depth_m, query.camera)
        return module.align_depth(old_reference, old_query, start, old).reference_from_query

    return align


def small_gicp_aligner(settings: DepthAlignmentSettings) -> Aligner:
    def align(reference: DepthMap, query: DepthMap, start: np.ndarray) -> np.ndarray | None:
        return align_depth(reference, query, start, settings).reference_from_query

    return align


def small_gicp_plane_aligner(settings: DepthAlignmentSettings) -> Aligner:
    import small_gicp

    def align(reference: DepthMap, query: DepthMap, start: np.ndarray) -> np.ndarray | None:
        target = small_gicp.voxelgrid_sampling(camera_points(reference, settings), settings.voxel_m)
        tree = small_gicp.KdTree(target)
        small_gicp.estimate_normals(target, tree)
        source = small_gicp.voxelgrid_sampling(camera_points(query, settings), settings.voxel_m)
        result = small_gicp.align(
            target,
            source,
            tree,
            init_T_target_source=start,
            registration_type="PLANE_ICP",
            max_correspondence_distance=settings.max_distance_m,
            max_iterations=settings.iterations,
        )
        return np.asarray(result.T_target_source)

    return align


def kiss_icp_aligner(settings: DepthAlignmentSettings) -> Aligner | None:
    try:
        from kiss_icp.mapping import VoxelHashMap
        from kiss_icp.registration import Registration
        from kiss_icp.voxelization import voxel_down_sample
    except ImportError:
        return None
    # One thread, as small_gicp and numpy run here.
    registration = Registration(settings.iterations, convergence_criterion=1e-4, max_num_threads=1)

    def align(reference: DepthMap, query: DepthMap, start: np.ndarray) -> np.ndarray | None:
        voxels = VoxelHashMap(settings.voxel_m, settings.max_depth_m, max_points_per_voxel=20)
        voxels.add_points(camera_points(reference, settings))
        points = voxel_down_sample(camera_points(query, settings), settings.voxel_m)
        # kiss-icp's kernel is a scale in metres, like its correspondence distance.
        return registration.align_points_to_map(
            points, voxels, start, settings.max_distance_m, settings.max_distance_m / 3
        )

    return align


def seven_scenes_pairs(folder: Path, count: int, step: int) -> Iterator[DepthPair]:
    dataset = open_dataset(folder)
    starts = range(0, KEYFRAME_FRAMES - KEYFRAME_STEP, KEYFRAME_STEP)
    yield from dataset_pairs(
        "7-Scenes", dataset, [(i, i + KEYFRAME_STEP) for i in starts], count, step
    )


def corridor_pairs(count: int, step: int) -> Iterator[DepthPair]:
    from cloudvslam.synth import SynthSettings, synthesize

    with tempfile.TemporaryDirectory() as work:
        folder = Path(work) / "corridor"
        synthesize(folder, SynthSettings(scene="corridor", laps=1, fps=2.0), workers=1)
        dataset = open_dataset(folder)
        steps = [(i, i + 1) for i in range(len(dataset) - 1)]
        yield from dataset_pairs("corridor", dataset, steps, count, step)


def dataset_pairs(
    scene: str, dataset, steps: list[tuple[int, int]], count: int, step: int
) -> Iterator[DepthPair]:
    """``count`` of the ``steps`` spread evenly, with their depth subsampled as the mapper does."""
    chosen = np.unique(np.linspace(0, len(steps) - 1, min(count, len(steps))).round().astype(int))
    for first, second in (steps[i] for i in chosen):
        images = [dataset.load_frame(index) for index in (first, second)]
        depths = [subsample_depth(frame.depth_m, frame.camera, step) for frame in images]
        truth = invert_pose(dataset.ground_truth(first)) @ dataset.ground_truth(second)
        yield DepthPair(scene, first, second, depths[0], depths[1], truth, truth @ START_ERROR)


def measure(pairs: list[DepthPair], aligners: dict[str, Aligner]) -> dict[str, list[dict]]:
    rows: dict[str, list[dict]] = {name: [] for name in aligners}
    for name, align in aligners.items():
        align(pairs[0].reference, pairs[0].query, pairs[0].start)  # warm-up
        for pair in pairs:
            began = time.perf_counter()
            pose = align(pair.reference, pair.query, pair.start)
            seconds = time.perf_counter() - began
            row = {"pair": [pair.first, pair.second], "seconds": seconds, "pose": pose}
            if pose is not None:
                row["truth_m"], row["truth_deg"] = pose_errors(pose, pair.truth)
            rows[name].append(row)
    baseline = [row["pose"] for row in rows["numpy"]]
    for name in aligners:
        for row, reference in zip(rows[name], baseline, strict=True):
            pose = row.pop("pose")
            row["refused"] = pose is None
            if pose is not None and reference is not None:
                row["apart_m"], row["apart_deg"] = pose_errors(pose, reference)
    return rows


def summary(rows: list[dict]) -> dict:
    def values(key: str) -> np.ndarray:
        return np.array([row[key] for row in rows if key in row])

    seconds, apart_m, apart_deg, truth_m = (
        values(key) for key in ("seconds", "apart_m", "apart_deg", "truth_m")
    )
    compared = len(apart_m) > 0
    return {
        "pairs": len(rows),
        "refused": sum(row["refused"] for row in rows),
        "p50_ms": float(np.median(seconds) * 1e3),
        "p90_ms": float(np.percentile(seconds, 90) * 1e3),
        "apart_p50_mm": float(np.median(apart_m) * 1e3) if compared else None,
        "apart_max_mm": float(apart_m.max() * 1e3) if compared else None,
        "apart_p50_deg": float(np.median(apart_deg)) if compared else None,
        "apart_max_deg": float(apart_deg.max()) if compared else None,
        "truth_p50_mm": float(np.median(truth_m) * 1e3) if len(truth_m) else None,
    }


COLUMNS = {
    "p50 ms": ("p50_ms", ".1f"),
    "p90 ms": ("p90_ms", ".1f"),
    "numpy-apart p50 mm": ("apart_p50_mm", ".2f"),
    "p50 deg": ("apart_p50_deg", ".3f"),
    "max mm": ("apart_max_mm", ".2f"),
    "max deg": ("apart_max_deg", ".3f"),
    "truth-apart p50 mm": ("truth_p50_mm", ".2f"),
}


def table(results: dict[str, dict[str, dict]], title: str) -> Table:
    out = Table(title=title)
    out.add_column("scene")
    out.add_column("library")
    for column in ("pairs", "refused", *COLUMNS, "speed-up"):
        out.add_column(column, justify="right")
    for scene, libraries in results.items():
        base = libraries["numpy"]["p50_ms"]
        for name, row in libraries.items():
            cells = [cell(row[key], spec) for key, spec in COLUMNS.values()]
            speed_up = f"{base / row['p50_ms']:.1f}x"
            out.add_row(scene, name, str(row["pairs"]), str(row["refused"]), *cells, speed_up)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--pairs", type=int, default=8, help="pairs per scene")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    arguments = parser.parse_args()
    console = Console(width=160)
    settings = DepthAlignmentSettings()
    aligners: dict[str, Aligner] = {
        "numpy": numpy_aligner(settings),
        "small_gicp": small_gicp_aligner(settings),
        "small_gicp plane": small_gicp_plane_aligner(settings),
    }
    kiss = kiss_icp_aligner(settings)
    if kiss is None:
        console.print("kiss-icp is not installed: measured without it")
    else:
        aligners["kiss-icp"] = kiss
    scenes = {
        "7-Scenes": list(seven_scenes_pairs(arguments.dataset, arguments.pairs, settings.step)),
        "corridor": list(corridor_pairs(arguments.pairs, settings.step)),
    }
    per_pair = {scene: measure(pairs, aligners) for scene, pairs in scenes.items()}
    results = {
        scene: {name: summary(rows) for name, rows in libraries.items()}
        for scene, libraries in per_pair.items()
    }
    record = provenance("small_gicp", "kiss-icp")
    record["machine"]["simd"] = simd_flags()
    machine = record["machine"]
    title = (
        f"Depth ICP per pair: {machine['cpu']} ({', '.join(machine['simd'])}), "
        f"{machine['cores']} cores, commit {str(record['git']['commit'])[:10]}"
        f"{' (dirty)' if record['git']['dirty'] else ''}"
    )
    console.print(table(results, title))
    if arguments.json is not None:
        write_json(
            arguments.json,
            {
                **record,
                "baseline_commit": BASELINE_COMMIT,
                "settings": settings.model_dump(),
                "summary": results,
                "pairs": per_pair,
            },
        )
        console.print(f"wrote {arguments.json}")


if __name__ == "__main__":
    main()
