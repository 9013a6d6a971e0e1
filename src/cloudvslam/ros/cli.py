"""``cloudvslam ros``: the playback node, the localizer node and the search worker node.

Every option can also come from the node's private ROS parameter of the same name with
underscores (``--deadline-ms`` is ``~deadline_ms``), as a launch file sets them; an option
given on the command line wins. Remapping arguments (``from:=to``, roslaunch's ``__name:=``)
pass through to rospy. rospy is imported inside the commands only.
"""

from __future__ import annotations

import logging
import signal
import sys
from pathlib import Path
from typing import Annotated

import typer

from cloudvslam.errors import CloudVslamError, ConfigError
from cloudvslam.flags import (
    FramesOption,
    IntrinsicsOption,
    parse_intrinsics,
    parse_selection,
)
from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, GROUND_TRUTH_TOPIC
from cloudvslam.ros import SEARCH_NAMESPACE as NAMESPACE

logger = logging.getLogger(__name__)

app = typer.Typer(
    name="ros",
    help="ROS 1 nodes: dataset playback, the localizer, and search workers (--backend ros).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
_EXTRA = {"allow_extra_args": True, "ignore_unknown_options": True}

NamespaceOption = Annotated[
    str | None,
    typer.Option("--namespace", help=f"Topics of the ros search backend [{NAMESPACE}]."),
]


@app.callback()
def _configure(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
) -> None:
    # A no-op when the main `cloudvslam` app configured logging already.
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _stop_on_sigterm() -> None:
    """SIGTERM (roslaunch, kill) stops the node's loop like Ctrl-C does."""
    import rospy

    signal.signal(signal.SIGTERM, lambda *_: rospy.signal_shutdown("SIGTERM"))


@app.command(context_settings=_EXTRA)
def play(
    context: typer.Context,
    dataset: Annotated[Path, typer.Argument(help="Dataset (TUM, 7-Scenes, or a ROS bag).")],
    rate: Annotated[float | None, typer.Option(help="Speed factor of the recorded times.")] = None,
    loop: Annotated[
        bool | None, typer.Option("--loop/--once", help="Play again and again.")
    ] = None,
    frames: FramesOption = None,
    intrinsics: IntrinsicsOption = None,
    raw: Annotated[
        bool | None, typer.Option("--raw/--no-raw", help="Publish the raw colour image.")
    ] = None,
    encoding: Annotated[
        str | None, typer.Option(help="Raw colour encoding: rgb8 (TUM bags), bgr8, mono8.")
    ] = None,
    compressed: Annotated[
        str | None, typer.Option(help="Also publish IMAGE_TOPIC/compressed: jpeg or png.")
    ] = None,
    depth: Annotated[
        bool | None, typer.Option("--depth/--no-depth", help="Publish depth (32FC1 metres).")
    ] = None,
    tf: Annotated[
        bool | None, typer.Option("--tf/--no-tf", help="Also publish ground truth on /tf.")
    ] = None,
    stamp: Annotated[
        str | None, typer.Option(help="dataset: the recorded times; now: the publish time.")
    ] = None,
    image_topic: Annotated[str | None, typer.Option(help=f"[{COLOR_TOPIC}]")] = None,
    depth_topic: Annotated[str | None, typer.Option(help=f"[{DEPTH_TOPIC}]")] = None,
    camera_info_topic: Annotated[str | None, typer.Option(help=f"[{CAMERA_INFO_TOPIC}]")] = None,
    pose_topic: Annotated[
        str | None, typer.Option(help=f"Ground truth PoseStamped [{GROUND_TRUTH_TOPIC}].")
    ] = None,
    camera_frame: Annotated[
        str | None, typer.Option(help="Frame id of the images [openni_rgb_optical_frame].")
    ] = None,
    world_frame: Annotated[str | None, typer.Option(help="Frame of ground truth [world].")] = None,
    wait_subscribers: Annotated[
        int | None, typer.Option(help="Wait for this many image subscribers first [0].")
    ] = None,
    wait_timeout: Annotated[
        float | None, typer.Option(help="... for at most this many seconds [60].")
    ] = None,
) -> None:
    """Publish a dataset at its recorded rate (colour, depth, camera info, ground truth)."""
    import rospy

    from cloudvslam.datasets import open_dataset
    from cloudvslam.ros.node import init_node, parameter, remapping_arguments
    from cloudvslam.ros.player import Player, PlayOptions

    init_node("cloudvslam_player", remapping_arguments(context.args))
    _stop_on_sigterm()
    defaults = PlayOptions()
    options = PlayOptions(
        rate=float(parameter("rate", rate, defaults.rate)),
        loop=bool(parameter("loop", loop, defaults.loop)),
        selection=parse_selection(parameter("frames", frames, None)),
        color_topic=parameter("image_topic", image_topic, defaults.color_topic),
        depth_topic=parameter("depth_topic", depth_topic, defaults.depth_topic),
        camera_info_topic=parameter(
            "camera_info_topic", camera_info_topic, defaults.camera_info_topic
        ),
        pose_topic=parameter("pose_topic", pose_topic, defaults.pose_topic),
        raw=bool(parameter("raw", raw, defaults.raw)),
        color_encoding=parameter("encoding", encoding, defaults.color_encoding),
        compressed=parameter("compressed", compressed, defaults.compressed) or None,
        depth=bool(parameter("depth", depth, defaults.depth)),
        publish_tf=bool(parameter("tf", tf, defaults.publish_tf)),
        stamp=parameter("stamp", stamp, defaults.stamp),
        camera_frame=parameter("camera_frame", camera_frame, defaults.camera_frame),
        world_frame=parameter("world_frame", world_frame, defaults.world_frame),
        wait_subscribers=int(parameter("wait_subscribers", wait_subscribers, 0)),
        wait_timeout_s=float(parameter("wait_timeout", wait_timeout, defaults.wait_timeout_s)),
    )
    source = open_dataset(
        Path(parameter("dataset", str(dataset), str(dataset))),
        parse_intrinsics(parameter("intrinsics", intrinsics, None)),
    )
    player = Player(source, options)
    try:
        player.wait_for_subscribers()
        stats = player.play()
    except KeyboardInterrupt:
        rospy.signal_shutdown("interrupted")
        return
    finally:
        player.close()
    typer.echo(
        f"published {stats.published} frames in {stats.seconds:.1f} s "
        f"({stats.late} late, {stats.unreadable} unreadable, {stats.loops} pass(es))",
        err=True,
    )


@app.command(context_settings=_EXTRA)
def localize(
    context: typer.Context,
    db: Annotated[Path | None, typer.Option("--db", help="Landmark database (or ~db).")] = None,
    backend: Annotated[
        str | None, typer.Option(help="inline, process, ray or ros [inline].")
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option(help="Workers (process) / parts and workers to wait for (ros) [9]."),
    ] = None,
    deadline_ms: Annotated[
        float | None, typer.Option(help="Per-frame search deadline (default from the rate).")
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="TOML or JSON localization settings.")
    ] = None,
    pose: Annotated[str | None, typer.Option(help="auto, pnp or landmark.")] = None,
    min_inliers: Annotated[
        int | None, typer.Option(help="Inliers the best candidate needs.")
    ] = None,
    image_topic: Annotated[str | None, typer.Option(help=f"[{COLOR_TOPIC}]")] = None,
    compressed: Annotated[
        bool | None,
        typer.Option("--compressed/--raw", help="Subscribe to IMAGE_TOPIC/compressed."),
    ] = None,
    camera_info_topic: Annotated[str | None, typer.Option(help=f"[{CAMERA_INFO_TOPIC}]")] = None,
    intrinsics: IntrinsicsOption = None,
    tf: Annotated[
        bool | None, typer.Option("--tf/--no-tf", help="Publish TF map_frame -> camera_frame.")
    ] = None,
    map_frame: Annotated[str | None, typer.Option(help="[map]")] = None,
    camera_frame: Annotated[str | None, typer.Option(help="[camera]")] = None,
    namespace: NamespaceOption = None,
    heartbeat_timeout: Annotated[
        float | None, typer.Option(help="ros backend: a silent worker is dead after [0.5] s.")
    ] = None,
    startup_timeout: Annotated[
        float | None, typer.Option(help="ros backend: wait for the workers this long [60] s.")
    ] = None,
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write a results folder at shutdown.")
    ] = None,
) -> None:
    """Localize the images of a topic; publish ~pose, ~path, ~status (and TF)."""
    import rospy

    from cloudvslam import config as settings_module
    from cloudvslam.assembly import load_map, make_localizer, task_settings_of
    from cloudvslam.ros.backend import HEARTBEAT_TIMEOUT_S, STARTUP_TIMEOUT_S
    from cloudvslam.ros.localizer_node import LocalizerNode, LocalizerNodeOptions
    from cloudvslam.ros.node import init_node, parameter, remapping_arguments

    init_node("cloudvslam_localizer", remapping_arguments(context.args))
    _stop_on_sigterm()
    database = parameter("db", None if db is None else str(db), None)
    if not database:
        raise ConfigError("--db (or the ~db parameter) is required")
    config_file = parameter("config", None if config is None else str(config), None)
    flags: dict = {"backend": {}, "pose": {}, "search": {}}
    for section, key, name, value in (
        ("backend", "name", "backend", backend),
        ("backend", "workers", "workers", workers),
        ("backend", "deadline_ms", "deadline_ms", deadline_ms),
        ("pose", "mode", "pose", pose),
        ("search", "min_inliers", "min_inliers", min_inliers),
    ):
        value = parameter(name, value, None)
        if value is not None:
            flags[section][key] = value
    settings = settings_module.make_settings(
        settings_module.LocalizationConfig,
        settings_module.load_config_file(Path(config_file)) if config_file else {},
        flags,
    )
    defaults = LocalizerNodeOptions()
    intrinsics_value = parse_intrinsics(parameter("intrinsics", intrinsics, None))
    database_path = Path(database)
    loaded = load_map(database_path)
    landmark_map = loaded.landmark_map
    camera = landmark_map.cameras[0] if landmark_map.cameras else None
    if intrinsics_value is not None and camera is not None:
        camera = intrinsics_value.camera(camera.width, camera.height)
    options = LocalizerNodeOptions(
        image_topic=parameter("image_topic", image_topic, defaults.image_topic),
        compressed=bool(parameter("compressed", compressed, defaults.compressed)),
        camera_info_topic=parameter(
            "camera_info_topic", camera_info_topic, defaults.camera_info_topic
        ),
        camera=camera,
        deadline_ms=settings.backend.deadline_ms,
        publish_tf=bool(parameter("tf", tf, defaults.publish_tf)),
        map_frame=parameter("map_frame", map_frame, defaults.map_frame),
        camera_frame=parameter("camera_frame", camera_frame, defaults.camera_frame),
    )
    task_settings = task_settings_of(settings)
    if settings.backend.name == "ros":
        from cloudvslam.backends.base import SearchBackend
        from cloudvslam.ros.backend import RosTransport
        from cloudvslam.ros.wire import map_fingerprint

        transport = RosTransport(
            task_settings,
            map_fingerprint(
                landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
            ),
            expected_workers=settings.backend.workers,
            namespace=parameter("namespace", namespace, NAMESPACE),
            heartbeat_timeout_s=float(
                parameter("heartbeat_timeout", heartbeat_timeout, HEARTBEAT_TIMEOUT_S)
            ),
            startup_timeout_s=float(
                parameter("startup_timeout", startup_timeout, STARTUP_TIMEOUT_S)
            ),
        )
        search_backend = SearchBackend(transport, networked=True)
    else:
        from cloudvslam.backends import make_backend

        search_backend = make_backend(settings.backend, database_path, task_settings, landmark_map)
    results = []
    try:
        # As pipeline.localize_dataset builds it, so that results equal `cloudvslam localize`.
        localizer = make_localizer(loaded, settings, search_backend)
        node = LocalizerNode(localizer, search_backend, options)
        node.on_result = results.append
        logger.info("localizing %s with the %s backend", node.image_topic, search_backend.name)
        try:
            node.spin()
        except KeyboardInterrupt:
            rospy.signal_shutdown("interrupted")
        node.close()
        description = search_backend.describe()
    finally:
        search_backend.close()
    typer.echo(
        f"{node.processed} frames localized of {node.frames_received} received, "
        f"{node.dropped_total} dropped, {node.malformed_total} malformed",
        err=True,
    )
    out_folder = parameter("out", None if out is None else str(out), None)
    if out_folder:
        results.sort(key=lambda result: result.frame_index)
        _write_results(Path(out_folder), results, settings, description, node, database_path)


