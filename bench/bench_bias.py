"""The slowly varying bias of 7-Scenes localization: colour images against depth-based poses.

Issue 9's finding, reproduced as ``bench/results/bias_error_vector.png`` (and JSON):

1. the error vector (estimate - ground truth, world axes) of every query of the split
   (map 0:500, queries 500:1000) with the default pose: errors of several cm that drift
   slowly over hundreds of frames, not noise;
2. the same for ``--pose pnp``;
3. every 10th frame localized (RANSAC PnP, 6 px, >= 40 inliers over >= 8 cells) against
   one keyframe alone (every 15th frame), its points from that keyframe's registered depth
   and published pose: the error grows with the time between the two frames (the ground
   truth is KinectFusion on depth; E. Brachmann et al., "On the Limits of Pseudo Ground
   Truth in Visual Camera Re-localisation", ICCV 2021, found the same for 7-Scenes);
4. for the pairs of 3 at least 5 s apart, how well the two depth maps agree (median
   point-to-plane distance, depth camera) when placed with the published relative pose and
   when placed with the colour-based one: the depth maps agree with the published poses,
   so the disagreement is between colour and depth, not drift of the ground truth.

    python -m bench.bench_bias --out bench/results/bias.json \
        --plot bench/results/bias_error_vector.png
"""

from __future__ import annotations

import argparse
import itertools
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import provenance, verified_pair, write_json
from cloudvslam.building import build_database
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.base import read_depth
from cloudvslam.features import FeatureExtractor, points_from_depth
from cloudvslam.geometry import invert_pose
from cloudvslam.kernels import make_kernel
from cloudvslam.pipeline import ground_truth_of, localize_dataset
from cloudvslam.results import localized_trajectory

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
GAP_BINS = (0, 15, 30, 60, 100, 150, 250, 400, 600, 1000)
FAR_FRAMES = 150  # 5 s at 30 Hz


def query_errors(dataset_path: Path, work: Path, pose_mode: str) -> dict:
    """Per-query error vectors (world, metres) of the split with one pose mode."""
    database = work / "map.db"
    if not database.exists():
        build_database(open_dataset(dataset_path), database, selection=FrameSelection(0, 500))
    config = make_settings(
        LocalizationConfig, {"backend": {"name": "inline"}, "pose": {"mode": pose_mode}}
    )
    run = localize_dataset(
        dataset_path, database, work / f"run-{pose_mode}", config, FrameSelection(500, 1000)
    )
    dataset = open_dataset(dataset_path)
    stamps, poses = localized_trajectory(run.record.results, dataset.rig)
    truth_ns, truth = ground_truth_of(dataset, FrameSelection(500, 1000))
    index_of = {int(stamp): i for i, stamp in enumerate(truth_ns)}
    frames = np.array([500 + index_of[int(stamp)] for stamp in stamps])
    errors = np.array(
        [
            pose[:3, 3] - truth[index_of[int(stamp)]][:3, 3]
            for stamp, pose in zip(stamps, poses, strict=True)
        ]
    )
    return {"frames": frames, "errors_m": errors, "evaluation": run.evaluation.to_dict()}


def pairwise(dataset_path: Path, query_step: int = 10, keyframe_step: int = 15) -> dict:
    """Each query frame localized against each single keyframe that it matches well."""
    dataset = open_dataset(dataset_path)
    rig, camera = dataset.rig, dataset.camera
    extractor = FeatureExtractor()
    kernel = make_kernel("auto")
    queries = list(range(0, len(dataset), query_step))
    keyframes = list(range(0, len(dataset), keyframe_step))
    features, points = {}, {}
    for index in sorted(set(queries) | set(keyframes)):
        frame = dataset.load_frame(index, with_depth=index in keyframes)
        features[index] = extractor.extract(frame.color_bgr, camera=camera)
        if index in keyframes:
            points[index] = points_from_depth(
                features[index].keypoints_uv, frame.depth_m, camera, frame.world_from_cam
            )
    rows = []
    for j in queries:
        query = features[j]
        truth = rig.color_pose(dataset.ground_truth(j))
        for k in keyframes:
            if k == j:
                continue
            pair = verified_pair(kernel, query, features[k], points[k], camera, 6.0)
            if pair is None:
                continue
            _, verified = pair
            estimate = invert_pose(verified.cam_from_world)
            rows.append([j, k, verified.count, *(estimate[:3, 3] - truth[:3, 3])])
    return {"pairs": np.array(rows)}


