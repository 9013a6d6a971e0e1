"""Commands that make and inspect data: synthetic scenes, databases (build, add, index, info,
export)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.table import Table

from cloudvslam.cli.common import (
    console,
    error_console,
    frame_progress,
    phase_progress,
    say,
)
from cloudvslam.flags import (
    ConfigOption,
    DatasetFlags,
    FramesOption,
    IntrinsicsOption,
    dataset_options,
    parse_intrinsics,
    parse_selection,
)
from cloudvslam.synth import SynthSettings

if TYPE_CHECKING:
    from cloudvslam.mapping.mapper import MapResult
    from cloudvslam.outputs import InputPaths


def _map_plot_help(beside: str) -> str:
    """The help of ``--plot``; ``beside``: the default's name next to ``map.db``."""
    return (
        "Where the top-down plot of a map made from the images goes (written with --poses "
        f"slam, or auto without ground truth); default: beside the database, map.db -> {beside}."
        " An existing plot is replaced only with --force."
    )


_SYNTH = SynthSettings()  # the one home of synth's defaults, shown by its --help


def synth(
    out: Annotated[Path, typer.Argument(help="Folder to write the sequence to (TUM layout).")],
    scene: Annotated[str, typer.Option(help="room, corridor or building.")] = _SYNTH.scene,
    seed: Annotated[
        int, typer.Option(help="Random seed; the same seed gives the same files.")
    ] = _SYNTH.seed,
    laps: Annotated[int, typer.Option(help="Times the path passes the same places.")] = _SYNTH.laps,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = _SYNTH.width,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = _SYNTH.height,
    fps: Annotated[float, typer.Option(help="Frames per second.")] = _SYNTH.fps,
    lap_seconds: Annotated[
        float | None, typer.Option(help="Duration of one lap (scene default if unset).")
    ] = _SYNTH.lap_seconds,
    size: Annotated[
        int, typer.Option(help="Scale of the building scene (segments).")
    ] = _SYNTH.size,
    color_format: Annotated[
        str, typer.Option(help="Colour files: jpg (JPEG at quality 95) or png (lossless).")
    ] = _SYNTH.color_format,
    query_lateral_m: Annotated[
        float,
        typer.Option(
            help="How far the second lap (the queries) runs beside the first, metres, "
            "positive to the left; later laps alternate sides."
        ),
    ] = _SYNTH.query_lateral_m,
    query_yaw_deg: Annotated[
        float,
        typer.Option(
            help="How far the second lap is turned from the first, degrees, positive to the "
            "left; later laps alternate."
        ),
    ] = _SYNTH.query_yaw_deg,
    force: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
) -> None:
    """Render a synthetic indoor RGB-D sequence with ground truth (TUM layout)."""
    from cloudvslam.outputs import SYNTHETIC_SCENE, check_output, output_folder
    from cloudvslam.synth import synthesize

    check_output(out, force, SYNTHETIC_SCENE)  # before the settings are worked out

    settings = SynthSettings.at_size(  # the default field of view at any size
        width,
        height,
        scene=scene,
        seed=seed,
        laps=laps,
        fps=fps,
        lap_seconds=lap_seconds,
        size=size,
        color_format=color_format,
        query_lateral_m=query_lateral_m,
        query_yaw_deg=query_yaw_deg,
    )
    with (
        output_folder(out, force, SYNTHETIC_SCENE) as staging,
        frame_progress("rendering") as update,
    ):
        summary = synthesize(staging, settings, progress=update)
    console.print(
        f"wrote {summary.frames} frames ({summary.duration_s:.1f} s, "
        f"{summary.path_length_m:.1f} m path, "
        f"laps start at frames {list(summary.lap_start_indices)}) to {out}"
    )