def _write_results(out, results, settings, description, node, database_path) -> None:
    from cloudvslam import __version__
    from cloudvslam.results import write_run

    effective = {
        "cloudvslam": __version__,
        "source": node.image_topic,
        "database": str(database_path),
        "localization": settings.model_dump(),
        "backend": description,
    }
    metrics = {
        "run": {
            "received": node.frames_received,
            "processed": node.processed,
            "dropped": node.dropped_total,
            "malformed": node.malformed_total,
        }
    }
    write_run(out, results, effective, metrics)
    typer.echo(f"results in {out}", err=True)


@app.command(context_settings=_EXTRA)
def worker(
    context: typer.Context,
    worker_id: Annotated[
        int | None, typer.Option("--id", help="This worker's id, unique per master (or ~id).")
    ] = None,
    db: Annotated[
        Path | None, typer.Option("--db", help="Landmark database: the master's (or ~db).")
    ] = None,
    namespace: NamespaceOption = None,
    heartbeat_period: Annotated[
        float | None, typer.Option(help="Seconds between heartbeats [0.1].")
    ] = None,
) -> None:
    """A search worker of --backend ros: answers the parts the master assigns to it."""
    import os

    import rospy

    from cloudvslam.database import LandmarkMap
    from cloudvslam.ros.node import init_node, parameter, remapping_arguments
    from cloudvslam.ros.worker import SearchWorker

    # One thread per worker: the workers are the parallelism (as in the process backend).
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)
    arguments = remapping_arguments(context.args)
    if worker_id is None and not any(argument.startswith("__name:=") for argument in arguments):
        raise ConfigError("--id is required (or launch the node with an ~id parameter)")
    init_node(f"cloudvslam_worker_{worker_id if worker_id is not None else 0}", arguments)
    _stop_on_sigterm()
    identity = parameter("id", worker_id, None)
    database = parameter("db", None if db is None else str(db), None)
    if identity is None or not database:
        raise ConfigError("--id and --db (or the ~id and ~db parameters) are required")
    landmark_map = LandmarkMap.load(Path(database))
    search_worker = SearchWorker(
        int(identity),
        landmark_map,
        namespace=parameter("namespace", namespace, NAMESPACE),
        heartbeat_period_s=float(parameter("heartbeat_period", heartbeat_period, 0.1)),
    )
    logger.info("worker %s ready with %d landmarks", identity, len(landmark_map))
    try:
        search_worker.run()
    except KeyboardInterrupt:
        rospy.signal_shutdown("interrupted")
    finally:
        search_worker.close()


