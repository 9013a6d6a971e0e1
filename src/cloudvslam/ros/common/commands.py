"""The commands of ``cloudvslam ros`` and ``cloudvslam ros2``, defined once.

``register_commands(app, front)`` adds ``play``, ``localize``, ``worker`` and ``monitor`` to a
typer app, over a front-end (``Ros1Front`` in ``cloudvslam.ros.cli``, ``Ros2Front`` in
``cloudvslam.ros2.cli``) that starts the node and gives the node layer. Every option can also
come from the node's ROS parameter of the same name with underscores (``--deadline-ms`` is
``deadline_ms``); a flag wins, and the node logs where each setting came from. Help texts hold
no square brackets (rich reads them as markup). The annotations are evaluated where the
commands are defined (no ``from __future__ import annotations``): they use the front-end.
"""

import difflib
import functools
import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from cloudvslam.errors import CloudVslamError, ConfigError
from cloudvslam.flags import (
    FramesOption,
    IntrinsicsOption,
    LocalizationFlags,
    localization_options,
    parse_intrinsics,
    parse_selection,
)
from cloudvslam.ros import CAMERA_INFO_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, GROUND_TRUTH_TOPIC
from cloudvslam.ros import SEARCH_NAMESPACE as NAMESPACE
from cloudvslam.ros.common.map_transform import TfFrames, tf_mode
from cloudvslam.ros.common.options import LocalizerNodeOptions
from cloudvslam.ros.common.player import PlayOptions
from cloudvslam.types import CameraRig

logger = logging.getLogger(__name__)

EXTRA_ARGUMENTS = {"allow_extra_args": True, "ignore_unknown_options": True}
STATUS_TOPIC = "/cloudvslam_localizer/status"
NODE = LocalizerNodeOptions  # the localizer node's defaults, for the help texts
FRAMES = TfFrames()
PLAY = PlayOptions()  # the player's defaults, for the help texts


def rig_of(path: str | None) -> CameraRig | None:
    """``--rig``'s rig file; one without a depth camera of its own is refused."""
    if not path:
        return None
    from cloudvslam.datasets.rig import read_rig_file

    rig = read_rig_file(Path(path))
    if rig.depth is None:
        raise ConfigError(f"--rig {path}: the rig has no depth camera (its depth is registered)")
    return rig


def start_settings(
    front: Any,
    node_name: str,
    context: typer.Context,
    anonymous: bool = False,
    lifecycle: bool = False,
):
    """The front-end's node (a managed one with ``lifecycle``) and its settings, which know
    the command's option helps (a ROS 2 node declares each setting as a parameter with its
    description)."""
    extra = {"lifecycle": True} if lifecycle else {}
    settings = front.start_settings(node_name, context.args, anonymous=anonymous, **extra)
    settings.descriptions = {
        option.name: getattr(option, "help", None) or ""
        for option in context.command.params
        if option.name is not None
    }
    return settings


NamespaceOption = Annotated[
    str | None,
    typer.Option("--namespace", help=f"Topics of the search backend (default {NAMESPACE})."),
]


def say(text: str) -> None:
    """A line for the person at the terminal (stderr, at every log level)."""
    typer.echo(text, err=True)


def ros_app(name: str, help_text: str) -> typer.Typer:
    """The typer app of ``cloudvslam ros`` or ``cloudvslam ros2``, with its ``--verbose``."""
    app = typer.Typer(
        name=name,
        help=help_text,
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
    )

    @app.callback()
    def _configure(
        verbose: Annotated[
            bool, typer.Option("--verbose", "-v", help="Log progress details.")
        ] = False,
    ) -> None:
        # A no-op when the main `cloudvslam` app configured logging already.
        logging.basicConfig(
            level=logging.INFO if verbose else logging.WARNING,
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
            stream=sys.stderr,
        )

    return app


def run_app(app: typer.Typer) -> None:
    """Run ``app`` as ``python -m``: errors as one line and exit code 1, Ctrl-C 130."""
    try:
        app()
    except CloudVslamError as error:
        typer.echo(f"error: {error}", err=True)
        sys.exit(1)
    except KeyboardInterrupt:
        sys.exit(130)


