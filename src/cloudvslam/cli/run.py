"""Commands that localize and score: localize, evaluate, demo, fleet."""

from __future__ import annotations

import os
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.table import Table

from cloudvslam.cli.common import (
    console,
    frame_progress,
    localization_config,
    phase_progress,
    sigterm_as_interrupt,
    value_text,
)
from cloudvslam.cli.view import VizOption, fleet_viewer, require_viewer, run_viewer
from cloudvslam.errors import ConfigError
from cloudvslam.flags import (
    DatasetFlags,
    FramesOption,
    IntrinsicsOption,
    LocalizationFlags,
    dataset_options,
    localization_options,
    parse_intrinsics,
    parse_selection,
)

if TYPE_CHECKING:
    from cloudvslam.evaluation import Evaluation


class AlignmentFit(StrEnum):
    """``evaluation.ALIGNMENT_FITS`` as the choices of ``--align-on`` (the evaluation module
    itself is imported only when a command runs)."""

    positions = "positions"
    poses = "poses"


@localization_options
@dataset_options
def localize(
    dataset: Annotated[
        Path, typer.Argument(help="Dataset with the query frames (and their ground truth).")
    ],
    out: Annotated[Path, typer.Option("--out", "-o", help="Results folder.")],
    localization: LocalizationFlags,
    reading: DatasetFlags,
    db: Annotated[
        Path | None, typer.Option("--db", help="Landmark database (not needed with remote).")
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
    camera: Annotated[
        Path | None,
        typer.Option(help="Take frames from `cloudvslam camera --socket PATH` (real time)."),
    ] = None,
    force: Annotated[
        bool, typer.Option(help="Replace an existing results folder cloudvslam wrote.")
    ] = False,
    no_prior: Annotated[
        bool, typer.Option("--no-prior", help="Search every frame as if just switched on.")
    ] = False,
    intrinsics: IntrinsicsOption = None,
    any_camera: Annotated[
        bool,
        typer.Option(
            "--any-camera",
            help="Localize even if the dataset's camera does not fit the one the map was built "
            "from (another image size or lens).",
        ),
    ] = False,
    viz: VizOption = None,
) -> None:
    """Phase 2: localize each frame against the database; write trajectory, log, metrics, plot."""
    from cloudvslam.outputs import RESULTS, check_output
    from cloudvslam.pipeline import localize_dataset

    # Before the progress bar starts: a refused --out is the only line printed.
    check_output(out, force, RESULTS, (dataset, db, camera, localization.config))

    settings = localization_config(
        localization.config,
        {
            **localization.overrides(),
            "playback.realtime": realtime,
            "playback.rate": rate,
        },
    )
    selection, cameras = parse_selection(frames), parse_intrinsics(intrinsics)
    viewer = run_viewer(
        viz, out, dataset, db, selection, settings.search.plane, reading.open_options(), cameras
    )
    with viewer as watching, frame_progress("localizing") as update:
        run = localize_dataset(
            dataset,
            db,
            out,
            settings,
            selection,
            cameras,
            not no_prior,
            watching.progress(update),
            camera_socket=camera,
            force=force,
            open_options=reading.open_options(),
            any_camera=any_camera,
            search_trace=watching.trace,
        )
    console.print(f"ready in {run.metrics['run']['ready_s']:.1f} s (map loaded, workers warmed)")
    if run.evaluation is None:
        statuses = ", ".join(f"{k} {v}" for k, v in sorted(run.metrics["run"]["statuses"].items()))
        console.print(f"{dataset} has no ground truth; {statuses}")
    else:
        print_evaluation(
            run.evaluation, title=f"{dataset} against {db or settings.backend.address}"
        )
    console.print(f"results in {run.out}; plot {run.plot}")
    watching.keep_serving()


def evaluate(
    run: Annotated[
        Path, typer.Argument(help="Results folder of `localize`, or a TUM trajectory file.")
    ],
    gt: Annotated[Path, typer.Option("--gt", help="Dataset folder or TUM ground-truth file.")],
    json_out: Annotated[
        Path | None, typer.Option("--json", help="Also write the metrics as JSON here.")
    ] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    intrinsics: IntrinsicsOption = None,
    align: Annotated[
        bool,
        typer.Option(
            "--align/--no-align",
            help="Fit one rigid transform of the run onto the ground truth before scoring "
            "(for maps whose frame is arbitrary).",
        ),
    ] = False,
    align_on: Annotated[
        AlignmentFit,
        typer.Option(
            "--align-on",
            help="What the rigid fit (and the aligned ATE) uses: positions (Umeyama, as TUM's "
            "ATE and evo) or whole poses (positions and orientations; for a nearly straight "
            "path, whose rotation about itself positions leave to their noise).",
        ),
    ] = AlignmentFit.positions,
) -> None:
    """Compare a run with ground truth: errors, RPE, success rates, latency, throughput, drops."""
    from cloudvslam.outputs import check_output_file, output_file
    from cloudvslam.pipeline import evaluate_path
    from cloudvslam.results import write_json

    inputs = (run, gt, intrinsics)
    if json_out:
        check_output_file(json_out, force, inputs)  # before the evaluation
    evaluation = evaluate_path(run, gt, parse_intrinsics(intrinsics), align, align_on.value)
    print_evaluation(evaluation, title=f"{run} against {gt}")
    if json_out:
        with output_file(json_out, force, inputs) as temporary:
            write_json(temporary, evaluation.to_dict())
        console.print(f"metrics written to {json_out}")


def print_evaluation(evaluation: Evaluation, title: str = "") -> None:
    """The evaluation as one table on stdout."""
    from cloudvslam.evaluation import MAP_FIT

    table = Table(title=title or "evaluation", show_header=True)
    table.add_column("metric")
    table.add_column("value", justify="right")

    def add(name: str, value: str) -> None:
        table.add_row(name, value)

    add("query frames", str(evaluation.queries))
    add("localized", f"{evaluation.localized} ({value_text(evaluation.localized_share, '{:.1%}')})")
    after = f", after the alignment on {evaluation.alignment_fit}" if evaluation.aligned else ""
    add(
        f"translation error median / mean / RMSE (m{after})",
        _triple(evaluation.translation_m, "{:.3f}"),
    )
    add(
        f"rotation error median / mean / RMSE (deg{after})",
        _triple(evaluation.rotation_deg, "{:.2f}"),
    )
    add("ATE RMSE, no alignment (m)", value_text(evaluation.ate_rmse_m, "{:.3f}"))
    add(
        f"ATE RMSE, SE(3)-aligned on {evaluation.alignment_fit} (m)",
        value_text(evaluation.ate_aligned_rmse_m, "{:.3f}"),
    )
    for name, share in evaluation.success_of_queries.items():
        add(f"within {name.replace('_', ', ')} (of queries{after})", value_text(share, "{:.1%}"))
    add(
        "localized frames with error > 0.5 m / > 1 m",
        f"{evaluation.frames_over_50cm} / {evaluation.frames_over_1m}",
    )
    for name, rpe in (
        ("per frame", evaluation.rpe_per_frame),
        ("per second", evaluation.rpe_per_second),
    ):
        add(f"RPE {name}: median translation (m)", value_text(rpe.translation_m.median, "{:.4f}"))
        add(f"RPE {name}: median rotation (deg)", value_text(rpe.rotation_deg.median, "{:.2f}"))
        add(f"RPE {name}: frame pairs", str(rpe.pairs))
    if evaluation.alignment_fit == MAP_FIT:  # a SLAM map, in a frame of its own
        add("scored after one rigid alignment", "yes, the SLAM map's own onto the ground truth")
    elif evaluation.aligned:
        add("scored after one rigid alignment", f"yes, fitted on {evaluation.alignment_fit}")
    if evaluation.statuses:
        add("statuses", ", ".join(f"{k} {v}" for k, v in sorted(evaluation.statuses.items())))
        add(
            "resolved in neighbourhood / expanded / full / local map",
            " / ".join(value_text(v, "{:.1%}") for v in evaluation.stages_of_localized.values()),
        )
        add("pose source", ", ".join(f"{k} {v}" for k, v in evaluation.pose_sources.items()))
        add("latency p50 / p95 / max (ms)", _percentile_text(evaluation.latency_ms))
        add("end-to-end p50 / p95 / max (ms)", _percentile_text(evaluation.end_to_end_ms))
        add(
            "median ms: features / planning / search",
            " / ".join(
                value_text(evaluation.stage_ms[k], "{:.1f}")
                for k in ("features", "planning", "search")
            ),
        )
        add(
            "median ms: matching / verification / pose (worker sums)",
            " / ".join(
                value_text(evaluation.stage_ms[k], "{:.1f}")
                for k in ("matching", "verification", "pose")
            ),
        )
        add(
            "landmarks searched per frame (mean)",
            value_text(evaluation.landmarks_searched_mean, "{:.1f}"),
        )
        add(
            "descriptor pairs compared per frame (mean)",
            value_text(evaluation.descriptor_pairs_mean, "{:.3g}"),
        )
        add("throughput (frames/s)", value_text(evaluation.throughput_hz, "{:.1f}"))
        add("dropped", f"{evaluation.dropped} ({evaluation.dropped_share:.1%})")
        add("partial answers", str(evaluation.partial))
    console.print(table)


def print_demo_settings(config: dict) -> None:
    """What the demo ran (from its ``config.json``): one setting a row, one value a cell."""
    table = Table(title="demo settings", show_header=True)
    table.add_column("setting")
    table.add_column("value", justify="right")
    playback = config["playback"]
    rate = f"{playback['rate']:g}x recorded time" if playback["realtime"] else "every frame"
    for name, value in (
        ("backend", config["backend"]["name"]),
        ("workers", str(config["backend"]["workers"])),
        ("pose model", config["run"]["pose_mode"]),
        ("playback rate", rate),
    ):
        table.add_row(name, value)
    console.print(table)


def _triple(stats: Any, fmt: str) -> str:
    return " / ".join(value_text(value, fmt) for value in (stats.median, stats.mean, stats.rmse))


def _percentile_text(values: dict[str, float | None]) -> str:
    return " / ".join(value_text(values.get(key), "{:.1f}") for key in ("p50", "p95", "max"))


# The demo's backend "auto" picks worker processes from this many cores on (see --backend).
PROCESS_MIN_CORES = 3


def demo(
    dataset: Annotated[
        Path | None, typer.Option(help="Use this real dataset instead of a synthetic scene.")
    ] = None,
    split: Annotated[
        float, typer.Option(help="With --dataset: share of frames that builds the database.")
    ] = 0.5,
    out: Annotated[
        Path,
        typer.Option(
            help="Folder the demo writes (new, or an earlier demo's): scene/ (the synthetic "
            "scene), map.db and run/ (the results); by default cloudvslam-demo in the current "
            "folder."
        ),
    ] = Path("cloudvslam-demo"),
    force: Annotated[bool, typer.Option(help="Replace an earlier demo's folder.")] = False,
    workers: Annotated[
        int | None,
        typer.Option(
            help="Worker processes searching the paper's 9 parts (default: one per CPU core; "
            "more processes than cores only queue for the CPU and drop frames)."
        ),
    ] = None,
    backend: Annotated[
        str,
        typer.Option(
            help="Backend for the search tasks; auto: process (worker processes) where the "
            f"machine has {PROCESS_MIN_CORES} cores or more, else inline (on 2 cores inline "
            "already uses both: the next frame's features are extracted while this one is "
            "searched, and worker processes would only add their hand-over)."
        ),
    ] = "auto",
    realtime: Annotated[
        bool, typer.Option("--realtime/--no-realtime", help="Real-time playback of the queries.")
    ] = True,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic scene.")] = 0,
    pose: Annotated[
        str,
        typer.Option(
            help="The pose: auto (RGB-D where frames have depth, as localize), pnp (colour "
            "only), rgbd, landmark."
        ),
    ] = "auto",
    viz: VizOption = None,
) -> None:
    """Synthesize a scene (or take --dataset), build the database from the first pass at 2 Hz,
    localize the second pass in real-time playback (9 parts a frame, on worker processes where
    the machine has cores to spare), print the evaluation."""
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset
    from cloudvslam.outputs import DEMO, check_output, fresh_folder
    from cloudvslam.pipeline import localize_dataset

    if not 0.0 < split < 1.0:
        raise ConfigError(f"--split must be between 0 and 1, got {split}")
    require_viewer(viz)
    cores = len(os.sched_getaffinity(0))
    if backend == "auto":
        backend = "process" if cores >= PROCESS_MIN_CORES else "inline"
    settings = localization_config(
        None,
        {
            "backend.name": backend,
            "backend.workers": workers if workers is not None else cores,
            "playback.realtime": realtime,
            "pose.mode": pose,
        },
    )
    check_output(out, force, DEMO, (dataset,))
    if dataset is not None:
        real = open_dataset(dataset)  # every input is checked before the folder is touched
    fresh_folder(out, force, DEMO, (dataset,))
    if dataset is None:
        from cloudvslam.synth import SynthSettings, synthesize

        scene = out / "scene"
        with frame_progress("rendering the synthetic scene") as update:
            summary = synthesize(scene, SynthSettings(scene="room", seed=seed), progress=update)
        boundary = summary.lap_start_indices[1]
        dataset = scene
    else:
        boundary = round(len(real) * split)
    source = open_dataset(dataset)
    database_path = out / "map.db"
    with phase_progress() as update:
        built = build_database(
            source, database_path, selection=FrameSelection(0, boundary), progress=update
        )
    console.print(f"database: {built.landmarks} landmarks from frames 0:{boundary}")
    queries = FrameSelection(boundary, None)
    viewer = run_viewer(viz, out / "run", dataset, database_path, queries, settings.search.plane)
    progress = frame_progress(f"localizing frames {boundary}:{len(source)}")
    with viewer as watching, progress as update:
        run = localize_dataset(
            dataset,
            database_path,
            out / "run",
            settings,
            queries,
            progress=watching.progress(update),
            search_trace=watching.trace,
        )
    print_demo_settings(run.config)
    if run.evaluation is not None:
        print_evaluation(run.evaluation, title=f"demo: {dataset}")
    console.print(f"plot: {run.plot}")
    console.print(f"results: {run.out}")
    watching.keep_serving()


@localization_options
def fleet(
    robots: Annotated[Path, typer.Option(help="TOML file of [[robot]] entries (see docs).")],
    db: Annotated[Path, typer.Option("--db", help="Landmark database.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder of the robots' results.")],
    localization: LocalizationFlags,
    force: Annotated[bool, typer.Option(help="Replace an earlier fleet's results.")] = False,
    viz: VizOption = None,
) -> None:
    """Several robots at once against one map and one backend, each with its own camera,
    prior, deadline and results; a table of each robot's accuracy, latency and drops."""
    from cloudvslam.fleet import read_robots, run_fleet
    from cloudvslam.outputs import FLEET, check_output

    specs = read_robots(robots)
    inputs = (robots, db, localization.config, *(spec.dataset for spec in specs))
    check_output(out, force, FLEET, inputs)  # before any robot's dataset is opened
    settings = localization_config(localization.config, localization.overrides())
    if settings.backend.name == "remote":
        raise ConfigError("fleet runs the masters itself: --backend inline, process, ray or ros")
    require_viewer(viz)
    names = tuple(spec.name for spec in specs)
    viewer = fleet_viewer(viz, out, db, names, settings.search.plane)
    with sigterm_as_interrupt(), viewer as watching:
        runs = run_fleet(specs, db, settings, out, force, watching.watch)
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
            f"{evaluation.dropped} ({value_text(evaluation.dropped_share, '{:.1%}')})",
            value_text(evaluation.success_of_queries["5cm_5deg"], "{:.1%}"),
            value_text(evaluation.success_of_queries["10cm_10deg"], "{:.1%}"),
            " / ".join(
                value_text(evaluation.end_to_end_ms.get(key), "{:.1f}") for key in ("p50", "p95")
            ),
        )
    console.print(table)
    console.print(f"results in {out}/<robot>/")
    watching.keep_serving()
