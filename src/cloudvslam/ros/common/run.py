"""``ros localize`` and ``ros2 localize``, shared: settings, backend, the node, the ready line,
statistics, and the results folder written on every way out (Ctrl-C, SIGTERM, the end).

Every localizer is built by ``assembly`` as ``cloudvslam localize`` builds it, so the poses
are the same. The backends of the registry start as everywhere; ``ros`` and ``ros2`` start
the front-end's own search master over its topics.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from cloudvslam.backends.base import SearchBackend
from cloudvslam.datasets.intrinsics import Intrinsics
from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.localizer import LocalizerNode, LocalizerNodeOptions
from cloudvslam.ros.common.settings import EffectiveSettings
from cloudvslam.types import LocalizationResult

logger = logging.getLogger(__name__)

SHUTDOWN_WAIT_S = 5.0


class FrontEnd(Protocol):
    """What differs between ROS 1 and ROS 2 when a localizer node runs."""

    name: str  # "ros" or "ros2"

    def start_settings(self, node_name: str, arguments: list[str]) -> EffectiveSettings:
        """Start this process's node; its parameters, for the settings."""
        ...

    def start_localizer(
        self, node_factory: Callable[[Any], LocalizerNode], options: LocalizerNodeOptions
    ) -> tuple[LocalizerNode, Any]:
        """Create the links, the node over them (``node_factory(links)``), subscribe."""
        ...

    def search_transport(
        self,
        task_settings: Any,
        fingerprint: str,
        workers: int,
        namespace: str,
        heartbeat_timeout_s: float,
        startup_timeout_s: float,
    ) -> Any:
        """The front-end's search master (``--backend ros`` / ``ros2``), started."""
        ...

    def published_topics(self, links: Any) -> dict[str, str]: ...

    def shutdown(self, reason: str) -> None: ...


@dataclass
class NodeSettings:
    """The node's own settings (besides the localization group)."""

    database: Path
    options: LocalizerNodeOptions
    intrinsics: Intrinsics | None
    namespace: str
    heartbeat_timeout_s: float
    startup_timeout_s: float
    out: Path | None
    stats_period_s: float


@dataclass
class LocalizeRun:
    node: LocalizerNode
    results: list[LocalizationResult]
    description: dict
    out: Path | None


def run_localizer(
    front: FrontEnd,
    node_settings: NodeSettings,
    settings: Any,
    backend_name: str,
    effective: EffectiveSettings,
    say: Callable[[str], None],
) -> LocalizeRun:
    """Run the localizer node until shutdown; write the results folder if asked.

    Raises:
        ConfigError: For a backend the node cannot use.
        DatabaseError, BackendError: If the database or the backend cannot start.
    """
    from cloudvslam.assembly import load_map, make_localizer, task_settings_of

    if backend_name == "remote" or settings.backend.extract_on == "cloud":
        raise ConfigError(
            f"{front.name} localize extracts features itself and runs the search on a backend; "
            "--backend remote and --extract-on cloud are for `cloudvslam localize`"
        )
    if backend_name in ("ros", "ros2") and backend_name != front.name:
        raise ConfigError(
            f"--backend {backend_name} needs `cloudvslam {backend_name} localize`; a process is "
            "a ROS 1 or a ROS 2 node, not both"
        )
    loaded = load_map(node_settings.database)
    landmark_map = loaded.landmark_map
    options = node_settings.options
    camera = landmark_map.cameras[0] if landmark_map.cameras else None
    if node_settings.intrinsics is not None and camera is not None:
        camera = node_settings.intrinsics.camera(camera.width, camera.height)
    options.camera = camera
    options.map_name = node_settings.database.name
    options.deadline_ms = settings.backend.deadline_ms
    task_settings = task_settings_of(settings)
    if backend_name == front.name:
        from cloudvslam.ros.wire import map_fingerprint

        transport = front.search_transport(
            task_settings,
            map_fingerprint(
                landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
            ),
            settings.backend.workers,
            node_settings.namespace,
            node_settings.heartbeat_timeout_s,
            node_settings.startup_timeout_s,
        )
        backend = SearchBackend(transport, networked=True)
    else:
        from cloudvslam.backends.registry import make_backend

        backend = make_backend(
            settings.backend, node_settings.database, task_settings, landmark_map
        )
    stop = threading.Event()
    results: list[LocalizationResult] = []
    node = None
    description: dict = {}
    try:
        # Ray installs its own SIGTERM handler when it starts (it exits at once): ours comes
        # after, so that SIGTERM stops the loop and the results are written, for every backend.
        _stop_on_signals(stop, front)
        localizer = make_localizer(loaded, settings, backend)
        # Depth only for a pose that uses it (``--pose pnp`` subscribes to colour only).
        options.depth = options.depth and localizer.needs_depth
        node, links = front.start_localizer(
            lambda node_links: LocalizerNode(localizer, backend, options, node_links), options
        )
        topics = front.published_topics(links)
        depth = f" and {options.depth_topic}" if options.depth else ", colour only"
        workers = backend.workers
        say(
            f"ready: backend {backend_name} ({workers} worker{'s' if workers != 1 else ''} "
            f"live); subscribed to {node.image_topic}{depth} (camera info "
            f"{options.camera_info_topic}); "
            f"publishing {', '.join(topics.values())}"
        )
        say(effective.summary())
        try:
            node.spin(
                stop,
                tick=lambda: say(f"stats: {node.statistics_line()}"),
                tick_period_s=node_settings.stats_period_s,
            )
        except KeyboardInterrupt:
            stop.set()
        closing = getattr(links, "close", None)
        if closing is not None:
            closing()
    finally:
        # The workers may be gone already (a SIGTERM to the whole process group reaches
        # Ray's and the process backend's too): never wait long for them before writing.
        description = _within(backend.describe, SHUTDOWN_WAIT_S, {"backend": backend_name})
        if node is not None:
            results = list(node.results)
            say(f"stats: {node.statistics_line()}")
            if node_settings.out is not None:
                write_ros_results(
                    node_settings.out,
                    results,
                    settings,
                    backend_name,
                    description,
                    node,
                    effective,
                    node_settings.database,
                )
                say(f"results in {node_settings.out}")
        _within(backend.close, SHUTDOWN_WAIT_S, None)
    return LocalizeRun(node, results, description, node_settings.out)


