"""The published 7-Scenes poses against the depth images they were made from, step by step.

The mapping issue scores maps against the published poses (KinectFusion on the same depth:
Shotton et al., CVPR 2013; on their limits, E. Brachmann et al., "On the Limits of Pseudo
Ground Truth in Visual Camera Re-localisation", ICCV 2021). This asks the depth where it
disagrees with them. For each step (a pair of frames), the mapper's depth ICP
(``mapping.depth_alignment.align_depth``, default settings, raw depth in the published depth
camera) starts at the published relative pose and goes to the pose the two depth images agree
on best. Reported per step: how far apart the published step and the depth's are, and the
median point-to-plane distance between the two depth images at each.

1. Repeated images: frames whose colour or depth image is an exact copy of the previous
   frame's (a recorder filling dropped frames), for each stream, and where only one of the
   two repeats (there colour and depth are of different instants). The published poses move
   on through them; the depth's step is zero there.
2. Consecutive frames (33 ms): the distribution over the whole sequence, and the largest
   disagreements with the camera's acceleration there (the second difference of the
   published positions): a hand-held camera does not jump 3 cm in one frame.
3. Keyframe steps of 0:500, every 15th frame (near where ``--poses slam`` puts its
   keyframes on redkitchen): the same; ICP started at the published step ends near the
   mapper's own odometry edge (docs/mapping.md compares those).

    python -m bench.bench_reference --out bench/results/reference.json \
        --plot bench/results/reference_steps.png
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.progress import track
from rich.table import Table

from bench.common import provenance, write_json
from cloudvslam.datasets import open_dataset
from cloudvslam.datasets.base import read_color, read_depth
from cloudvslam.datasets.seven_scenes import DEPTH_UNITS_PER_METRE, INVALID_DEPTH
from cloudvslam.geometry import invert_pose, rotation_angle_deg
from cloudvslam.mapping.depth_alignment import (
    DepthMap,
    align_depth,
    alignment_residuals,
    subsample_depth,
)
from cloudvslam.mapping.settings import DepthAlignmentSettings

DEFAULT_DATASET = Path(__file__).resolve().parents[2] / "shared" / "datasets" / "7scenes_redkitchen"
FRAME_PERIOD_S = 1 / 30
KEYFRAME_STEP = 15
KEYFRAME_FRAMES = 500
LARGEST = 8


class DepthImages:
    """The raw depth of a 7-Scenes folder in its published (depth) camera, subsampled as the
    mapper does; the last few kept, since steps share frames."""

    def __init__(self, dataset, settings: DepthAlignmentSettings) -> None:
        self.dataset, self.settings = dataset, settings
        self.kept: dict[int, DepthMap] = {}

    def __getitem__(self, index: int) -> DepthMap:
        if index not in self.kept:
            path = self.dataset.path / f"frame-{index:06d}.depth.png"
            depth = read_depth(path, DEPTH_UNITS_PER_METRE, INVALID_DEPTH)
            self.kept[index] = subsample_depth(depth, self.dataset.rig.depth, self.settings.step)
            for old in [key for key in self.kept if key < index - KEYFRAME_STEP]:
                del self.kept[old]
        return self.kept[index]


def repeated_images(dataset, frames: int, console: Console) -> dict:
    """Frames whose colour or depth image equals the previous frame's, pixel for pixel."""
    repeats: dict[str, list[int]] = {"colour": [], "depth": []}
    previous: dict[str, np.ndarray] = {}
    for index in track(range(frames), description="repeated images", console=console):
        stem = dataset.path / f"frame-{index:06d}"
        colour_files = sorted(dataset.path.glob(f"{stem.name}.color.*"))
        images = {
            "colour": read_color(colour_files[0]),
            "depth": read_depth(
                stem.with_name(f"{stem.name}.depth.png"), DEPTH_UNITS_PER_METRE, INVALID_DEPTH
            ),
        }
        for name, image in images.items():
            if name in previous and np.array_equal(image, previous[name], equal_nan=True):
                repeats[name].append(index)
        previous = images
    colour, depth = set(repeats["colour"]), set(repeats["depth"])
    return {
        "colour_frames": repeats["colour"],
        "depth_frames": repeats["depth"],
        "colour": len(colour),
        "depth": len(depth),
        "either": len(colour | depth),
        "only_one_stream": len(colour ^ depth),
    }