def shuts_down(front: Any) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """A command that refuses a misspelled option before it starts a node, and shuts its node
    down on every way out: an error or Ctrl-C as well as the end. Exiting with rclpy's threads
    still running aborts the process ("terminate called without an active exception", exit
    134) instead of the error's exit 1."""

    def decorate(command: Callable[..., None]) -> Callable[..., None]:
        @functools.wraps(command)
        def run(*arguments: Any, **options: Any) -> None:
            context = options.get("context")  # click's Context, typer.Context's base
            if context is not None:
                refuse_misspelled_options(context)
            if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
                # A background job (`cloudvslam ros2 record ... &`) inherits SIGINT ignored.
                signal.signal(signal.SIGINT, signal.default_int_handler)
            try:
                command(*arguments, **options)
            finally:
                front.shutdown("exit")

        return run

    return decorate


def refuse_misspelled_options(context: typer.Context) -> None:
    """The extra arguments go to ROS (remappings, ``--ros-args ...``); one that looks like
    an option of the command (``--image-qso``) is a typo, named with the option meant.

    Raises:
        ConfigError: For an extra ``--option`` close to one of the command's.
    """
    known = [name for parameter in context.command.params for name in parameter.opts]
    for argument in context.args:
        if argument == "--ros-args":
            return
        if argument.startswith("--"):
            close = difflib.get_close_matches(argument.split("=", 1)[0], known, n=1)
            if close:
                raise ConfigError(f"no such option: {argument} (did you mean {close[0]}?)")


