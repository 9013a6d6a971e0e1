"""The ``cloudvslam`` command line: one typer app; heavy imports happen inside the commands.

Library code raises ``CloudVslamError`` subclasses; this module turns them into one red line
and exit code 1 (evo's ``launch()`` pattern).
"""

from __future__ import annotations

import json
import logging
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from cloudvslam.backends.ray.cli import app as cluster_app
from cloudvslam.errors import CloudVslamError, ConfigError
from cloudvslam.flags import (
    ConfigOption,
    FramesOption,
    IntrinsicsOption,
    parse_intrinsics,
    parse_selection,
)
from cloudvslam.ros.cli import app as ros_app

if TYPE_CHECKING:
    from cloudvslam.evaluation import Evaluation

app = typer.Typer(
    name="cloudvslam",
    help="Realtime visual localization against a landmark database, searched by parallel workers.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
db_app = typer.Typer(help="Inspect, extend and index landmark databases.", no_args_is_help=True)
app.add_typer(db_app, name="db")
# Front-ends in their own modules; importing them imports neither rospy nor ray.
app.add_typer(ros_app, name="ros")
app.add_typer(cluster_app, name="cluster")

console = Console()
error_console = Console(stderr=True)


@app.callback()
def _configure(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
) -> None:
    from rich.logging import RichHandler

    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=error_console, show_path=False)],
    )


@contextmanager
def _progress(description: str, total: int | None = None):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[status]}"),
        console=error_console,
        transient=False,
    ) as progress:
        task = progress.add_task(description, total=total, status="")

        def update(done: int, total: int, *extra: Any) -> None:
            status = ""
            if extra and hasattr(extra[0], "status"):
                result = extra[0]
                status = f"{result.status.value} {result.stage.value} {result.inliers} inliers"
            progress.update(task, completed=done, total=total, status=status)

        yield update