def median_residual(
    images: DepthImages,
    first: int,
    second: int,
    pose: np.ndarray,
    settings: DepthAlignmentSettings,
) -> float:
    """Median point-to-plane distance (metres) between two frames' depth placed by ``pose``."""
    residuals = alignment_residuals(images[first], images[second], pose, settings)
    return float(np.median(np.abs(residuals)))


def step_against_depth(
    dataset, images: DepthImages, first: int, second: int, settings: DepthAlignmentSettings
) -> dict:
    """One step: the published relative pose, the depth's (ICP from it), and their residuals."""
    published = invert_pose(dataset.ground_truth(first)) @ dataset.ground_truth(second)
    fit = align_depth(images[first], images[second], published, settings)
    row = {
        "first": first,
        "second": second,
        "published_step_m": float(np.linalg.norm(published[:3, 3])),
        "residual_published_m": median_residual(images, first, second, published, settings),
        "refused": fit.problem,
    }
    if fit.reference_from_query is None:
        return row
    apart = invert_pose(published) @ fit.reference_from_query
    return {
        **row,
        "depth_step_m": float(np.linalg.norm(fit.reference_from_query[:3, 3])),
        "apart_m": float(np.linalg.norm(apart[:3, 3])),
        "apart_deg": rotation_angle_deg(apart[:3, :3]),
        "residual_depth_m": median_residual(
            images, first, second, fit.reference_from_query, settings
        ),
    }


def published_acceleration(dataset, frames: int) -> np.ndarray:
    """|second difference| of the published positions over the frame period squared (m/s^2),
    per frame (0 at both ends)."""
    positions = np.array([dataset.ground_truth(index)[:3, 3] for index in range(frames)])
    acceleration = np.zeros(frames)
    second = positions[2:] - 2 * positions[1:-1] + positions[:-2]
    acceleration[1:-1] = np.linalg.norm(second, axis=1) / FRAME_PERIOD_S**2
    return acceleration


def summary(rows: list[dict]) -> dict:
    fitted = [row for row in rows if "apart_m" in row]
    apart = np.array([row["apart_m"] for row in fitted])
    published = np.array([row["residual_published_m"] for row in fitted])
    depth = np.array([row["residual_depth_m"] for row in fitted])
    return {
        "steps": len(rows),
        "refused": len(rows) - len(fitted),
        "apart_m_median": float(np.median(apart)),
        "apart_m_p95": float(np.percentile(apart, 95)),
        "apart_m_p99": float(np.percentile(apart, 99)),
        "apart_m_max": float(apart.max()),
        "residual_published_m_median": float(np.median(published)),
        "residual_depth_m_median": float(np.median(depth)),
    }


def table(title: str, rows: list[dict], acceleration: np.ndarray | None) -> Table:
    out = Table(title=title)
    for name in ("step", "published", "depth", "apart", "residual published / depth"):
        out.add_column(name, justify="right")
    if acceleration is not None:
        out.add_column("published acceleration", justify="right")
    for row in rows:
        if "apart_m" not in row:
            out.add_row(
                f"{row['first']}->{row['second']}", "", "", f"refused: {row['refused']}", ""
            )
            continue
        cells = [
            f"{row['first']}->{row['second']}",
            f"{row['published_step_m'] * 1000:.1f} mm",
            f"{row['depth_step_m'] * 1000:.1f} mm",
            f"{row['apart_m'] * 1000:.1f} mm, {row['apart_deg']:.2f} deg",
            f"{row['residual_published_m'] * 1000:.2f} / {row['residual_depth_m'] * 1000:.2f} mm",
        ]
        if acceleration is not None:
            near = acceleration[row["first"] : row["second"] + 2]
            cells.append(f"{near.max():.1f} m/s²")
        out.add_row(*cells)
    return out