@app.command(context_settings=_EXTRA)
def monitor(
    context: typer.Context,
    image_topic: Annotated[str, typer.Option(help="Images the node localizes.")] = COLOR_TOPIC,
    status_topic: Annotated[
        str, typer.Option(help="The node's status topic.")
    ] = "/cloudvslam_localizer/status",
    frames: Annotated[
        int | None, typer.Option(help="Stop after this many statuses (dropped included).")
    ] = None,
    idle_exit: Annotated[
        float, typer.Option(help="Stop after this many seconds without a message.")
    ] = 5.0,
    json_out: Annotated[Path | None, typer.Option("--json", help="Also write JSON here.")] = None,
) -> None:
    """Watch a localizer node: end-to-end latency (image -> answer), drops, statuses."""
    import json
    import time

    import rospy

    from cloudvslam.ros.monitor import Monitor
    from cloudvslam.ros.node import init_node, remapping_arguments

    init_node("cloudvslam_monitor", remapping_arguments(context.args), anonymous=True)
    _stop_on_sigterm()
    watcher = Monitor(image_topic, status_topic)
    seen_any = False
    try:
        while not rospy.is_shutdown():
            time.sleep(0.05)
            summary = watcher.summary()
            count = sum(summary.statuses.values())
            seen_any = seen_any or count > 0 or summary.images > 0
            if frames is not None and count >= frames:
                break
            if seen_any and time.monotonic() - watcher.last_message > idle_exit:
                break
    except KeyboardInterrupt:
        pass
    watcher.close()
    result = watcher.summary().to_dict()
    text = json.dumps(result, indent=2)
    typer.echo(text)
    if json_out:
        json_out.write_text(text + "\n")


def main() -> None:
    """Entry point of ``python -m cloudvslam.ros.cli`` (before the sub-app is mounted)."""
    try:
        app()
    except CloudVslamError as error:
        typer.echo(f"error: {error}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
