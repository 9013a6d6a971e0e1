"""Viewpoint change: recall against the distance and angle to the nearest map keyframe (issue 22).

Every query with ground truth is binned by its viewpoint gap to the map: the distance from its
camera centre to the nearest keyframe's (nearest by that distance) and the angle between the
two optical axes, both from the ground truth against the keyframe poses stored in the map
(the colour camera's, on both sides). Per bin: queries, and the share of them localized
within (10 cm, 10 deg) and within (5 cm, 5 deg), counting every query of the bin (lost and
dropped ones are failures); the same over all queries; and the joint bins (distance x angle)
in the JSON.

Sequences (inline backend, offline, default localization settings, maps from ground truth):

- the 7-Scenes split: map 0:500 at 2, 1 and 0.5 Hz, queries 500:1000 (``--queries`` thins
  them for quick tries);
- the synthetic room (320 x 240, 15 Hz, 24 s laps): lap 1 maps at 2 Hz, every frame of lap 2
  queries, lap 2 offset sideways and turned by (0.25 m, 10 deg), (0.5 m, 20 deg) and
  (1.0 m, 30 deg), offset and turn to the left (into the room's loop), plus the default
  (0.15 m, 3 deg) as a control. No scene has room for 1.0 m to either side of its route: the
  room's loop is 1.4 m across, so 1.0 m inwards crosses its middle (the lap folds at the
  corners and comes nearer the far side of the mapping lap, which looks the other way: the
  bins show it), and 1.0 m outwards passes 3 cm over a box and 9 cm from the pillar; the
  corridor's walls are 1 m from its route. The 1.0 m lap is kept inwards, clear of every
  surface by 1.2 m.

Each sequence is localized with each of ``LOCALIZATION_VARIANTS``: single-keyframe matching
(the search alone, ``tracking.enabled = false``) and the default settings (a frame the search
loses is tracked against the local map, ``cloudvslam.tracking``); ``--setting
SECTION.KEY=VALUE`` (repeatable) adds one more variant with those settings, so a later
matcher is compared row by row. The issue's
targets are printed as met or missed, per variant, with the figures; the plot (``--plot``,
default beside the JSON) draws the recall within (10 cm, 10 deg) against the distance and
against the angle, one line per sequence and variant.

    python -m bench.bench_viewpoint --out bench/results/viewpoint.json
    python -m bench.bench_viewpoint --no-synth --queries 100 --setting match.ratio=0.9
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.progress import Progress
from rich.table import Table
from rich.text import Text

from bench.bench_map_density import DEFAULT_DATASET
from bench.common import cell, markdown, provenance, write_json
from cloudvslam.building import build_database
from cloudvslam.config import BuildConfig, LocalizationConfig, make_settings, merge
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.base import Dataset
from cloudvslam.errors import ConfigError
from cloudvslam.evaluation import pose_errors_of, threshold_name
from cloudvslam.kernels.report import describe_kernels
from cloudvslam.pipeline import LocalizationRun, localize_dataset
from cloudvslam.types import LocalizationResult, Status

# Bins of the viewpoint gap: [edge i, edge i + 1), the last one open above.
DISTANCE_EDGES_M = (0.0, 0.1, 0.25, 0.5, 1.0)
ANGLE_EDGES_DEG = (0.0, 5.0, 10.0, 20.0, 30.0)
THRESHOLDS = ((0.10, 10.0), (0.05, 5.0))  # (metres, degrees), the first one is plotted
THRESHOLD_NAMES = tuple(threshold_name(*threshold) for threshold in THRESHOLDS)
THRESHOLD_HEADINGS = tuple(
    f"{metres * 100:g} cm, {degrees:g} deg" for metres, degrees in THRESHOLDS
)
PLOTTED = THRESHOLD_NAMES[0]
SEVEN_SCENES_MAP = FrameSelection(0, 500)
SEVEN_SCENES_QUERIES = (500, 1000)  # start, stop
SEVEN_SCENES_RATES_HZ = (2.0, 1.0, 0.5)
# (sideways m, turn deg) of the synthetic query lap; the first is the default walk's.
SYNTHETIC_OFFSETS = ((0.15, 3.0), (0.25, 10.0), (0.5, 20.0), (1.0, 30.0))
# Localization settings compared (LocalizationConfig overrides).
LOCALIZATION_VARIANTS: list[tuple[str, dict]] = [
    ("single keyframe", {"tracking": {"enabled": False}}),
    ("local map (default)", {}),
]


@dataclass(frozen=True)
class ViewpointSequence:
    """A map and its queries.

    Attributes:
        name: Row label.
        dataset: The dataset folder (map and queries).
        map_frames, queries: Frames that build the map, and the queries.
        keyframes: The map's keyframe settings (``BuildConfig.keyframes``).
    """

    name: str
    dataset: Path
    map_frames: FrameSelection
    queries: FrameSelection
    keyframes: dict


@dataclass(frozen=True)
class Target:
    """One of the issue's targets: the share within ``threshold`` of every named sequence."""

    text: str
    sequences: tuple[str, ...]
    share: float
    threshold: str = PLOTTED
    note: str = ""
    # Why the figure does not measure what the target asks (never judged met or missed).
    invalid: str = ""