def plot(path: Path, consecutive: list[dict], keyframe_steps: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    fitted = [row for row in consecutive if "apart_m" in row]
    frames = [row["first"] for row in fitted]
    axes[0].plot(
        frames, [row["published_step_m"] * 1000 for row in fitted], lw=0.8, label="published step"
    )
    axes[0].plot(
        frames,
        [row["depth_step_m"] * 1000 for row in fitted],
        lw=0.8,
        label="depth's step (ICP from the published one)",
    )
    axes[0].set_ylabel("step between consecutive frames (mm)")
    axes[0].legend(fontsize=8)
    axes[1].plot(
        frames, [row["apart_m"] * 1000 for row in fitted], lw=0.8, label="consecutive frames"
    )
    keyed = [row for row in keyframe_steps if "apart_m" in row]
    axes[1].step(
        [row["first"] for row in keyed],
        [row["apart_m"] * 1000 for row in keyed],
        where="post",
        color="r",
        label=f"keyframe steps ({KEYFRAME_STEP} frames)",
    )
    axes[1].set_ylabel("published vs depth (mm)")
    axes[1].set_xlabel("frame")
    axes[1].legend(fontsize=8)
    figure.suptitle("7-Scenes redkitchen: the published poses against the depth, step by step")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    parser.add_argument("--out", type=Path, default=Path("bench/results/reference.json"))
    parser.add_argument("--plot", type=Path, default=Path("bench/results/reference_steps.png"))
    args = parser.parse_args()
    console = Console()
    started = time.perf_counter()
    dataset = open_dataset(args.dataset)
    if dataset.format_name != "7scenes" or dataset.rig.depth is None:
        parser.error(f"{args.dataset}: not a 7-Scenes folder with depth")
    settings = DepthAlignmentSettings()
    images = DepthImages(dataset, settings)
    frames = len(dataset)
    repeats = repeated_images(dataset, frames, console)
    consecutive = [
        step_against_depth(dataset, images, index, index + 1, settings)
        for index in track(range(frames - 1), description="consecutive frames", console=console)
    ]
    keyframes = range(0, min(frames, KEYFRAME_FRAMES) - KEYFRAME_STEP, KEYFRAME_STEP)
    keyframe_steps = [
        step_against_depth(dataset, images, index, index + KEYFRAME_STEP, settings)
        for index in track(keyframes, description="keyframe steps", console=console)
    ]
    acceleration = published_acceleration(dataset, frames)
    largest = sorted(
        (row for row in consecutive if "apart_m" in row), key=lambda row: -row["apart_m"]
    )[:LARGEST]
    results = {
        "repeated_images": {
            name: value for name, value in repeats.items() if not name.endswith("_frames")
        },
        "consecutive": summary(consecutive),
        "keyframe_steps": summary(keyframe_steps),
        "published_acceleration_m_s2_median": float(np.median(acceleration[1:-1])),
        "published_acceleration_m_s2_p99": float(np.percentile(acceleration[1:-1], 99)),
    }
    console.print(
        table(
            f"the {LARGEST} consecutive steps where the depth disagrees most", largest, acceleration
        )
    )
    console.print(table(f"keyframe steps of 0:{KEYFRAME_FRAMES}", keyframe_steps, None))
    for name, value in results.items():
        console.print(f"{name}: {value}")
    plot(args.plot, consecutive, keyframe_steps)
    write_json(
        args.out,
        {
            **provenance(),
            "dataset": str(args.dataset),
            **results,
            "repeated_colour_frames": repeats["colour_frames"],
            "repeated_depth_frames": repeats["depth_frames"],
            "largest": largest,
            "keyframe_step_rows": keyframe_steps,
            "consecutive_rows": consecutive,
            "seconds": time.perf_counter() - started,
            "plot": str(args.plot),
        },
    )
    console.print(f"written to {args.out} and {args.plot}")


if __name__ == "__main__":
    main()