def register_commands(app: typer.Typer, front: Any) -> None:
    """Add ``play``, ``localize``, ``worker`` and ``monitor`` over ``front`` to ``app``."""
    ros = front.name  # "ros" or "ros2"

    @app.command(context_settings=EXTRA_ARGUMENTS)
    @shuts_down(front)
    def play(
        context: typer.Context,
        dataset: Annotated[
            Path, typer.Argument(help="Dataset (TUM, 7-Scenes, or a ROS 1 or ROS 2 bag).")
        ],
        rate: Annotated[
            float | None, typer.Option(help="Speed factor of the recorded times.")
        ] = None,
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
        depth_registered: Annotated[
            bool | None,
            typer.Option(
                "--depth-registered/--depth-unregistered",
                help="Depth registered to colour, or the depth camera's own images, its camera "
                "info and extrinsic (/tf_static).",
            ),
        ] = None,
        depth_camera_info_topic: Annotated[
            str | None,
            typer.Option(help=f"Unregistered depth's camera ({PLAY.depth_camera_info_topic})."),
        ] = None,
        depth_frame: Annotated[
            str | None, typer.Option(help=f"Unregistered depth's frame ({PLAY.depth_frame}).")
        ] = None,
        tf: Annotated[
            bool | None, typer.Option("--tf/--no-tf", help="Also publish ground truth on /tf.")
        ] = None,
        stamp: Annotated[
            str | None, typer.Option(help="dataset: the recorded times; now: the publish time.")
        ] = None,
        frame_info: Annotated[
            bool | None,
            typer.Option(
                "--frame-info/--no-frame-info",
                help="Put the dataset's frame index and stamp in the colour frame_id.",
            ),
        ] = None,
        image_topic: Annotated[str | None, typer.Option(help=f"Default {COLOR_TOPIC}.")] = None,
        depth_topic: Annotated[str | None, typer.Option(help=f"Default {DEPTH_TOPIC}.")] = None,
        camera_info_topic: Annotated[
            str | None, typer.Option(help=f"Default {CAMERA_INFO_TOPIC}.")
        ] = None,
        pose_topic: Annotated[
            str | None, typer.Option(help=f"Ground truth PoseStamped ({GROUND_TRUTH_TOPIC}).")
        ] = None,
        camera_frame: Annotated[
            str | None, typer.Option(help="Frame id of the images (openni_rgb_optical_frame).")
        ] = None,
        world_frame: Annotated[
            str | None, typer.Option(help="Frame of ground truth (world).")
        ] = None,
        wait_subscribers: Annotated[
            int | None, typer.Option(help="Wait for this many image subscribers first (0).")
        ] = None,
        wait_timeout: Annotated[
            float | None, typer.Option(help="... for at most this many seconds (60).")
        ] = None,
    ) -> None:
        """Publish a dataset at its recorded rate (colour, depth, camera info, ground truth)."""
        from cloudvslam.datasets import open_dataset

        settings = start_settings(front, "cloudvslam_player", context)
        value = settings.value
        defaults = PlayOptions()
        options = PlayOptions(
            rate=value("rate", rate, defaults.rate, float),
            loop=value("loop", loop, defaults.loop, bool),
            selection=parse_selection(value("frames", frames, None)),
            color_topic=value("image_topic", image_topic, defaults.color_topic),
            depth_topic=value("depth_topic", depth_topic, defaults.depth_topic),
            camera_info_topic=value(
                "camera_info_topic", camera_info_topic, defaults.camera_info_topic
            ),
            pose_topic=value("pose_topic", pose_topic, defaults.pose_topic),
            raw=value("raw", raw, defaults.raw, bool),
            color_encoding=value("encoding", encoding, defaults.color_encoding),
            compressed=value("compressed", compressed, defaults.compressed) or None,
            depth=value("depth", depth, defaults.depth, bool),
            depth_registered=value(
                "depth_registered", depth_registered, defaults.depth_registered, bool
            ),
            depth_camera_info_topic=value(
                "depth_camera_info_topic",
                depth_camera_info_topic,
                defaults.depth_camera_info_topic,
            ),
            depth_frame=value("depth_frame", depth_frame, defaults.depth_frame),
            publish_tf=value("tf", tf, defaults.publish_tf, bool),
            stamp=value("stamp", stamp, defaults.stamp),
            camera_frame=value("camera_frame", camera_frame, defaults.camera_frame),
            world_frame=value("world_frame", world_frame, defaults.world_frame),
            frame_info=value("frame_info", frame_info, defaults.frame_info, bool),
            wait_subscribers=value("wait_subscribers", wait_subscribers, 0, int),
            wait_timeout_s=value("wait_timeout", wait_timeout, defaults.wait_timeout_s, float),
        )
        source = open_dataset(
            Path(value("dataset", str(dataset), str(dataset))),
            parse_intrinsics(value("intrinsics", intrinsics, None)),
        )
        settings.refuse_unknown()
        settings.log(f"{ros} play")
        player, links = front.start_player(source, options)
        if options.wait_subscribers:
            say(
                f"waiting for {options.wait_subscribers} subscriber(s) of {options.color_topic} "
                f"(the localizer; the monitor too, if one runs), at most "
                f"{options.wait_timeout_s:g} s"
            )
        try:
            player.wait_for_subscribers()
            stats = player.play()
        except KeyboardInterrupt:
            front.shutdown("interrupted")
            return
        finally:
            links.close()
        say(
            f"published {stats.published} frames in {stats.seconds:.1f} s "
            f"({stats.late} late, {stats.unreadable} unreadable, {stats.loops} pass(es))"
        )
        front.shutdown("done")

    image_qos_help = "ROS 2: sensor (best effort, newest only) or reliable image subscription."

    @app.command(context_settings=EXTRA_ARGUMENTS)
    @shuts_down(front)
    @localization_options
    def localize(
        context: typer.Context,
        localization: LocalizationFlags,
        db: Annotated[
            Path | None, typer.Option("--db", help="Landmark database (or the db parameter).")
        ] = None,
        image_topic: Annotated[str | None, typer.Option(help=f"Default {COLOR_TOPIC}.")] = None,
        compressed: Annotated[
            bool | None,
            typer.Option("--compressed/--raw", help="Subscribe to IMAGE_TOPIC/compressed."),
        ] = None,
        image_qos: Annotated[
            str | None, typer.Option(help=image_qos_help, hidden=ros != "ros2")
        ] = None,
        camera_info_topic: Annotated[
            str | None, typer.Option(help=f"Default {CAMERA_INFO_TOPIC}.")
        ] = None,
        intrinsics: IntrinsicsOption = None,
        depth: Annotated[
            bool | None,
            typer.Option(
                "--depth/--no-depth",
                help="Subscribe to depth for the RGB-D pose (on; --pose pnp needs none).",
            ),
        ] = None,
        depth_topic: Annotated[
            str | None,
            typer.Option(
                help=f"Depth registered to colour, 32FC1 m or 16UC1 mm ({NODE.depth_topic}).",
            ),
        ] = None,
        depth_slop_ms: Annotated[
            float | None,
            typer.Option(
                help="Largest colour-depth stamp difference of a pair, ms "
                f"({NODE.depth_slop_ms:g})."
            ),
        ] = None,
        depth_wait_ms: Annotated[
            float | None,
            typer.Option(
                help="Wait this long after a colour image for its depth, ms "
                f"({NODE.depth_wait_ms:g})."
            ),
        ] = None,
        depth_camera_info_topic: Annotated[
            str | None,
            typer.Option(
                help="Unregistered depth: its camera's CameraInfo (extrinsic from TF).",
            ),
        ] = None,
        rig: Annotated[
            Path | None,
            typer.Option(
                "--rig", help="Unregistered depth: rig.json with the depth camera and extrinsic."
            ),
        ] = None,
        no_prior: Annotated[
            bool | None,
            typer.Option("--no-prior", help="Search every frame as if just switched on."),
        ] = None,
        tf: Annotated[
            str | None,
            typer.Option(
                help="TF published: auto (map -> odom once odom -> base is heard), odom, "
                "base (map -> base), camera (map -> camera) or off (auto).",
            ),
        ] = None,
        map_frame: Annotated[str | None, typer.Option(help=f"Default {FRAMES.map_frame}.")] = None,
        odom_frame: Annotated[
            str | None, typer.Option(help=f"Default {FRAMES.odom_frame}.")
        ] = None,
        base_frame: Annotated[
            str | None, typer.Option(help=f"Default {FRAMES.base_frame}.")
        ] = None,
        camera_frame: Annotated[
            str | None, typer.Option(help="Default: the image header's frame_id.")
        ] = None,
        transform_tolerance: Annotated[
            float | None,
            typer.Option(
                help=f"map -> odom is post-dated by this, s ({FRAMES.transform_tolerance_s:g})."
            ),
        ] = None,
        path_length: Annotated[
            int | None,
            typer.Option(
                help=f"Poses kept in the published path ({NODE.path_length}).",
            ),
        ] = None,
        path_period: Annotated[
            float | None,
            typer.Option(help=f"Publish the path at most this often, s ({NODE.path_period_s:g})."),
        ] = None,
        namespace: NamespaceOption = None,
        heartbeat_timeout: Annotated[
            float | None,
            typer.Option(help=f"{ros} backend: a silent worker is dead after this, s (0.5)."),
        ] = None,
        startup_timeout: Annotated[
            float | None,
            typer.Option(help=f"{ros} backend: wait for the workers this long, s (60)."),
        ] = None,
        stats_period: Annotated[
            float | None, typer.Option(help="Print statistics every this many seconds (10).")
        ] = None,
        out: Annotated[
            Path | None,
            typer.Option("--out", "-o", help="Write a results folder at shutdown (SIGTERM too)."),
        ] = None,
        force: Annotated[
            bool | None,
            typer.Option(
                "--force", help="Replace an existing results folder cloudvslam wrote (--out)."
            ),
        ] = None,
        viz: Annotated[
            str | None,
            typer.Option(
                help="Watch the node in Rerun: rrd writes recording.rrd into --out's folder at "
                "shutdown; live serves the web viewer on 127.0.0.1 (its address is printed).",
            ),
        ] = None,
        lifecycle: Annotated[
            bool,
            typer.Option(
                "--lifecycle",
                help="ROS 2: a managed node (Nav2's lifecycle manager configures, activates).",
            ),
        ] = False,
    ) -> None:
        """Localize the images of a topic; publish the pose, path, status (and TF)."""
        from cloudvslam.ros.common.master import HEARTBEAT_TIMEOUT_S, STARTUP_TIMEOUT_S
        from cloudvslam.ros.common.run import (
            NodeSettings,
            run_localizer,
            run_managed_localizer,
        )

        # The flags before the node exists (a refused --out starts nothing), the parameters after.
        check_results_folder(out, bool(force), db, localization.config, rig)
        settings = start_settings(front, "cloudvslam_localizer", context, lifecycle=lifecycle)
        value = settings.value
        if value("lifecycle", lifecycle or None, False, bool) != lifecycle:
            raise ConfigError(
                "lifecycle is a flag, not a parameter: the kind of node is chosen before its "
                "parameters are read (use --lifecycle)"
            )
        database = value("db", db and str(db), None)
        if not database:
            raise ConfigError("--db (or the db parameter) is required")
        rig_file = value("rig", rig and str(rig), None)
        defaults = LocalizerNodeOptions()
        options = LocalizerNodeOptions(
            image_topic=value("image_topic", image_topic, defaults.image_topic),
            compressed=value("compressed", compressed, defaults.compressed, bool),
            camera_info_topic=value(
                "camera_info_topic", camera_info_topic, defaults.camera_info_topic
            ),
            use_prior=not value("no_prior", no_prior, False, bool),
            tf=tf_mode(value("tf", tf, defaults.tf.value)),
            tf_frames=TfFrames(
                map_frame=value("map_frame", map_frame, FRAMES.map_frame),
                odom_frame=value("odom_frame", odom_frame, FRAMES.odom_frame),
                base_frame=value("base_frame", base_frame, FRAMES.base_frame),
                camera_frame=value("camera_frame", camera_frame, FRAMES.camera_frame),
                transform_tolerance_s=value(
                    "transform_tolerance",
                    transform_tolerance,
                    FRAMES.transform_tolerance_s,
                    float,
                ),
            ),
            depth=value("depth", depth, defaults.depth, bool),
            depth_topic=value("depth_topic", depth_topic, defaults.depth_topic),
            depth_slop_ms=value("depth_slop_ms", depth_slop_ms, defaults.depth_slop_ms, float),
            depth_wait_ms=value("depth_wait_ms", depth_wait_ms, defaults.depth_wait_ms, float),
            depth_camera_info_topic=value(
                "depth_camera_info_topic",
                depth_camera_info_topic,
                defaults.depth_camera_info_topic,
            ),
            depth_rig=rig_of(rig_file),
            path_length=value("path_length", path_length, defaults.path_length, int),
            path_period_s=value("path_period", path_period, defaults.path_period_s, float),
        )
        if ros == "ros2":
            options.image_qos = value("image_qos", image_qos, defaults.image_qos)
        results_folder = value("out", out and str(out), None, Path)
        node_settings = NodeSettings(
            database=Path(database),
            options=options,
            intrinsics=parse_intrinsics(value("intrinsics", intrinsics, None)),
            namespace=value("namespace", namespace, NAMESPACE),
            heartbeat_timeout_s=value(
                "heartbeat_timeout", heartbeat_timeout, HEARTBEAT_TIMEOUT_S, float
            ),
            startup_timeout_s=value("startup_timeout", startup_timeout, STARTUP_TIMEOUT_S, float),
            out=results_folder,
            stats_period_s=value("stats_period", stats_period, 10.0, float),
            force=value("force", force, False, bool),
            viz=viz_mode(value("viz", viz, None), results_folder is not None),
        )
        check_results_folder(
            node_settings.out,
            node_settings.force,
            node_settings.database,
            localization.config,
            rig_file,
        )
        localization_settings, backend_name = settings.localization(localization)
        settings.refuse_unknown()
        settings.log(f"{ros} localize")
        runner = run_managed_localizer if lifecycle else run_localizer
        run = runner(front, node_settings, localization_settings, backend_name, settings, say)
        if run.node is not None:
            say(run.node.counts_line())
        front.shutdown("done")

    @app.command(context_settings=EXTRA_ARGUMENTS)
    @shuts_down(front)
    def worker(
        context: typer.Context,
        worker_id: Annotated[
            int | None, typer.Option("--id", help="This worker's id, unique per master.")
        ] = None,
        db: Annotated[
            Path | None, typer.Option("--db", help="Landmark database: the master's.")
        ] = None,
        namespace: NamespaceOption = None,
        heartbeat_period: Annotated[
            float | None, typer.Option(help="Seconds between heartbeats (0.1).")
        ] = None,
    ) -> None:
        """A search worker of the ros/ros2 backend: answers the parts the master assigns it."""
        from cloudvslam.database import LandmarkMap

        _single_threaded()
        name = f"cloudvslam_worker_{worker_id if worker_id is not None else 0}"
        settings = start_settings(front, name, context)
        identity = settings.value("id", worker_id, None)
        database = settings.value("db", db and str(db), None)
        if identity is None or not database:
            raise ConfigError("--id and --db (or the id and db parameters) are required")
        space = settings.value("namespace", namespace, NAMESPACE)
        period = settings.value("heartbeat_period", heartbeat_period, 0.1, float)
        settings.refuse_unknown()
        settings.log(f"{ros} worker")
        landmark_map = LandmarkMap.load(Path(database))
        search_worker, links = front.start_worker(int(identity), landmark_map, space, period)
        say(f"worker {identity} ready with {len(landmark_map)} landmarks on {space}")
        try:
            search_worker.run()
        except KeyboardInterrupt:
            pass
        finally:
            links.close()
            front.shutdown("done")

    @app.command(context_settings=EXTRA_ARGUMENTS)
    @shuts_down(front)
    def monitor(
        context: typer.Context,
        image_topic: Annotated[str, typer.Option(help="Images the node localizes.")] = COLOR_TOPIC,
        status_topic: Annotated[str, typer.Option(help="The node's status topic.")] = STATUS_TOPIC,
        frames: Annotated[
            int | None, typer.Option(help="Stop after this many statuses (dropped included).")
        ] = None,
        idle_exit: Annotated[
            float, typer.Option(help="Stop after this many seconds without a message.")
        ] = 5.0,
        every: Annotated[
            float, typer.Option(help="Print a summary line every this many seconds.")
        ] = 2.0,
        json_out: Annotated[
            Path | None, typer.Option("--json", help="Also write the summary as JSON here.")
        ] = None,
        force: Annotated[bool, typer.Option(help="Replace an existing --json file.")] = False,
    ) -> None:
        """Watch a localizer node: a live summary, then latency (image -> answer) and drops."""
        from cloudvslam.outputs import check_output_file

        if json_out is not None:
            check_output_file(json_out, force)  # before the node exists
        start_settings(front, "cloudvslam_monitor", context, anonymous=True)
        watcher, stop_watching = front.start_monitor(image_topic, status_topic)
        watch(watcher, front.running, frames, idle_exit, every, json_out, force)
        stop_watching()
        front.shutdown("done")