@contextmanager
def _phase_progress():
    """A progress display for work in phases, updated as ``update(phase, done, total)``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=error_console,
    ) as progress:
        tasks: dict[str, Any] = {}

        def update(phase: str, done: int, total: int) -> None:
            if phase not in tasks:
                tasks[phase] = progress.add_task(phase, total=total)
            progress.update(tasks[phase], completed=done, total=total)

        yield update


@app.command()
def synth(
    out: Annotated[Path, typer.Argument(help="Folder to write the sequence to (TUM layout).")],
    scene: Annotated[str, typer.Option(help="room, corridor or building.")] = "room",
    seed: Annotated[int, typer.Option(help="Random seed; the same seed gives the same files.")] = 0,
    laps: Annotated[int, typer.Option(help="Times the path passes the same places.")] = 2,
    width: Annotated[int, typer.Option(help="Image width in pixels.")] = 640,
    height: Annotated[int, typer.Option(help="Image height in pixels.")] = 480,
    fps: Annotated[float, typer.Option(help="Frames per second.")] = 30.0,
    lap_seconds: Annotated[
        float | None, typer.Option(help="Duration of one lap (scene default if unset).")
    ] = None,
    size: Annotated[int, typer.Option(help="Scale of the building scene (segments).")] = 1,
    force: Annotated[bool, typer.Option(help="Replace an existing folder.")] = False,
) -> None:
    """Render a synthetic indoor RGB-D sequence with ground truth (TUM layout)."""
    from cloudvslam.outputs import output_folder
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings(
        scene=scene,
        seed=seed,
        laps=laps,
        width=width,
        height=height,
        fps=fps,
        lap_seconds=lap_seconds,
        size=size,
    )
    with output_folder(out, force, "synthetic scene") as staging, _progress("rendering") as update:
        summary = synthesize(staging, settings, progress=update)
    console.print(
        f"wrote {summary.frames} frames ({summary.duration_s:.1f} s, "
        f"{summary.path_length_m:.1f} m path, "
        f"laps start at frames {list(summary.lap_start_indices)}) to {out}"
    )


@app.command("build-db")
def build_db(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder (TUM RGB-D or 7-Scenes layout).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Database file to write.")],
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
            help="Keyframe poses: auto (gt where the dataset has ground truth, else slam), gt, "
            "slam (mapped from the images and depth) or tf (a bag's /tf chain)."
        ),
    ] = "auto",
) -> None:
    """Phase 1: build the landmark database from keyframes of the first pass."""
    from cloudvslam import config as settings_module
    from cloudvslam.database import build_database
    from cloudvslam.datasets import open_dataset
    from cloudvslam.mapping.report import settings_from_file, write_mapping_report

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
    source = open_dataset(dataset, parse_intrinsics(intrinsics))
    with _phase_progress() as update:
        summary = build_database(
            source, out, build_config, selection, force, update, poses=poses, mapping=mapping
        )
    console.print(
        f"poses: {summary.pose_source}" + (" (chosen by auto)" if poses == "auto" else "")
    )
    console.print(
        f"wrote {summary.landmarks} landmarks from {summary.keyframes} keyframes "
        f"({summary.frames_considered} frames considered, vocabulary of "
        f"{summary.vocabulary_words} words) to {summary.path} in {summary.seconds:.1f} s"
    )
    if summary.mapping is not None:
        for line in write_mapping_report(summary.mapping, out.with_suffix(".map.png")):
            console.print(line)
    _report_skipped(summary.skipped)


def _report_skipped(skipped: list[str]) -> None:
    for reason in skipped:
        error_console.print(f"[yellow]skipped[/] {reason}")


@db_app.command("add")
def db_add(
    database: Annotated[Path, typer.Argument(help="Existing database file.")],
    dataset: Annotated[Path, typer.Argument(help="Dataset with the new pass.")],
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
) -> None:
    """Add keyframes of another pass; the retrieval index is updated, not rebuilt."""
    from cloudvslam.database import add_to_database
    from cloudvslam.datasets import open_dataset
    from cloudvslam.mapping.report import settings_from_file, write_mapping_report

    selection = parse_selection(frames)
    mapping = settings_from_file(config)
    source = open_dataset(dataset, parse_intrinsics(intrinsics))
    with _phase_progress() as update:
        summary = add_to_database(
            source, database, selection, rate, update, poses=poses, mapping=mapping
        )
    console.print(
        f"poses: {summary.pose_source}" + (" (chosen by auto)" if poses == "auto" else "")
    )
    console.print(
        f"added {summary.landmarks} landmarks from {summary.keyframes} keyframes to "
        f"{summary.path} in {summary.seconds:.1f} s"
    )
    if summary.mapping is not None:
        for line in write_mapping_report(summary.mapping, database.with_suffix(".add.map.png")):
            console.print(line)
    _report_skipped(summary.skipped)


@db_app.command("index")
def db_index(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    branching: Annotated[int, typer.Option(help="Children per vocabulary node.")] = 10,
    depth: Annotated[int, typer.Option(help="Vocabulary levels (0: from the map size).")] = 0,
    seed: Annotated[int, typer.Option(help="Seed of the training sample.")] = 0,
) -> None:
    """Retrain the vocabulary on the database's own descriptors and re-index every landmark."""
    from cloudvslam.config import VocabularySettings
    from cloudvslam.database import reindex_database

    settings = VocabularySettings(branching=branching, depth=depth, seed=seed)
    with _phase_progress() as update:
        vocabulary = reindex_database(database, settings, progress=update)
    console.print(
        f"{database}: vocabulary of {vocabulary.num_words} words "
        f"(k={vocabulary.branching}, L={vocabulary.depth}); all landmarks indexed"
    )