@dataset_options
def build_db(
    dataset: Annotated[
        Path, typer.Argument(help="Dataset: TUM RGB-D or 7-Scenes folder, ROS 1 or ROS 2 bag.")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Database file to write.")],
    reading: DatasetFlags,
    plot: Annotated[Path | None, typer.Option(help=_map_plot_help("map.map.png"))] = None,
    frames: FramesOption = None,
    rate: Annotated[
        float | None, typer.Option(help="Keyframes per second (default 2, the paper's).")
    ] = None,
    features: Annotated[int | None, typer.Option(help="ORB features per image.")] = None,
    scale_factor: Annotated[float | None, typer.Option(help="ORB pyramid scale factor.")] = None,
    levels: Annotated[int | None, typer.Option(help="ORB pyramid levels.")] = None,
    downscale: Annotated[
        float | None, typer.Option(help="Resize images by this factor first.")
    ] = None,
    preset: Annotated[
        str, typer.Option(help="Named settings preset: default, fast, accurate.")
    ] = "default",
    config: ConfigOption = None,
    intrinsics: IntrinsicsOption = None,
    force: Annotated[bool, typer.Option(help="Overwrite an existing database.")] = False,
    poses: Annotated[
        str,
        typer.Option(
            help="Keyframe poses: auto (gt where most selected frames have ground truth, else "
            "slam), gt, "
            "slam (mapped from the images and depth) or tf (a bag's /tf chain)."
        ),
    ] = "auto",
    level: Annotated[
        str,
        typer.Option(
            help="Make a slam map z-up (x/y on the floor, the first camera's heading as x): "
            "trajectory (plane of the camera path), floor (dominant plane of the map points "
            "below the cameras), none (the first camera's optical frame), or auto "
            "(trajectory, else floor, else none). gt and tf maps keep the dataset's world."
        ),
    ] = "auto",
) -> None:
    """Phase 1: build the landmark database from keyframes of the first pass."""
    from cloudvslam import config as settings_module
    from cloudvslam.building import build_database
    from cloudvslam.database.writer import is_landmark_database
    from cloudvslam.datasets import open_dataset
    from cloudvslam.mapping.report import settings_from_file
    from cloudvslam.outputs import check_output_file

    inputs = (dataset, config, reading.rig)
    check_output_file(out, force, inputs, is_landmark_database, "landmark database")
    plot = plot or out.with_suffix(".map.png")
    if poses != "gt":  # only a map made from the images (or /tf) has a plot
        check_output_file(plot, force, (*inputs, out), kind="map plot")
    flags: dict = {"features": {}, "keyframes": {}}
    for section, key, value in (
        ("features", "n_features", features),
        ("features", "scale_factor", scale_factor),
        ("features", "n_levels", levels),
        ("features", "downscale", downscale),
        ("keyframes", "rate_hz", rate),
    ):
        if value is not None:
            flags[section][key] = value
    build_config = settings_module.make_settings(
        settings_module.BuildConfig,
        settings_module.preset(preset),
        settings_module.load_config_file(config) if config else {},
        flags,
    )
    selection = parse_selection(frames)  # flags are checked before any work
    mapping = settings_from_file(config)
    source = open_dataset(dataset, parse_intrinsics(intrinsics), **reading.open_options())
    with phase_progress() as update:
        summary = build_database(
            source,
            out,
            build_config,
            selection,
            force,
            update,
            poses=poses,
            mapping=mapping,
            level=level,
        )
    console.print(
        f"poses: {summary.pose_source}"
        + (f" ({summary.pose_source_reason})" if summary.pose_source_reason else "")
    )
    if summary.levelling is not None:
        console.print(f"map frame: {describe_map_frame(summary.levelling.metadata())}")
    console.print(
        f"wrote {summary.landmarks} landmarks from {summary.keyframes} keyframes "
        f"({summary.frames_considered} frames considered, vocabulary of "
        f"{summary.vocabulary_words} words) to {summary.path} in {summary.seconds:.1f} s"
    )
    if summary.mapping is not None:
        _report_mapping(summary.mapping, plot, force, (*inputs, out))
    _report_skipped(summary.skipped)


def _report_mapping(mapping: MapResult, plot: Path, force: bool, inputs: InputPaths) -> None:
    """The mapping summary lines, and its plot written by the output rule (``output_file``)."""
    from cloudvslam.mapping.plot import plot_map
    from cloudvslam.mapping.report import summary_lines
    from cloudvslam.outputs import output_file

    with output_file(plot, force, inputs) as temporary:
        drawn = temporary.with_name(temporary.name + ".png")  # matplotlib's format: the suffix
        try:
            plot_map(drawn, mapping)
            os.replace(drawn, temporary)
        finally:
            drawn.unlink(missing_ok=True)
    for line in summary_lines(mapping):
        console.print(line)
    console.print(f"plot: {plot}")


def describe_map_frame(map_frame: dict) -> str:
    """One line on a database's ``map_frame`` metadata entry (``mapping.level``)."""
    if not map_frame:
        return "not recorded (an older database)"
    if map_frame.get("frame") == "dataset":
        return f"the dataset's world ({map_frame.get('poses', '?')} poses)"
    notes = "; ".join(map_frame.get("notes", []))
    if map_frame.get("method") == "none":
        return f"the first keyframe's optical frame (not levelled{': ' + notes if notes else ''})"
    up = " ".join(f"{value:.3f}" for value in map_frame.get("up_in_mapped", []))
    line = (
        f"levelled by {map_frame['method']} (requested {map_frame.get('requested', '?')}): "
        f"up in the first keyframe's frame {up}, residual {map_frame.get('residual_m', 0):.3f} m, "
        f"quality {map_frame.get('quality', 0):.3f}"
    )
    if map_frame.get("method") == "trajectory":
        line += f", tilt bound {map_frame.get('tilt_bound_deg', 0):.1f} deg"
    return line + (f" ({notes})" if notes else "")


def _report_skipped(skipped: list[str]) -> None:
    for reason in skipped:
        say(error_console, "skipped", "yellow", reason)


@dataset_options
def db_add(
    database: Annotated[Path, typer.Argument(help="Existing database file.")],
    dataset: Annotated[Path, typer.Argument(help="Dataset with the new pass.")],
    reading: DatasetFlags,
    frames: FramesOption = None,
    rate: Annotated[
        float | None, typer.Option(help="Keyframes per second (the database's).")
    ] = None,
    intrinsics: IntrinsicsOption = None,
    poses: Annotated[
        str,
        typer.Option(
            help="Keyframe poses: auto, gt, slam (relocalized in the map, then mapped) or tf."
        ),
    ] = "auto",
    config: ConfigOption = None,
    plot: Annotated[Path | None, typer.Option(help=_map_plot_help("map.add.map.png"))] = None,
    force: Annotated[
        bool, typer.Option(help="Replace an existing --plot (the database is extended in place).")
    ] = False,
) -> None:
    """Add keyframes of another pass; the retrieval index is updated, not rebuilt."""
    from cloudvslam.building import add_to_database
    from cloudvslam.datasets import open_dataset
    from cloudvslam.mapping.report import settings_from_file
    from cloudvslam.outputs import check_output_file

    inputs = (database, dataset, config, reading.rig)
    plot = plot or database.with_suffix(".add.map.png")
    if poses != "gt":  # only a map made from the images (or /tf) has a plot
        check_output_file(plot, force, inputs, kind="map plot")
    selection = parse_selection(frames)
    mapping = settings_from_file(config)
    source = open_dataset(dataset, parse_intrinsics(intrinsics), **reading.open_options())
    with phase_progress() as update:
        summary = add_to_database(
            source, database, selection, rate, update, poses=poses, mapping=mapping
        )
    console.print(
        f"poses: {summary.pose_source}"
        + (f" ({summary.pose_source_reason})" if summary.pose_source_reason else "")
    )
    console.print(
        f"added {summary.landmarks} landmarks from {summary.keyframes} keyframes to "
        f"{summary.path} in {summary.seconds:.1f} s"
    )
    if summary.mapping is not None:
        _report_mapping(summary.mapping, plot, force, inputs)
    _report_skipped(summary.skipped)


def db_index(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    branching: Annotated[
        int | None, typer.Option(help="Children per vocabulary node [vocabulary.branching].")
    ] = None,
    depth: Annotated[
        int | None, typer.Option(help="Vocabulary levels, 0: from the map size [vocabulary.depth].")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of the training sample.")] = None,
    config: ConfigOption = None,
) -> None:
    """Retrain the vocabulary on the database's own descriptors and re-index every landmark."""
    from cloudvslam import config as settings_module
    from cloudvslam.database import reindex_database

    flags = {
        key: value
        for key, value in (("branching", branching), ("depth", depth), ("seed", seed))
        if value is not None
    }
    settings = settings_module.make_settings(
        settings_module.BuildConfig,
        settings_module.load_config_file(config) if config else {},
        {"vocabulary": flags},
    ).vocabulary
    with phase_progress() as update:
        vocabulary = reindex_database(database, settings, progress=update)
    console.print(
        f"{database}: vocabulary of {vocabulary.num_words} words "
        f"(k={vocabulary.branching}, L={vocabulary.depth}); all landmarks indexed"
    )


def db_info(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Counts, spatial extent and settings of a database."""
    from dataclasses import asdict

    from cloudvslam.assembly import describe_camera
    from cloudvslam.building import describe_database
    from cloudvslam.types import Camera

    info = describe_database(database)
    if as_json:
        console.print_json(json.dumps(asdict(info), default=str))
        return
    table = Table(title=str(info.path), show_header=False)
    rows = [
        ("schema version", info.schema_version),
        ("landmarks", str(info.landmarks)),
        ("keypoints", f"{info.keypoints_total} ({info.keypoints_mean:.0f} per landmark)"),
        ("landmarks with depth", f"{info.with_depth_share:.0%}"),
        ("keypoints with a 3D point", f"{info.points_share:.0%}"),
        ("extent min x y z (m)", " ".join(f"{v:.3f}" for v in info.extent_min_xyz)),
        ("extent max x y z (m)", " ".join(f"{v:.3f}" for v in info.extent_max_xyz)),
        ("time span (s)", f"{info.time_span_s:.1f}"),
        # As a refused query names them (assembly.check_query_camera).
        ("cameras", "; ".join(describe_camera(Camera(**camera)) for camera in info.cameras)),
        ("features", ", ".join(f"{k}={v}" for k, v in info.features.items())),
        ("keyframes", ", ".join(f"{k}={v}" for k, v in info.keyframes.items())),
        ("source", ", ".join(f"{k}={v}" for k, v in info.source.items())),
        ("map frame", describe_map_frame(info.map_frame)),
        ("file size", f"{info.file_bytes / 1e6:.1f} MB"),
        (
            "retrieval vocabulary",
            f"{info.vocabulary_words} words ({info.vocabulary_shape}), "
            f"{info.indexed_landmarks} landmarks indexed"
            if info.vocabulary_words
            else "none (cloudvslam db index builds one)",
        ),
    ]
    table.add_column("setting")
    table.add_column("value", overflow="fold")  # a long path whole, over lines, never cut
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)


def db_export_poses(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    out: Annotated[Path, typer.Argument(help="Trajectory file to write (TUM format).")],
    force: Annotated[bool, typer.Option(help="Replace an existing file.")] = False,
) -> None:
    """Write the keyframe poses of a database as a TUM trajectory."""
    from cloudvslam.database.export import export_poses

    count = export_poses(database, out, force)
    console.print(f"wrote {count} keyframe poses to {out}")