def viz_mode(mode: str | None, results_folder: bool) -> str | None:
    """``--viz``: rrd (with a results folder to hold the recording) or live, with the Rerun
    SDK installed; checked before the node starts.

    Raises:
        ConfigError: For another mode, rrd without --out, or no Rerun SDK.
    """
    if mode is None:
        return None
    from cloudvslam.viz import check_mode, require_rerun

    check_mode(mode, results_folder)
    require_rerun()
    return mode


def check_results_folder(out: Path | None, force: bool, *inputs: Path | str | None) -> None:
    """The localizer's results folder by the output rule (``outputs.check_output``), before
    any node or backend starts: an existing folder is replaced only with ``force`` and only if
    it holds results, never an input (the database, the config and rig files)."""
    from cloudvslam.outputs import RESULTS, check_output

    if out is not None:
        check_output(Path(out), force, RESULTS, inputs)


def stop_on_sigterm(front: Any) -> None:
    """SIGTERM (roslaunch, ros2 launch, kill) stops a node's loop as a shutdown does."""
    signal.signal(signal.SIGTERM, lambda *_: front.shutdown("SIGTERM"))


def _single_threaded() -> None:
    """One thread per worker: the workers are the parallelism (as in the process backend)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2

    cv2.setNumThreads(1)


def watch(
    watcher, running, frames, idle_exit: float, every: float, json_out, force: bool = False
) -> None:
    """The monitor's loop: live summary lines on stderr, then the summary on stdout."""
    seen_any = False
    next_line = time.monotonic() + every
    try:
        while running():
            time.sleep(0.05)
            count = watcher.count
            seen_any = seen_any or count > 0 or watcher.summary().images > 0
            if seen_any and time.monotonic() >= next_line:
                next_line = time.monotonic() + every
                say(watcher.live_line())
            if frames is not None and count >= frames:
                break
            if seen_any and time.monotonic() - watcher.last_message > idle_exit:
                break
    except KeyboardInterrupt:
        pass
    summary = watcher.summary()
    typer.echo(summary.text())
    if json_out:
        from cloudvslam.outputs import write_output_text

        write_output_text(Path(json_out), json.dumps(summary.to_dict(), indent=2) + "\n", force)