def _within(call: Callable[[], Any], timeout_s: float, fallback: Any) -> Any:
    """``call()``, or ``fallback`` if it raises or takes longer than ``timeout_s``."""
    outcome: list = []

    def run() -> None:
        try:
            outcome.append(call())
        except Exception as error:
            logger.warning("%s at shutdown: %s", getattr(call, "__name__", "call"), error)

    thread = threading.Thread(target=run, name="cloudvslam-shutdown", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if not outcome:
        if thread.is_alive():
            logger.warning("%s did not return within %.0f s", call.__name__, timeout_s)
        return fallback
    return outcome[0]


def _stop_on_signals(stop: threading.Event, front: FrontEnd) -> None:
    """SIGTERM (roslaunch, kill, a service manager) and Ctrl-C stop the node's loop; a second
    one interrupts whatever is still running."""

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        logger.info("signal %d: stopping", signum)
        stop.set()  # the node shuts down after the results are written

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def write_ros_results(
    out: Path,
    results: list[LocalizationResult],
    settings: Any,
    backend_name: str,
    description: dict,
    node: LocalizerNode,
    effective: EffectiveSettings,
    database: Path,
) -> None:
    """The results folder of a node's run: trajectory, ``frames.csv``, metrics, config.

    Frames are in the order of their frame index: the dataset's when the player sent it in
    the frame ids (then the stamps are the dataset's too), else the order of arrival.
    """
    from cloudvslam import __version__
    from cloudvslam.results import write_run

    ordered = sorted(results, key=lambda result: (result.frame_index, result.timestamp_ns))
    localization = settings.model_dump()
    localization["backend"]["name"] = backend_name
    tagged = node.tagged_frames
    effective_config = {
        "cloudvslam": __version__,
        "source": node.image_topic,
        "stamps": (
            "dataset: the recorded stamps and frame indices the player put in the frame ids"
            if tagged and tagged == len(results)
            else "header: the images' header stamps; frame indices count received images"
            if not tagged
            else f"mixed: {tagged} of {len(results)} frames carried the player's frame ids"
        ),
        "database": str(database),
        "localization": localization,
        "settings": effective.to_dict(),
        "backend": description,
    }
    statistics = node.statistics()
    metrics = {
        "run": {
            "received": statistics["received"],
            "processed": statistics["processed"],
            "dropped": statistics["dropped"],
            "malformed": statistics["malformed"],
            "statuses": statistics["statuses"],
        }
    }
    write_run(out, ordered, effective_config, metrics)
