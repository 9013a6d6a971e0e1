"""Top-down plot of a mapped path: odometry, optimized keyframes and the loop edges."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudvslam.mapping.graph import EdgeKind
from cloudvslam.mapping.mapper import MapResult
from cloudvslam.plots import save_top_down
from cloudvslam.search.plane import GroundPlane

# Below this robust weight a loop counts as rejected in the plot and the summary.
REJECTED_WEIGHT = 0.5


def plot_map(
    path: Path,
    result: MapResult,
    truth_xyz: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Draw the map in its ground plane (as ``plots.plot_trajectories``) and save a PNG.

    Args:
        path: PNG to write.
        result: The mapping run.
        truth_xyz: (K, 3) optional reference positions of the keyframes, already in the map's
            frame (e.g. ground truth after a rigid alignment), drawn for comparison.
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    optimized = result.world_from_cam[:, :3, 3]
    odometry = result.odometry_world_from_cam[:, :3, 3]
    prior = result.prior.keyframes if result.prior else []
    prior_xyz = np.array([k.world_from_cam[:3, 3] for k in prior]).reshape(-1, 3)
    plane = GroundPlane.from_positions(np.concatenate([prior_xyz, optimized]))
    position_of = {k.id: k.world_from_cam[:3, 3] for k in [*prior, *result.keyframes]}

    figure, axes = plt.subplots(figsize=(8, 7), dpi=110)
    if len(prior_xyz):
        uv = plane.project(prior_xyz)
        axes.scatter(uv[:, 0], uv[:, 1], marker="^", s=24, c="0.6", label="existing map")
    if truth_xyz is not None and len(truth_xyz):
        uv = plane.project(truth_xyz)
        axes.plot(uv[:, 0], uv[:, 1], "-", color="black", linewidth=1.0, label="reference")
    uv = plane.project(odometry)
    axes.plot(uv[:, 0], uv[:, 1], "--", color="tab:orange", linewidth=1.0, label="odometry")
    weights = result.pose_graph.edge_weights if result.pose_graph else [1.0] * len(result.edges)
    drawn = {"accepted": False, "rejected": False}
    for edge, weight in zip(result.edges, weights, strict=True):
        if edge.kind is not EdgeKind.LOOP:
            continue
        ends = plane.project(np.array([position_of[edge.source], position_of[edge.target]]))
        rejected = weight < REJECTED_WEIGHT
        key = "rejected" if rejected else "accepted"
        axes.plot(
            ends[:, 0],
            ends[:, 1],
            "-",
            color="tab:red" if rejected else "tab:green",
            linewidth=0.8,
            alpha=0.8,
            label=None if drawn[key] else f"loop edge ({'down-weighted' if rejected else 'used'})",
        )
        drawn[key] = True
    uv = plane.project(optimized)
    axes.plot(
        uv[:, 0],
        uv[:, 1],
        "-o",
        color="tab:blue",
        markersize=3,
        linewidth=1.2,
        label="keyframes (optimized)",
    )
    return save_top_down(figure, axes, path, title or "mapped path, top-down")