def depth_agreement(dataset_path: Path, pairs: np.ndarray, count: int = 80, seed: int = 0) -> dict:
    """Median point-to-plane distance (depth camera k) of depth map j placed in k's camera
    with the published relative pose, and with the colour-based estimate of j."""
    dataset = open_dataset(dataset_path)
    rig = dataset.rig
    depth_camera = rig.depth
    far = pairs[np.abs(pairs[:, 0] - pairs[:, 1]) >= FAR_FRAMES]
    rng = np.random.default_rng(seed)
    chosen = far[rng.choice(len(far), min(count, len(far)), replace=False)]

    def vertices(index: int) -> np.ndarray:
        path = dataset.path / f"frame-{index:06d}.depth.png"
        depth = read_depth(path, 1000.0, (0, 65535))
        rows, columns = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
        return np.stack(
            [
                (columns - depth_camera.cx) / depth_camera.fx * depth,
                (rows - depth_camera.cy) / depth_camera.fy * depth,
                depth,
            ],
            axis=-1,
        )

    def residual(source: np.ndarray, target: np.ndarray, target_from_source: np.ndarray) -> float:
        points = source[::4, ::4].reshape(-1, 3)
        points = points[np.isfinite(points).all(axis=1)]
        moved = points @ target_from_source[:3, :3].T + target_from_source[:3, 3]
        z = moved[:, 2]
        u = np.rint(depth_camera.fx * moved[:, 0] / z + depth_camera.cx).astype(int)
        v = np.rint(depth_camera.fy * moved[:, 1] / z + depth_camera.cy).astype(int)
        inside = (z > 0.1) & (u >= 1) & (u < target.shape[1] - 1) & (v >= 1)
        inside &= v < target.shape[0] - 1
        moved, u, v = moved[inside], u[inside], v[inside]
        normal = np.cross(target[v, u + 1] - target[v, u - 1], target[v + 1, u] - target[v - 1, u])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        offset = moved - target[v, u]
        good = np.isfinite(normal).all(axis=1) & np.isfinite(offset).all(axis=1)
        good &= np.linalg.norm(offset, axis=1) < 0.05
        return float(np.median(np.abs(np.sum(offset[good] * normal[good], axis=1))))

    rows = []
    for j, k, _, *error in chosen:
        j, k = int(j), int(k)
        world_from_j, world_from_k = dataset.ground_truth(j), dataset.ground_truth(k)
        # The colour-based estimate of j's depth camera: its colour error moves it.
        estimate_j = world_from_j.copy()
        estimate_j[:3, 3] += np.array(error)
        source, target = vertices(j), vertices(k)
        published = residual(source, target, invert_pose(world_from_k) @ world_from_j)
        colour = residual(source, target, invert_pose(world_from_k) @ estimate_j)
        rows.append([j, k, published * 1000, colour * 1000])
    return {"depth_check": np.array(rows)}


def plot(path: Path, default: dict, pnp: dict, pairs: np.ndarray, depth_check: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(4, 1, figsize=(11, 13))
    for axis, run, title in (
        (axes[0], default, "default pose (RGB-D, calibrated colour camera, registered depth)"),
        (axes[1], pnp, "--pose pnp (same camera model)"),
    ):
        errors = run["errors_m"] * 100
        for column, name in enumerate("xyz"):
            axis.plot(run["frames"], errors[:, column], ".", ms=3, label=f"error {name}")
        axis.plot(run["frames"], np.linalg.norm(errors, axis=1), "k-", lw=0.8, label="|error|")
        axis.set_ylabel("estimate - ground truth (cm, world)")
        axis.set_title(title)
        axis.legend(ncol=4, fontsize=8)
        axis.set_ylim(-15, 20)
    axes[1].set_xlabel("query frame")
    gap = np.abs(pairs[:, 0] - pairs[:, 1])
    error = np.linalg.norm(pairs[:, 3:6], axis=1) * 100
    axes[2].plot(gap, error, ".", ms=2, alpha=0.4)
    bins = np.array(GAP_BINS)
    medians = [
        np.median(error[(gap >= low) & (gap < high)])
        if np.any((gap >= low) & (gap < high))
        else np.nan
        for low, high in itertools.pairwise(bins)
    ]
    axes[2].step(bins[:-1], medians, where="post", color="r", label="median")
    axes[2].set_xlabel("|frame j - keyframe k| (frames, 30 Hz)")
    axes[2].set_ylabel("position error (cm)")
    axes[2].set_title(
        "frame j localized against one keyframe k: the error grows with the time between them"
    )
    axes[2].set_ylim(0, 15)
    axes[2].legend()
    axes[3].hist(
        depth_check[:, 2],
        bins=30,
        alpha=0.6,
        label=f"published relative pose (median {np.median(depth_check[:, 2]):.1f} mm)",
    )
    axes[3].hist(
        depth_check[:, 3],
        bins=30,
        alpha=0.6,
        label=f"colour-based relative pose (median {np.median(depth_check[:, 3]):.1f} mm)",
    )
    axes[3].set_xlabel("median point-to-plane distance between two depth maps >= 5 s apart (mm)")
    axes[3].set_title(
        "the depth maps agree with the published poses, not with the colour-based ones"
    )
    axes[3].legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)


def summary(pairs: np.ndarray, depth_check: np.ndarray) -> dict:
    gap = np.abs(pairs[:, 0] - pairs[:, 1])
    error = np.linalg.norm(pairs[:, 3:6], axis=1)
    bins = np.array(GAP_BINS)
    return {
        "pairs": len(pairs),
        "median_error_m_by_gap": {
            f"{low}-{high}": float(np.median(error[(gap >= low) & (gap < high)]))
            for low, high in itertools.pairwise(bins)
            if np.any((gap >= low) & (gap < high))
        },
        "depth_check_pairs": len(depth_check),
        "depth_residual_published_mm": float(np.median(depth_check[:, 2])),
        "depth_residual_colour_mm": float(np.median(depth_check[:, 3])),
        "pairs_where_published_agrees_better": float(
            np.mean(depth_check[:, 2] < depth_check[:, 3])
        ),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/bias.json"))
    parser.add_argument("--plot", type=Path, default=Path("bench/results/bias_error_vector.png"))
    args = parser.parse_args()
    started = time.perf_counter()
    work = Path(tempfile.mkdtemp(prefix="cloudvslam-bias-"))
    default = query_errors(args.dataset, work, "auto")
    pnp = query_errors(args.dataset, work, "pnp")
    pairs = pairwise(args.dataset)["pairs"]
    depth_check = depth_agreement(args.dataset, pairs)["depth_check"]
    plot(args.plot, default, pnp, pairs, depth_check)
    result = summary(pairs, depth_check)
    for name, value in result.items():
        print(f"{name}: {value}")
    write_json(
        args.out,
        {
            **provenance(),
            "dataset": str(args.dataset),
            **result,
            "seconds": time.perf_counter() - started,
            "plot": str(args.plot),
        },
    )
    print(f"written to {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