def seven_scenes_name(rate_hz: float) -> str:
    return f"7-Scenes, map {rate_hz:g} Hz"


def synthetic_name(lateral_m: float, yaw_deg: float) -> str:
    control = " (control)" if (lateral_m, yaw_deg) == SYNTHETIC_OFFSETS[0] else ""
    return f"room, lap 2 {lateral_m:g} m, {yaw_deg:g} deg{control}"


TARGETS = (
    Target(
        "synthetic offsets up to 0.5 m and 20 deg: >= 95 % within (10 cm, 10 deg)",
        tuple(synthetic_name(*offset) for offset in SYNTHETIC_OFFSETS[:3]),
        0.95,
    ),
    Target(
        "synthetic 1.0 m and 30 deg: >= 80 % within (10 cm, 10 deg)",
        (synthetic_name(*SYNTHETIC_OFFSETS[3]),),
        0.80,
        invalid="the room's 1.0 m lap folds across its loop, its median gap is not 1.0 m and "
        "30 deg (see --help): a wider scene is needed",
    ),
    Target(
        "7-Scenes split, 0.5 Hz map: >= 92 % within (10 cm, 10 deg)",
        (seven_scenes_name(0.5),),
        0.92,
    ),
)


# The viewpoint gap and the recall per bin: pure functions.


