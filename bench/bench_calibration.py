"""The colour camera of 7-Scenes, fitted on the mapping frames (0:500) of redkitchen only.

7-Scenes publishes the depth camera (585 px) and poses of it; the colour camera's intrinsics
are not published (DSAC*/ACE assume 525 px at the centre, no distortion). This fits them:

1. frame pairs (j every 10th, k every 15th frame of 0:500) whose ORB matches give a RANSAC
   PnP pose (>= 40 inliers over >= 8 cells) against k's points;
2. for up to 150 inliers of a pair: keyframe k's keypoint, query j's keypoint, and the
   local plane of k's raw depth around the keypoint (a 7 x 7 patch, depth camera);
3. least squares (soft L1) over fx, fy, cx, cy, k1, k2 of the colour camera: k's keypoint
   is back-projected with the colour camera, intersected with its plane, moved by the
   published relative pose (depth cameras, through the LIRIS extrinsic, kept fixed) and
   projected into j; the residual is the distance to j's keypoint.

A quarter of the pairs is held out; their median residual is printed for the initial camera
(525 px, no distortion) and the fit. The reader's default colour camera
(``datasets.seven_scenes.COLOR_CAMERA``) is the fit of this procedure.

    python -m bench.bench_calibration --out bench/results/calibration.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from bench.common import provenance, verified_pair, write_json
from cloudvslam.datasets import open_dataset
from cloudvslam.datasets.base import read_depth
from cloudvslam.datasets.seven_scenes import COLOR_FROM_DEPTH, DEPTH_CAMERA
from cloudvslam.features import FeatureExtractor, points_from_depth
from cloudvslam.geometry import invert_pose
from cloudvslam.kernels import make_kernel
from cloudvslam.types import Camera, CameraRig

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
INITIAL = Camera(640, 480, 525.0, 525.0, 320.0, 240.0)
NAMES = ("fx", "fy", "cx", "cy", "k1", "k2")


def undistort(xd: np.ndarray, k1: float, k2: float, iterations: int = 8) -> np.ndarray:
    xn = xd.copy()
    for _ in range(iterations):
        r2 = np.sum(xn**2, axis=1, keepdims=True)
        xn = xd / (1 + k1 * r2 + k2 * r2**2)
    return xn


def project(points: np.ndarray, theta: np.ndarray) -> np.ndarray:
    xn = points[:, :2] / points[:, 2:3]
    r2 = np.sum(xn**2, axis=1, keepdims=True)
    xd = xn * (1 + theta[4] * r2 + theta[5] * r2**2)
    return np.column_stack([theta[0] * xd[:, 0] + theta[2], theta[1] * xd[:, 1] + theta[3]])


def local_plane(depth: np.ndarray, point_depth: np.ndarray, half: int = 3):
    """Plane (n, d), n . X = d, of the depth camera's points around a depth-camera point."""
    camera = DEPTH_CAMERA
    u = round(float(camera.fx * point_depth[0] / point_depth[2] + camera.cx))
    v = round(float(camera.fy * point_depth[1] / point_depth[2] + camera.cy))
    if not (half <= u < camera.width - half and half <= v < camera.height - half):
        return None
    patch = depth[v - half : v + half + 1, u - half : u + half + 1]
    columns, rows = np.meshgrid(
        np.arange(u - half, u + half + 1), np.arange(v - half, v + half + 1)
    )
    valid = np.isfinite(patch)
    if valid.sum() < 30:
        return None
    z = patch[valid]
    points = np.column_stack(
        [(columns[valid] - camera.cx) / camera.fx * z, (rows[valid] - camera.cy) / camera.fy * z, z]
    )
    centre = points.mean(axis=0)
    _, singular, vt = np.linalg.svd(points - centre)
    if singular[2] / np.sqrt(len(points)) > 0.002 + 0.003 * centre[2]:
        return None  # not a plane (an edge, a corner)
    return vt[2], float(vt[2] @ centre)


