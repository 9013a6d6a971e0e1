"""Top-down plot of ground truth and estimate in the map's ground plane (as the paper's Fig. 7)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudvslam.search.plane import GroundPlane


def plot_trajectories(
    path: Path,
    plane: GroundPlane,
    landmark_xyz: np.ndarray,
    truth_xyz: np.ndarray | None,
    estimate_xyz: np.ndarray,
    estimate_errors_m: np.ndarray | None = None,
    lost_xyz: np.ndarray | None = None,
    title: str = "",
) -> Path:
    """Draw landmarks, ground truth, estimates (coloured by error) and lost frames; save a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(8, 7), dpi=110)
    if len(landmark_xyz):
        uv = plane.project(landmark_xyz)
        axes.scatter(
            uv[:, 0], uv[:, 1], marker="^", s=30, c="0.6", label="landmarks (database)", zorder=1
        )
    if truth_xyz is not None and len(truth_xyz):
        uv = plane.project(truth_xyz)
        axes.plot(
            uv[:, 0], uv[:, 1], "-", color="black", linewidth=1.2, label="ground truth", zorder=2
        )
    if len(estimate_xyz):
        uv = plane.project(estimate_xyz)
        if estimate_errors_m is not None and len(estimate_errors_m) == len(uv):
            points = axes.scatter(
                uv[:, 0],
                uv[:, 1],
                c=np.clip(estimate_errors_m, 0, 0.5),
                cmap="viridis",
                s=10,
                zorder=3,
                label="estimate",
            )
            figure.colorbar(points, ax=axes, label="translation error (m, clipped at 0.5)")
        else:
            axes.plot(
                uv[:, 0], uv[:, 1], ".", color="tab:blue", markersize=3, label="estimate", zorder=3
            )
    if lost_xyz is not None and len(lost_xyz):
        uv = plane.project(lost_xyz)
        axes.scatter(
            uv[:, 0],
            uv[:, 1],
            marker="x",
            c="tab:red",
            s=18,
            label="lost (true position)",
            zorder=4,
        )
    return save_top_down(figure, axes, path, title or "top-down view")


def save_top_down(figure, axes, path: Path, title: str) -> Path:
    """Label, title and write a top-down plot in the ground plane (PNG), and close it."""
    import matplotlib.pyplot as plt

    axes.set_xlabel("ground plane axis 1 (m)")
    axes.set_ylabel("ground plane axis 2 (m)")
    axes.set_aspect("equal", adjustable="datalim")
    axes.grid(alpha=0.3)
    axes.legend(loc="best", fontsize=8)
    axes.set_title(title)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
    return Path(path)