def nearest_keyframes(
    query_world_from_cam: np.ndarray, keyframe_world_from_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each query's nearest keyframe by camera-centre distance.

    Args:
        query_world_from_cam: (Q, 4, 4) query poses.
        keyframe_world_from_cam: (K, 4, 4) keyframe poses, K >= 1, same camera convention.

    Returns:
        (Q,) int64 keyframe index, (Q,) distance in metres, (Q,) angle between the query's
        and that keyframe's optical axes (the cameras' z) in degrees.
    """
    queries = np.asarray(query_world_from_cam, np.float64).reshape(-1, 4, 4)
    keyframes = np.asarray(keyframe_world_from_cam, np.float64).reshape(-1, 4, 4)
    gaps = queries[:, None, :3, 3] - keyframes[None, :, :3, 3]
    distances = np.linalg.norm(gaps, axis=2)
    nearest = np.argmin(distances, axis=1)
    axes, keyframe_axes = queries[:, :3, 2], keyframes[nearest, :3, 2]
    # atan2 of |cross| and dot: exact near 0 degrees, where arccos of the dot is not.
    sines = np.linalg.norm(np.cross(axes, keyframe_axes), axis=1)
    cosines = np.einsum("ij,ij->i", axes, keyframe_axes)
    angles = np.degrees(np.arctan2(sines, cosines))
    return nearest.astype(np.int64), distances[np.arange(len(queries)), nearest], angles


def bin_indices(values: np.ndarray, edges: Sequence[float]) -> np.ndarray:
    """(N,) bin of each value: i where ``edges[i] <= value < edges[i + 1]``, the last bin
    open above.

    Raises:
        ValueError: If a value is below ``edges[0]`` or not a number.
    """
    values = np.asarray(values, np.float64)
    if np.any(~(values >= edges[0])):
        raise ValueError(f"values below {edges[0]} or NaN cannot be binned")
    return np.searchsorted(np.asarray(edges, np.float64), values, side="right") - 1


def bin_label(edges: Sequence[float], index: int, unit: str) -> str:
    if index == len(edges) - 1:
        return f">= {edges[index]:g} {unit}"
    return f"[{edges[index]:g}, {edges[index + 1]:g}) {unit}"


def recall(members: np.ndarray, within: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """Queries among ``members`` (a boolean mask) and each threshold's share of them
    (None for no query)."""
    count = int(np.sum(members))
    shares = {
        name: float(np.mean(flags[members])) if count else None for name, flags in within.items()
    }
    return {"queries": count, **shares}


def recall_by_bin(
    values: np.ndarray, within: Mapping[str, np.ndarray], edges: Sequence[float], unit: str
) -> list[dict[str, Any]]:
    """Per bin of ``values``: its label and edges, queries and the share within each
    threshold (``within``: name -> (N,) bool, True for a query localized within it)."""
    bins = bin_indices(values, edges)
    return [
        {
            "bin": bin_label(edges, index, unit),
            "low": edges[index],
            "high": edges[index + 1] if index + 1 < len(edges) else None,
            **recall(bins == index, within),
        }
        for index in range(len(edges))
    ]


def recall_by_cell(
    distances_m: np.ndarray, angles_deg: np.ndarray, within: Mapping[str, np.ndarray]
) -> list[dict[str, Any]]:
    """The joint bins: one entry per (distance bin, angle bin)."""
    by_distance = bin_indices(distances_m, DISTANCE_EDGES_M)
    by_angle = bin_indices(angles_deg, ANGLE_EDGES_DEG)
    return [
        {
            "distance": bin_label(DISTANCE_EDGES_M, row, "m"),
            "angle": bin_label(ANGLE_EDGES_DEG, column, "deg"),
            **recall((by_distance == row) & (by_angle == column), within),
        }
        for row in range(len(DISTANCE_EDGES_M))
        for column in range(len(ANGLE_EDGES_DEG))
    ]


def viewpoint_recall(
    distances_m: np.ndarray, angles_deg: np.ndarray, within: Mapping[str, np.ndarray]
) -> dict[str, Any]:
    """Overall, by distance, by angle and by both."""
    return {
        "overall": recall(np.ones(len(distances_m), bool), within),
        "by_distance": recall_by_bin(distances_m, within, DISTANCE_EDGES_M, "m"),
        "by_angle": recall_by_bin(angles_deg, within, ANGLE_EDGES_DEG, "deg"),
        "by_distance_and_angle": recall_by_cell(distances_m, angles_deg, within),
    }


def judge_targets(rows: Sequence[dict], variant: str) -> list[dict[str, Any]]:
    """Each target, for one variant: the figure of each of its sequences that ran, and met
    (every one at or above the share), missed, or None when none of them ran."""
    verdicts = []
    for target in TARGETS:
        figures = {
            row["sequence"]: row["overall"][target.threshold]
            for row in rows
            if row["variant"] == variant and row["sequence"] in target.sequences
        }
        met = (
            None
            if not figures or target.invalid
            else all(f is not None and f >= target.share for f in figures.values())
        )
        verdicts.append(
            {
                "target": target.text,
                "variant": variant,
                "figures": figures,
                "met": met,
                "note": target.invalid or target.note,
                "invalid": bool(target.invalid),
            }
        )
    return verdicts


# Scoring a run.


@dataclass(frozen=True)
class ScoredQueries:
    """The queries with ground truth of a run.

    Attributes:
        frame_indices: (Q,) dataset indices.
        world_from_cam: (Q, 4, 4) ground truth, the colour camera's (as the map's keyframes).
        within: Threshold name -> (Q,) bool: localized within it (lost, dropped: False).
    """

    frame_indices: np.ndarray
    world_from_cam: np.ndarray
    within: dict[str, np.ndarray]


def score_queries(
    dataset: Dataset, selection: FrameSelection, results: Sequence[LocalizationResult]
) -> ScoredQueries:
    """Each selected frame with ground truth, and whether its estimate is within each of
    ``THRESHOLDS`` (errors in the dataset's pose convention, as ``evaluation`` takes them)."""
    estimates = {
        result.frame_index: result.world_from_cam
        for result in results
        if result.status is Status.OK and result.world_from_cam is not None
    }
    indices, truths = [], []
    for index in selection.indices(len(dataset)):
        truth = dataset.ground_truth(index)
        if truth is not None:
            indices.append(index)
            truths.append(truth)
    truth_poses = np.array(truths, np.float64).reshape(-1, 4, 4)
    found = np.array([index in estimates for index in indices], bool)
    translation = np.full(len(indices), np.inf)
    rotation = np.full(len(indices), np.inf)
    if found.any():
        localized = np.array([estimates[index] for index in indices if index in estimates])
        estimated = dataset.rig.dataset_pose(localized)
        translation[found], rotation[found] = pose_errors_of(estimated, truth_poses[found])
    within = {
        threshold_name(metres, degrees): (translation <= metres) & (rotation <= degrees)
        for metres, degrees in THRESHOLDS
    }
    return ScoredQueries(np.array(indices, np.int64), dataset.rig.color_pose(truth_poses), within)


# Running the sequences.


def build_map(sequence: ViewpointSequence, database: Path, progress: Progress) -> dict:
    """Build the sequence's map from ground truth; its landmarks, keyframe poses, time."""
    task = progress.add_task(f"map: {sequence.name}", total=None)

    def update(phase: str, done: int, total: int) -> None:
        progress.update(
            task, description=f"map: {sequence.name} ({phase})", completed=done, total=total
        )

    build = make_settings(BuildConfig, {"keyframes": sequence.keyframes})
    started = time.perf_counter()
    built = build_database(
        open_dataset(sequence.dataset), database, build, sequence.map_frames, progress=update
    )
    build_s = time.perf_counter() - started
    progress.remove_task(task)
    with LandmarkDatabase(database) as store:
        _, keyframe_poses = store.poses()  # the colour camera's
    return {"landmarks": built.landmarks, "keyframe_poses": keyframe_poses, "build_s": build_s}


def localize(
    sequence: ViewpointSequence,
    database: Path,
    overrides: dict,
    out: Path,
    progress: Progress,
) -> tuple[LocalizationRun, float]:
    """Localize the sequence's queries offline on the inline backend; the run and its time."""
    task = progress.add_task(f"localize: {sequence.name}", total=None)

    def update(done: int, total: int, _: LocalizationResult) -> None:
        progress.update(task, completed=done, total=total)

    config = make_settings(LocalizationConfig, merge(overrides, {"backend": {"name": "inline"}}))
    started = time.perf_counter()
    run = localize_dataset(
        sequence.dataset, database, out, config, sequence.queries, progress=update
    )
    seconds = time.perf_counter() - started
    progress.remove_task(task)
    return run, seconds


def run_sequence(
    sequence: ViewpointSequence,
    variants: Sequence[tuple[str, dict]],
    work: Path,
    progress: Progress,
) -> list[dict]:
    """One row per variant: the map, the viewpoint gaps of the queries and the recall;
    ``work``: a new folder for the map and the runs."""
    work.mkdir(parents=True)
    built = build_map(sequence, work / "map.db", progress)
    dataset = open_dataset(sequence.dataset)
    rows = []
    for number, (label, overrides) in enumerate(variants):
        run, localize_s = localize(
            sequence, work / "map.db", overrides, work / f"run-{number}", progress
        )
        scored = score_queries(dataset, sequence.queries, run.record.results)
        _, distances, angles = nearest_keyframes(scored.world_from_cam, built["keyframe_poses"])
        viewpoint = viewpoint_recall(distances, angles, scored.within)
        library = None if run.evaluation is None else run.evaluation.success_of_queries
        rows.append(
            {
                "sequence": sequence.name,
                "variant": label,
                "settings": overrides,
                "dataset": str(sequence.dataset),
                "map_frames": str(sequence.map_frames),
                "queries": str(sequence.queries),
                "keyframes": sequence.keyframes,
                "landmarks": built["landmarks"],
                "build_s": built["build_s"],
                "localize_s": localize_s,
                "distance_median_m": float(np.median(distances)),
                "angle_median_deg": float(np.median(angles)),
                # The library's own figures, which "overall" equals when every query has truth.
                "evaluation_success_of_queries": library,
                "agrees_with_evaluation": agrees(viewpoint["overall"], library),
                **viewpoint,
            }
        )
    return rows


def agrees(overall: dict, library: dict | None) -> bool:
    """Whether the overall shares equal ``evaluation``'s own (a check of the scoring)."""
    return library is not None and all(
        overall[name] is not None
        and library.get(name) is not None
        and abs(overall[name] - library[name]) < 1e-9
        for name in THRESHOLD_NAMES
    )


def seven_scenes_sequences(dataset: Path, queries: int) -> list[ViewpointSequence]:
    """The 7-Scenes split at each map rate; ``queries`` of the 500 (evenly thinned)."""
    start, stop = SEVEN_SCENES_QUERIES
    selection = FrameSelection(start, stop, max(1, (stop - start) // queries))
    return [
        ViewpointSequence(
            seven_scenes_name(rate), dataset, SEVEN_SCENES_MAP, selection, {"rate_hz": rate}
        )
        for rate in SEVEN_SCENES_RATES_HZ
    ]


def synthetic_sequence(
    work: Path, lateral_m: float, yaw_deg: float, progress: Progress
) -> ViewpointSequence:
    """Render the room with its query lap offset; lap 1 maps at 2 Hz, lap 2 queries."""
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings.at_size(
        320,
        240,
        scene="room",
        fps=15.0,
        lap_seconds=24.0,
        laps=2,
        query_lateral_m=lateral_m,
        query_yaw_deg=yaw_deg,
    )
    name = synthetic_name(lateral_m, yaw_deg)
    task = progress.add_task(f"render: {name}", total=None)
    folder = work / f"room-{lateral_m:g}-{yaw_deg:g}"
    summary = synthesize(
        folder,
        settings,
        lambda done, total: progress.update(task, completed=done, total=total),
    )
    progress.remove_task(task)
    lap = summary.lap_start_indices[1]
    return ViewpointSequence(
        name, folder, FrameSelection(0, lap), FrameSelection(lap, summary.frames), {"rate_hz": 2.0}
    )


# Output: tables, targets, plot.


def print_sequence(console: Console, row: dict) -> None:
    table = Table(
        title=f"{row['sequence']}: {row['variant']} ({row['landmarks']} keyframes, queries "
        f"{row['queries']}; median gap {row['distance_median_m']:.2f} m, "
        f"{row['angle_median_deg']:.1f} deg)"
    )
    table.add_column("nearest keyframe")
    for column in ("queries", *THRESHOLD_HEADINGS):
        table.add_column(column, justify="right")
    for section in ("by_distance", "by_angle"):
        for bin_ in row[section]:
            table.add_row(Text(bin_["bin"]), *recall_cells(bin_))  # Text: "[" is no markup
        table.add_section()
    table.add_row("all", *recall_cells(row["overall"]))
    console.print(table)


def recall_cells(counts: dict) -> list[str]:
    """Queries and each threshold's share, as table cells."""
    return [str(counts["queries"]), *(cell(counts[name], ".1%") for name in THRESHOLD_NAMES)]


def print_summary(console: Console, rows: Sequence[dict], verdicts: Sequence[dict]) -> None:
    table = Table(title="all sequences")
    table.add_column("sequence")
    table.add_column("variant")
    for column in ("keyframes", "median gap m", "median gap deg", "queries", *THRESHOLD_HEADINGS):
        table.add_column(column, justify="right")
    table.add_column("localize s", justify="right")
    table.add_column("= evaluation")
    for row in rows:
        table.add_row(
            row["sequence"],
            row["variant"],
            str(row["landmarks"]),
            f"{row['distance_median_m']:.2f}",
            f"{row['angle_median_deg']:.1f}",
            *recall_cells(row["overall"]),
            f"{row['localize_s']:.0f}",
            "yes" if row["agrees_with_evaluation"] else "NO",
        )
    console.print(table)
    for verdict in verdicts:
        console.print(verdict_line(verdict), markup=False)


def verdict_line(verdict: dict) -> str:
    """``target met: ...`` (or missed, not run, not measured) with the figures."""
    state = {True: "met", False: "missed", None: "not run"}[verdict["met"]]
    state = "not measured" if verdict["invalid"] else state
    figures = ", ".join(f"{name} {share:.1%}" for name, share in verdict["figures"].items())
    note = f" ({verdict['note']})" if verdict["note"] else ""
    return f"target {state}: {verdict['target']} [{verdict['variant']}] {figures}{note}"


def markdown_table(data: dict) -> list[str]:
    """The docs' table of a run's JSON (bench/doc_figures.py renders it): per sequence and
    variant, the median gap, the recall over all queries and per angle bin (within 10 cm,
    10 deg); then the targets."""
    angle_bins = [entry["bin"] for entry in data["sequences"][0]["by_angle"]]
    columns = [
        "sequence",
        "variant",
        "keyframes",
        "median gap",
        "within 10 cm, 10 deg / 5 cm, 5 deg",
        *(f"10 cm at {label}" for label in angle_bins),
    ]
    rows = []
    for row in data["sequences"]:
        overall = row["overall"]
        rows.append(
            [
                row["sequence"],
                row["variant"],
                str(row["landmarks"]),
                f"{row['distance_median_m']:.2f} m, {row['angle_median_deg']:.1f} deg",
                f"{overall[PLOTTED]:.1%} / {overall[THRESHOLD_NAMES[1]]:.1%} "
                f"({overall['queries']})",
                *(
                    "-" if entry[PLOTTED] is None else f"{entry[PLOTTED]:.1%} ({entry['queries']})"
                    for entry in row["by_angle"]
                ),
            ]
        )
    lines = markdown(columns, rows)
    return [*lines, "", *(f"- {verdict_line(verdict)}" for verdict in data["targets"])]


def plot_recall(path: Path, rows: Sequence[dict]) -> Path:
    """Recall within (10 cm, 10 deg) against the distance and the angle to the nearest
    keyframe, one line per sequence and variant; empty bins are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, panels = plt.subplots(1, 2, figsize=(13, 5.5), dpi=110, sharey=True)
    styles = ("-", "--", ":", "-.")
    variants = list(dict.fromkeys(row["variant"] for row in rows))
    for panel, section, edges, unit in (
        (panels[0], "by_distance", DISTANCE_EDGES_M, "m"),
        (panels[1], "by_angle", ANGLE_EDGES_DEG, "deg"),
    ):
        for row in rows:
            points = [
                (index, bin_[PLOTTED] * 100)
                for index, bin_ in enumerate(row[section])
                if bin_[PLOTTED] is not None
            ]
            if points:
                x, y = zip(*points, strict=True)
                style = styles[variants.index(row["variant"]) % len(styles)]
                panel.plot(x, y, style, marker="o", label=f"{row['sequence']}: {row['variant']}")
        panel.set_xticks(range(len(edges)), [bin_label(edges, i, unit) for i in range(len(edges))])
        panel.set_xlabel(f"{'distance' if unit == 'm' else 'angle'} to the nearest map keyframe")
        panel.grid(alpha=0.3)
    panels[0].set_ylabel("queries within (10 cm, 10 deg), %")
    panels[0].set_ylim(0, 102)
    figure.suptitle("Recall against the viewpoint gap to the map")
    figure.tight_layout(rect=(0, 0.16, 1, 1))  # the legend goes below both panels
    handles, labels = panels[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    plt.close(figure)
    return path


# The command line.


def parse_setting(text: str) -> dict:
    """``SECTION.KEY=VALUE`` as nested overrides; VALUE is JSON where it parses (numbers,
    true, null, lists), else a string.

    Raises:
        ValueError: If the text is not of that form or the section is not one of
            ``LocalizationConfig``'s.
    """
    dotted, equals, value = text.partition("=")
    section, dot, key = dotted.strip().partition(".")
    if not equals or not dot or not key:
        raise ValueError(f"--setting {text!r} is not SECTION.KEY=VALUE")
    if section not in LocalizationConfig.model_fields:
        known = ", ".join(LocalizationConfig.model_fields)
        raise ValueError(f"--setting {text!r}: no section {section!r}; known: {known}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return {section: {key: parsed}}


def variants_of(settings: Sequence[str]) -> list[tuple[str, dict]]:
    """``LOCALIZATION_VARIANTS``, and one more with the ``--setting`` overrides if any.

    Raises:
        ValueError: On a malformed setting; ConfigError on an invalid one.
    """
    if not settings:
        return list(LOCALIZATION_VARIANTS)
    overrides: dict = {}
    for text in settings:
        overrides = merge(overrides, parse_setting(text))
    make_settings(LocalizationConfig, overrides)  # invalid values fail now, not after a map
    return [*LOCALIZATION_VARIANTS, (" ".join(settings), overrides)]


def arguments() -> argparse.Namespace:
    first, _, rest = __doc__.partition("\n")
    parser = argparse.ArgumentParser(
        description=first, epilog=rest, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--dataset",
        type=Path,
        default=DEFAULT_DATASET,
        help="7-Scenes redkitchen; default: %(default)s",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("bench/results/viewpoint.json"),
        help="the results (JSON); default: %(default)s",
    )
    parser.add_argument("--plot", type=Path, help="PNG; default: beside --out (.png)")
    parser.add_argument("--no-7scenes", action="store_true", help="skip the 7-Scenes split")
    parser.add_argument("--no-synth", action="store_true", help="skip the synthetic room")
    parser.add_argument(
        "--queries",
        type=int,
        default=500,
        help="7-Scenes queries of the 500, evenly thinned (default: all)",
    )
    parser.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="localization setting of one more variant (repeatable)",
    )
    args = parser.parse_args()
    if not 1 <= args.queries <= 500:
        parser.error(f"--queries {args.queries}: from 1 to 500")
    try:
        args.variants = variants_of(args.setting)
    except (ValueError, ConfigError) as error:
        parser.error(str(error))
    return args


def run_all(args: argparse.Namespace, work: Path, console: Console) -> list[dict]:
    """Every sequence asked for, its tables printed as it finishes."""
    rows: list[dict] = []

    def run(sequence: ViewpointSequence, progress: Progress) -> None:
        folder = work / f"sequence-{len(rows):02d}"
        for row in run_sequence(sequence, args.variants, folder, progress):
            print_sequence(console, row)
            rows.append(row)

    with Progress(console=console, transient=True) as progress:
        if not args.no_7scenes:
            for sequence in seven_scenes_sequences(args.dataset, args.queries):
                run(sequence, progress)
        if not args.no_synth:
            for lateral_m, yaw_deg in SYNTHETIC_OFFSETS:  # rendered one at a time
                run(synthetic_sequence(work, lateral_m, yaw_deg, progress), progress)
    return rows


def main() -> None:
    args = arguments()
    console = Console(width=200)
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cloudvslam-viewpoint-") as folder:
        rows = run_all(args, Path(folder), console)
    verdicts = [verdict for label, _ in args.variants for verdict in judge_targets(rows, label)]
    print_summary(console, rows, verdicts)
    plot = plot_recall(args.plot or args.out.with_suffix(".png"), rows)
    kernels = describe_kernels()
    report = {
        **provenance("matplotlib"),
        "cpu": {"model": kernels.cpu_model, "simd_flags": kernels.simd_flags},
        "bins": {"distance_edges_m": DISTANCE_EDGES_M, "angle_edges_deg": ANGLE_EDGES_DEG},
        "variants": args.variants,
        "sequences": rows,
        "targets": verdicts,
        "plot": str(plot),
        "wall_s": time.perf_counter() - started,
    }
    write_json(args.out, report)
    console.print(f"machine: {report['machine']['cpu']}; {report['wall_s']:.0f} s")
    console.print(f"written to {args.out} and {plot}")


if __name__ == "__main__":
    main()