def collect(dataset_path: Path, seed: int = 0, per_pair: int = 150) -> np.ndarray:
    """Rows (k, j, u_k (2), u_j (2), n (3), d, T_jk (12)) of correspondences of frame pairs."""
    rig = CameraRig(INITIAL, DEPTH_CAMERA, COLOR_FROM_DEPTH, "depth")
    dataset = open_dataset(dataset_path, rig=rig)
    extractor, kernel = FeatureExtractor(), make_kernel("auto")
    rng = np.random.default_rng(seed)
    queries, keyframes = list(range(0, 500, 10)), list(range(0, 500, 15))
    features, points, raw_depth = {}, {}, {}
    for index in sorted(set(queries) | set(keyframes)):
        frame = dataset.load_frame(index, with_depth=index in keyframes)
        features[index] = extractor.extract(frame.color_bgr)  # raw keypoints: 525 px pinhole
        if index in keyframes:
            points[index] = points_from_depth(
                features[index].keypoints_uv, frame.depth_m, INITIAL, frame.world_from_cam
            )
            raw_depth[index] = read_depth(
                dataset.path / f"frame-{index:06d}.depth.png", 1000.0, (0, 65535)
            )
    depth_from_color = invert_pose(COLOR_FROM_DEPTH)
    rows = []
    for j in queries:
        for k in keyframes:
            if j == k:
                continue
            query, reference = features[j], features[k]
            pair = verified_pair(kernel, query, reference, points[k], INITIAL, 8.0)
            if pair is None:
                continue
            matches, verified = pair
            query_rows = matches.query_indices[verified.inliers]
            reference_rows = matches.landmark_indices[verified.inliers]
            if len(query_rows) > per_pair:
                keep = rng.choice(len(query_rows), per_pair, replace=False)
                query_rows, reference_rows = query_rows[keep], reference_rows[keep]
            world_from_color_k = rig.color_pose(dataset.ground_truth(k))
            points_depth = (
                points[k][reference_rows].astype(np.float64)
                @ (depth_from_color @ invert_pose(world_from_color_k))[:3, :3].T
                + (depth_from_color @ invert_pose(world_from_color_k))[:3, 3]
            )
            j_from_k = invert_pose(dataset.ground_truth(j)) @ dataset.ground_truth(k)
            for q, r, point in zip(query_rows, reference_rows, points_depth, strict=True):
                plane = local_plane(raw_depth[k], point)
                if plane is None:
                    continue
                normal, offset = plane
                rows.append(
                    [
                        k,
                        j,
                        *reference.keypoints_uv[r],
                        *query.keypoints_uv[q],
                        *normal,
                        offset,
                        *j_from_k[:3].reshape(-1),
                    ]
                )
    return np.array(rows)


def residuals(theta: np.ndarray, data: np.ndarray) -> np.ndarray:
    uk, uj = data[:, 2:4], data[:, 4:6]
    normal, offset = data[:, 6:9], data[:, 9]
    j_from_k = data[:, 10:22].reshape(-1, 3, 4)
    depth_from_color = invert_pose(COLOR_FROM_DEPTH)
    xd = np.column_stack([(uk[:, 0] - theta[2]) / theta[0], (uk[:, 1] - theta[3]) / theta[1]])
    rays = np.column_stack([undistort(xd, theta[4], theta[5]), np.ones(len(uk))])
    origin = depth_from_color[:3, 3]
    rays_depth = rays @ depth_from_color[:3, :3].T
    scale = (offset - normal @ origin) / np.sum(normal * rays_depth, axis=1)
    points_k = origin + scale[:, None] * rays_depth
    points_j = np.einsum("nij,nj->ni", j_from_k[:, :, :3], points_k) + j_from_k[:, :, 3]
    points_color = points_j @ COLOR_FROM_DEPTH[:3, :3].T + COLOR_FROM_DEPTH[:3, 3]
    return (project(points_color, theta) - uj).reshape(-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/calibration.json"))
    args = parser.parse_args()
    started = time.perf_counter()
    data = collect(args.dataset)
    rng = np.random.default_rng(1)
    pair = data[:, 0] * 1000 + data[:, 1]
    pairs = np.unique(pair)
    held_out = np.isin(pair, rng.choice(pairs, len(pairs) // 4, replace=False))
    theta0 = np.array([INITIAL.fx, INITIAL.fy, INITIAL.cx, INITIAL.cy, 0.0, 0.0])
    fit = least_squares(
        lambda theta: residuals(theta, data[~held_out]),
        theta0,
        loss="soft_l1",
        f_scale=2.0,
        x_scale="jac",
    )

    def held_out_median(theta: np.ndarray) -> float:
        error = np.linalg.norm(residuals(theta, data[held_out]).reshape(-1, 2), axis=1)
        return float(np.median(error))

    result = {
        "correspondences": len(data),
        "pairs": len(pairs),
        "held_out_pairs": int(len(pairs) // 4),
        "fit": dict(zip(NAMES, map(float, fit.x), strict=True)),
        "held_out_median_px_initial_525": held_out_median(theta0),
        "held_out_median_px_fit": held_out_median(fit.x),
        "seconds": time.perf_counter() - started,
    }
    for name, value in result.items():
        print(f"{name}: {value}")
    write_json(args.out, {**provenance(), "dataset": str(args.dataset), **result})


if __name__ == "__main__":
    main()