@db_app.command("info")
def db_info(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Counts, spatial extent and settings of a database."""
    from dataclasses import asdict

    from cloudvslam.database import describe_database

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
        (
            "cameras",
            "; ".join(
                f"{c['width']}x{c['height']} f={c['fx']:.1f},{c['fy']:.1f} "
                f"c={c['cx']:.1f},{c['cy']:.1f}"
                for c in info.cameras
            ),
        ),
        ("features", ", ".join(f"{k}={v}" for k, v in info.features.items())),
        ("keyframes", ", ".join(f"{k}={v}" for k, v in info.keyframes.items())),
        ("source", ", ".join(f"{k}={v}" for k, v in info.source.items())),
        ("file size", f"{info.file_bytes / 1e6:.1f} MB"),
        (
            "retrieval vocabulary",
            f"{info.vocabulary_words} words ({info.vocabulary_shape}), "
            f"{info.indexed_landmarks} landmarks indexed"
            if info.vocabulary_words
            else "none (cloudvslam db index builds one)",
        ),
    ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)


@db_app.command("export-poses")
def db_export_poses(
    database: Annotated[Path, typer.Argument(help="Database file.")],
    out: Annotated[Path, typer.Argument(help="Trajectory file to write (TUM format).")],
) -> None:
    """Write the keyframe poses of a database as a TUM trajectory."""
    from cloudvslam.mapping.export import export_poses

    count = export_poses(database, out)
    console.print(f"wrote {count} keyframe poses to {out}")


def localization_config(config_file: Path | None, overrides: dict[str, Any] | None = None):
    """Defaults < config file < flags, as one validated ``LocalizationConfig``.

    Args:
        config_file: TOML or JSON with sections as in ``config.json``.
        overrides: Flag values by dotted setting name (``"backend.name"``); None values are
            flags the user did not give.
    """
    from cloudvslam import config as settings_module

    flags: dict = {}
    for dotted, value in (overrides or {}).items():
        if value is not None:
            section, key = dotted.split(".")
            flags.setdefault(section, {})[key] = value
    file_layer = settings_module.load_config_file(config_file) if config_file else {}
    return settings_module.make_settings(settings_module.LocalizationConfig, file_layer, flags)


@app.command()
def localize(
    dataset: Annotated[
        Path, typer.Argument(help="Dataset with the query frames (and their ground truth).")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder.")],
    db: Annotated[
        Path | None, typer.Option("--db", help="Landmark database (not needed with remote).")
    ] = None,
    backend: Annotated[
        str | None,
        typer.Option(
            help="inline, process, ray, ros; remote: send frames to `cloudvslam serve` at "
            "--address."
        ),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(help="Parallel workers of the backend (default 9).")
    ] = None,
    frames: FramesOption = None,
    realtime: Annotated[
        bool | None,
        typer.Option(
            "--realtime/--no-realtime",
            help="Play frames at their recorded times; drop frames that arrive while busy.",
        ),
    ] = None,
    rate: Annotated[
        float | None, typer.Option(help="Playback speed factor for --realtime.")
    ] = None,
    pose: Annotated[
        str | None, typer.Option(help="auto, pnp (6-DoF) or landmark (the paper's).")
    ] = None,
    radius: Annotated[
        float | None, typer.Option(help="Half-size of the first neighbourhood, metres.")
    ] = None,
    max_failures: Annotated[
        int | None, typer.Option(help="Neighbourhood rounds before the full search.")
    ] = None,
    min_inliers: Annotated[
        int | None, typer.Option(help="Inliers the best candidate needs.")
    ] = None,
    deadline_ms: Annotated[float | None, typer.Option(help="Per-frame search deadline.")] = None,
    address: Annotated[
        str | None,
        typer.Option(help="ray: cluster address; remote: HOST:PORT of `cloudvslam serve`."),
    ] = None,
    retrieval: Annotated[
        str | None,
        typer.Option(help="Bag-of-words retrieval before matching: auto, always or never."),
    ] = None,
    retrieval_top_k: Annotated[
        int | None, typer.Option(help="Landmarks retrieval keeps in a neighbourhood round.")
    ] = None,
    relocalization_top_k: Annotated[
        int | None, typer.Option(help="Landmarks retrieval keeps in a whole-database round.")
    ] = None,
    extract_on: Annotated[
        str | None,
        typer.Option(help="ray, remote: ORB here (send features) or in the cloud (send images)."),
    ] = None,
    image_codec: Annotated[
        str | None, typer.Option(help="--extract-on cloud: jpeg, png or raw images.")
    ] = None,
    in_flight: Annotated[
        int | None, typer.Option(help="remote: frames sent before their results are back.")
    ] = None,
    camera: Annotated[
        Path | None,
        typer.Option(help="Take frames from `cloudvslam camera --socket PATH` (real time)."),
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Replace an existing results folder cloudvslam wrote.")
    ] = False,
    map_mode: Annotated[
        str | None,
        typer.Option(help="ray: ship the map through the object store, or read --db per node."),
    ] = None,
    node_resource: Annotated[
        str | None, typer.Option(help="ray: only nodes with this custom resource get workers.")
    ] = None,
    no_prior: Annotated[
        bool, typer.Option("--no-prior", help="Search every frame as if just switched on.")
    ] = False,
    config: ConfigOption = None,
    intrinsics: IntrinsicsOption = None,
) -> None:
    """Phase 2: localize each frame against the database; write trajectory, log, metrics, plot."""
    from cloudvslam.pipeline import localize_dataset

    settings = localization_config(
        config,
        {
            "backend.name": backend,
            "backend.workers": workers,
            "backend.deadline_ms": deadline_ms,
            "backend.address": address,
            "playback.realtime": realtime,
            "playback.rate": rate,
            "pose.mode": pose,
            "search.radius_m": radius,
            "search.max_failures": max_failures,
            "search.min_inliers": min_inliers,
            "retrieval.mode": retrieval,
            "retrieval.top_k": retrieval_top_k,
            "retrieval.full_top_k": relocalization_top_k,
            "backend.extract_on": extract_on,
            "backend.image_codec": image_codec,
            "backend.map_mode": map_mode,
            "backend.node_resource": node_resource,
            "backend.in_flight": in_flight,
        },
    )
    selection, cameras = parse_selection(frames), parse_intrinsics(intrinsics)
    with _progress("localizing") as update:
        run = localize_dataset(
            dataset,
            db,
            out,
            settings,
            selection,
            cameras,
            not no_prior,
            update,
            camera_socket=camera,
            force=force,
        )
    if run.evaluation is None:
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(run.config["run"]["statuses"].items()))
        console.print(f"{dataset} has no ground truth; {statuses}")
    else:
        print_evaluation(
            run.evaluation, title=f"{dataset} against {db or settings.backend.address}"
        )
    console.print(f"results in {run.out}; plot {run.plot}")


@app.command()
def evaluate(
    run: Annotated[
        Path, typer.Argument(help="Results folder of `localize`, or a TUM trajectory file.")
    ],
    gt: Annotated[Path, typer.Option("--gt", help="Dataset folder or TUM ground-truth file.")],
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the metrics as JSON here.")
    ] = None,
    intrinsics: IntrinsicsOption = None,
) -> None:
    """Compare a run with ground truth: errors, success rates, latency, throughput, drops."""
    from cloudvslam.pipeline import evaluate_path
    from cloudvslam.results import write_json

    evaluation = evaluate_path(run, gt, parse_intrinsics(intrinsics))
    print_evaluation(evaluation, title=f"{run} against {gt}")
    if json_out:
        write_json(json_out, evaluation.to_dict())
        console.print(f"metrics written to {json_out}")


def print_evaluation(evaluation: Evaluation, title: str = "") -> None:
    """The evaluation as one table on stdout."""
    table = Table(title=title or "evaluation", show_header=True)
    table.add_column("metric")
    table.add_column("value", justify="right")

    def add(name: str, value: str) -> None:
        table.add_row(name, value)

    add("query frames", str(evaluation.queries))
    add("localized", f"{evaluation.localized} ({_value(evaluation.localized_share, '{:.1%}')})")
    add("translation error median / mean / RMSE (m)", _triple(evaluation.translation_m, "{:.3f}"))
    add("rotation error median / mean / RMSE (deg)", _triple(evaluation.rotation_deg, "{:.2f}"))
    add("ATE RMSE, no alignment (m)", _value(evaluation.ate_rmse_m, "{:.3f}"))
    add("ATE RMSE, SE(3)-aligned (m)", _value(evaluation.ate_aligned_rmse_m, "{:.3f}"))
    for name, share in evaluation.success_of_queries.items():
        add(f"within {name.replace('_', ', ')} (of queries)", _value(share, "{:.1%}"))
    add("localized frames with error > 1 m", str(evaluation.frames_over_1m))
    if evaluation.statuses:
        add("statuses", ", ".join(f"{k} {v}" for k, v in sorted(evaluation.statuses.items())))
        add(
            "resolved in neighbourhood / expanded / full",
            " / ".join(_value(v, "{:.1%}") for v in evaluation.stages_of_localized.values()),
        )
        add("pose source", ", ".join(f"{k} {v}" for k, v in evaluation.pose_sources.items()))
        add("latency p50 / p95 / max (ms)", _percentile_text(evaluation.latency_ms))
        add("end-to-end p50 / p95 / max (ms)", _percentile_text(evaluation.end_to_end_ms))
        add(
            "median ms: features / planning / search",
            " / ".join(
                _value(evaluation.stage_ms[k], "{:.1f}") for k in ("features", "planning", "search")
            ),
        )
        add(
            "median ms: matching / verification / pose (worker sums)",
            " / ".join(
                _value(evaluation.stage_ms[k], "{:.1f}")
                for k in ("matching", "verification", "pose")
            ),
        )
        add(
            "landmarks searched per frame (mean)",
            _value(evaluation.landmarks_searched_mean, "{:.1f}"),
        )
        add("throughput (frames/s)", _value(evaluation.throughput_hz, "{:.1f}"))
        add("dropped", f"{evaluation.dropped} ({evaluation.dropped_share:.1%})")
        add("partial answers", str(evaluation.partial))
    console.print(table)


def _value(value: float | None, fmt: str) -> str:
    """A number as ``fmt``; ``-`` where there is none (no frame had that value)."""
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return fmt.format(value)


def _triple(stats: Any, fmt: str) -> str:
    return " / ".join(_value(value, fmt) for value in (stats.median, stats.mean, stats.rmse))


def _percentile_text(values: dict[str, float | None]) -> str:
    return " / ".join(_value(values.get(key), "{:.1f}") for key in ("p50", "p95", "max"))


@app.command()
def demo(
    dataset: Annotated[
        Path | None, typer.Option(help="Use this real dataset instead of a synthetic scene.")
    ] = None,
    split: Annotated[
        float, typer.Option(help="With --dataset: share of frames that builds the database.")
    ] = 0.5,
    out: Annotated[
        Path, typer.Option(help="Working folder (an earlier demo's folder is replaced).")
    ] = Path("cloudvslam-demo"),
    workers: Annotated[int, typer.Option(help="Worker processes (the paper's 9 parts).")] = 9,
    backend: Annotated[str, typer.Option(help="Backend for the search tasks.")] = "process",
    realtime: Annotated[
        bool, typer.Option("--realtime/--no-realtime", help="Real-time playback of the queries.")
    ] = True,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic scene.")] = 0,
) -> None:
    """Synthesize a scene (or take --dataset), build the database from the first pass at 2 Hz,
    localize the second pass with 9 workers in real-time playback, print the evaluation."""
    from cloudvslam.database import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset
    from cloudvslam.outputs import fresh_folder
    from cloudvslam.pipeline import localize_dataset

    if not 0.0 < split < 1.0:
        raise ConfigError(f"--split must be between 0 and 1, got {split}")
    settings = localization_config(
        None, {"backend.name": backend, "backend.workers": workers, "playback.realtime": realtime}
    )
    if dataset is not None:
        real = open_dataset(dataset)  # every input is checked before the folder is touched
        if Path(out).resolve() in (Path(dataset).resolve(), *Path(dataset).resolve().parents):
            raise ConfigError(f"--out {out} would hold the dataset {dataset}; choose another")
    fresh_folder(out, True, "demo")  # replaces only an earlier demo's folder
    if dataset is None:
        from cloudvslam.synth import SynthSettings, synthesize

        scene = out / "scene"
        with _progress("rendering the synthetic scene") as update:
            summary = synthesize(scene, SynthSettings(scene="room", seed=seed), progress=update)
        boundary = summary.lap_start_indices[1]
        dataset = scene
    else:
        boundary = round(len(real) * split)
    source = open_dataset(dataset)
    database_path = out / "map.db"
    with _phase_progress() as update:
        built = build_database(
            source, database_path, selection=FrameSelection(0, boundary), progress=update
        )
    console.print(f"database: {built.landmarks} landmarks from frames 0:{boundary}")
    with _progress(f"localizing frames {boundary}:{len(source)}") as update:
        run = localize_dataset(
            dataset,
            database_path,
            out / "run",
            settings,
            FrameSelection(boundary, None),
            progress=update,
        )
    if run.evaluation is not None:
        print_evaluation(run.evaluation, title=f"demo: {dataset}")
    console.print(f"plot: {run.plot}")
    console.print(f"results: {run.out}")


@app.command()
def serve(
    db: Annotated[Path, typer.Option("--db", help="Landmark database.")],
    listen: Annotated[
        str, typer.Option(help="HOST:PORT to listen on (0.0.0.0 opens it to the network).")
    ] = "127.0.0.1:7447",
    backend: Annotated[
        str | None, typer.Option(help="Where the search runs: inline, process, ray, ros.")
    ] = None,
    workers: Annotated[int | None, typer.Option(help="Workers of the backend.")] = None,
    address: Annotated[str | None, typer.Option(help="ray: the cluster's address.")] = None,
    config: ConfigOption = None,
) -> None:
    """The master in the cloud: robots send frames (`localize --backend remote`), get poses."""
    from cloudvslam.remote.client import DEFAULT_PORT
    from cloudvslam.remote.protocol import parse_address
    from cloudvslam.remote.server import serve as serve_robots

    settings = localization_config(
        config, {"backend.name": backend, "backend.workers": workers, "backend.address": address}
    )
    if settings.backend.name == "remote":
        raise ConfigError("serve runs the search itself: --backend inline, process, ray or ros")
    host, port = parse_address(listen, DEFAULT_PORT)

    def ready(where: tuple[str, int]) -> None:
        error_console.print(
            f"ready: serving robots on {where[0]}:{where[1]} with the {settings.backend.name} "
            f"backend ({settings.backend.workers} workers); Ctrl-C stops"
        )

    with _sigterm_as_interrupt():
        try:
            sessions = serve_robots(db, settings, host, port, ready)
        except KeyboardInterrupt:
            sessions = []
    for session in sessions:
        console.print(f"robot {session.robot}: {session.stats}")


@app.command()
def camera(
    dataset: Annotated[Path, typer.Argument(help="Dataset to play.")],
    socket_path: Annotated[
        Path, typer.Option("--socket", help="Unix socket the robot connects to.")
    ],
    frames: FramesOption = None,
    rate: Annotated[float, typer.Option(help="Speed factor of the recorded times.")] = 1.0,
    jpeg: Annotated[
        bool, typer.Option(help="Deliver the colour files' JPEG bytes too, as a JPEG camera.")
    ] = False,
    wait: Annotated[float, typer.Option(help="Seconds to wait for the robot.")] = 60.0,
    intrinsics: IntrinsicsOption = None,
) -> None:
    """A camera in a process of its own: plays a dataset at its rate into shared memory for
    `localize --camera SOCKET` (so that a robot's CPU budget does not pay for decoding)."""
    from cloudvslam.camera import play_camera
    from cloudvslam.datasets import open_dataset

    if rate <= 0:
        raise ConfigError(f"--rate must be positive, got {rate}")
    selection = parse_selection(frames)
    source = open_dataset(dataset, parse_intrinsics(intrinsics))
    indices = list(selection.indices(len(source)))
    released = play_camera(source, indices, rate, socket_path, jpeg, wait)
    error_console.print(f"camera: released {released} of {len(indices)} frames")


@app.command()
def fleet(
    robots: Annotated[Path, typer.Option(help="TOML file of [[robot]] entries (see docs).")],
    db: Annotated[Path, typer.Option("--db", help="Landmark database.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the robots' results.")],
    backend: Annotated[str | None, typer.Option(help="inline, process, ray or ros.")] = None,
    workers: Annotated[int | None, typer.Option(help="Workers of the backend.")] = None,
    address: Annotated[str | None, typer.Option(help="ray: the cluster's address.")] = None,
    config: ConfigOption = None,
    force: Annotated[bool, typer.Option(help="Replace an earlier fleet's results.")] = False,
) -> None:
    """Several robots at once against one map and one backend, each with its own camera,
    prior, deadline and results; a table of each robot's accuracy, latency and drops."""
    from cloudvslam.fleet import read_robots, run_fleet

    specs = read_robots(robots)
    settings = localization_config(
        config, {"backend.name": backend, "backend.workers": workers, "backend.address": address}
    )
    if settings.backend.name == "remote":
        raise ConfigError("fleet runs the masters itself: --backend inline, process, ray or ros")
    with _sigterm_as_interrupt():
        runs = run_fleet(specs, db, settings, out, force)
    table = Table(title=f"fleet of {len(runs)} robots on the {settings.backend.name} backend")
    columns = ("robot", "camera", "frames", "dropped", "within 5 cm, 5 deg", "within 10 cm, 10 deg")
    for column in (*columns, "end-to-end p50 / p95 ms"):
        table.add_column(column, justify="right")
    for run in runs:
        evaluation = run.evaluation
        if evaluation is None:
            table.add_row(run.robot.name, f"x{run.robot.scale:g}", str(len(run.record.results)))
            continue
        table.add_row(
            run.robot.name,
            f"x{run.robot.scale:g}",
            str(evaluation.queries),
            f"{evaluation.dropped} ({_value(evaluation.dropped_share, '{:.1%}')})",
            _value(evaluation.success_of_queries["5cm_5deg"], "{:.1%}"),
            _value(evaluation.success_of_queries["10cm_10deg"], "{:.1%}"),
            " / ".join(
                _value(evaluation.end_to_end_ms.get(key), "{:.1f}") for key in ("p50", "p95")
            ),
        )
    console.print(table)
    console.print(f"results in {out}/<robot>/")


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (kill, a service manager) stops a long command as Ctrl-C does: cleanly."""
    import signal

    def interrupt(*_: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main() -> None:
    """Console entry point."""
    try:
        app()
    except CloudVslamError as error:
        error_console.print(f"[bold red]error:[/] {error}")
        sys.exit(1)
    except KeyboardInterrupt:
        error_console.print("[yellow]interrupted[/]")
        sys.exit(130)


if __name__ == "__main__":
    main()
