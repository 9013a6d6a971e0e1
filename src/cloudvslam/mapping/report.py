"""What the command line shows of a mapping run, and its settings from a file.

The CLI prints these lines; the library itself never prints.
"""

from __future__ import annotations

from pathlib import Path

from cloudvslam.config import load_config_file, make_settings
from cloudvslam.mapping.mapper import MapResult
from cloudvslam.mapping.plot import plot_map
from cloudvslam.mapping.settings import MappingConfig, MappingSettings


def settings_from_file(path: Path | None) -> MappingSettings:
    """The ``[mapping]`` section of a TOML or JSON settings file (defaults without one).

    Raises:
        ConfigError: If the file cannot be read or a value is invalid.
    """
    layers = [load_config_file(path)] if path else []
    return make_settings(MappingConfig, *layers).mapping


def summary_lines(result: MapResult) -> list[str]:
    """One line per phase: tracking, loops, optimization, and the time each took."""
    summary = result.summary
    tracking = summary.tracking
    seconds = summary.seconds
    edges = ", ".join(f"{count} {kind}" for kind, count in sorted(summary.edges.items()))
    return [
        f"tracking: {summary.frames} frames, {summary.keyframes} keyframes, "
        f"{tracking.failures} tracking failures ({tracking.recovered_by_promotion} recovered "
        f"by a new keyframe, {tracking.relocalized} relocalized), {tracking.lost} lost, "
        f"{tracking.gaps} gaps, {tracking.repeated_images} repeated images (no keyframes) "
        f"in {seconds.get('tracking', 0.0):.1f} s",
        f"loops: {summary.loops_accepted} accepted of {summary.loops_verified} candidates "
        f"verified, {summary.loops_down_weighted} down-weighted by the robust loss, "
        f"in {seconds.get('loop detection', 0.0):.1f} s",
        f"pose graph: {edges} ({summary.edges_refined_by_depth} refined on depth); "
        f"information x{summary.information_scale:.3g}, "
        f"{summary.optimization_iterations} iterations in "
        f"{seconds.get('optimization', 0.0):.2f} s",
    ]


def write_mapping_report(result: MapResult, plot_path: Path) -> list[str]:
    """Write the top-down plot of the map and return the summary lines (with its path)."""
    plot_map(plot_path, result)
    return [*summary_lines(result), f"plot: {plot_path}"]
