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
        """Create the links (publishers), the node over them (``node_factory(links)``); the
        caller subscribes (``links.subscribe(node)``)."""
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

    def manage(self, steps: Any) -> None:
        """Let the node's lifecycle transitions drive ``steps`` (ROS 2's managed node)."""
        ...

    def running(self) -> bool: ...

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
    force: bool = False  # replace an existing results folder at out
    viz: str | None = None  # rrd (recording.rrd in out) or live (the web viewer); None: none


@dataclass
class LocalizeRun:
    node: LocalizerNode | None  # None: a managed node never configured
    results: list[LocalizationResult]
    description: dict
    out: Path | None


class LocalizerSession:
    """One localizer node's resources, in the steps of a ROS 2 managed (lifecycle) node:
    ``configure`` loads the map and starts the backend, the localizer and its publishers;
    ``activate`` subscribes; ``deactivate`` unsubscribes (nothing more is published);
    ``cleanup`` stops the backend and frees the map. The frames localized in every active
    period are kept for the results folder (``write_results``).

    Raises (``configure``):
        ConfigError: For a backend the node cannot use.
        DatabaseError, BackendError: If the database or the backend cannot start.
    """

    def __init__(
        self,
        front: FrontEnd,
        node_settings: NodeSettings,
        settings: Any,
        backend_name: str,
        effective: EffectiveSettings,
        say: Callable[[str], None],
    ) -> None:
        if backend_name == "remote" or settings.backend.extract_on == "cloud":
            raise ConfigError(
                f"{front.name} localize extracts features itself and runs the search on a "
                "backend; --backend remote and --extract-on cloud are for `cloudvslam localize`"
            )
        if backend_name in ("ros", "ros2") and backend_name != front.name:
            raise ConfigError(
                f"--backend {backend_name} needs `cloudvslam {backend_name} localize`; a process "
                "is a ROS 1 or a ROS 2 node, not both"
            )
        self.front, self.node_settings, self.settings = front, node_settings, settings
        self.backend_name, self.effective, self.say = backend_name, effective, say
        self.backend: SearchBackend | None = None
        self.node: LocalizerNode | None = None
        self.links: Any = None
        self.results: list[LocalizationResult] = []  # of the sessions cleaned up
        self.description: dict = {}
        self.last_node: LocalizerNode | None = None  # for the results' statistics
        self.viz: Any = None  # the viewer's session (viz.session.VizSession), with --viz

    def configure(self) -> None:
        """The map, the backend, the localizer and its publishers (not yet subscribed)."""
        from cloudvslam.assembly import load_map, make_localizer

        node_settings, settings = self.node_settings, self.settings
        loaded = load_map(node_settings.database)
        options = node_settings.options
        camera = loaded.landmark_map.cameras[0] if loaded.landmark_map.cameras else None
        if node_settings.intrinsics is not None and camera is not None:
            camera = node_settings.intrinsics.camera(camera.width, camera.height)
        options.camera = camera
        options.map_name = node_settings.database.name
        options.deadline_ms = settings.backend.deadline_ms
        options.pipeline = settings.playback.pipeline
        backend = self.backend = self._backend(loaded.landmark_map)
        localizer = make_localizer(loaded, settings, backend)
        # Depth only for a pose that uses it (``--pose pnp`` subscribes to colour only).
        options.depth = options.depth and localizer.needs_depth
        self.node, self.links = self.front.start_localizer(
            lambda node_links: LocalizerNode(localizer, backend, options, node_links), options
        )
        self.last_node = self.node
        self._watch(localizer, self.node)

    def _watch(self, localizer: Any, node: LocalizerNode) -> None:
        """``--viz``: the viewer's logger is told of every search round and every frame with
        its image (started once: a managed node may be configured again)."""
        mode = self.node_settings.viz
        if mode is None:
            return
        if self.viz is None:
            from cloudvslam.viz.session import start_node_viz

            self.viz = start_node_viz(
                mode,
                self.node_settings.out,
                self.node_settings.database,
                self.settings.search.plane,
            )
            if self.viz.url is not None:
                self.say(f"viewer at {self.viz.url}")
        viewer = self.viz.logger
        localizer.search.trace = viewer.search_recorder
        node.on_frame = lambda result, frame: viewer.record(result, frame, node.dropped_total)

    def _backend(self, landmark_map: Any) -> SearchBackend:
        from cloudvslam.assembly import task_settings_of

        node_settings, settings = self.node_settings, self.settings
        task_settings = task_settings_of(settings)
        if self.backend_name != self.front.name:
            from cloudvslam.backends.registry import make_backend

            return make_backend(
                settings.backend, node_settings.database, task_settings, landmark_map
            )
        from cloudvslam.ros.wire import map_fingerprint

        transport = self.front.search_transport(
            task_settings,
            map_fingerprint(
                landmark_map.ids, landmark_map.world_from_cam, landmark_map.descriptors
            ),
            settings.backend.workers,
            node_settings.namespace,
            node_settings.heartbeat_timeout_s,
            node_settings.startup_timeout_s,
        )
        return SearchBackend(transport, networked=True)

    def activate(self) -> None:
        """Subscribe; say what the node listens to and publishes."""
        assert self.node is not None and self.backend is not None
        options = self.node_settings.options
        self.links.subscribe(self.node)
        topics = self.front.published_topics(self.links)
        depth = f" and {options.depth_topic}" if options.depth else ", colour only"
        workers = self.backend.workers
        self.say(
            f"ready: backend {self.backend_name} ({workers} worker{'s' if workers != 1 else ''} "
            f"live); subscribed to {self.node.image_topic}{depth} (camera info "
            f"{options.camera_info_topic}); "
            f"publishing {', '.join(topics.values())}"
        )
        self.say(self.effective.summary())

    def spin(self, stop: threading.Event) -> None:
        """Localize frames until ``stop`` is set or the node shuts down."""
        assert self.node is not None
        node = self.node
        try:
            node.spin(
                stop,
                tick=lambda: self.say(f"stats: {node.statistics_line()}"),
                tick_period_s=self.node_settings.stats_period_s,
            )
        except KeyboardInterrupt:
            stop.set()

    def deactivate(self) -> None:
        """Unsubscribe (and stop the node's timers and services)."""
        closing = getattr(self.links, "close", None)
        if closing is not None:
            closing()

    def cleanup(self) -> None:
        """Stop the backend and free the map; keep the frames for the results folder. The
        workers may be gone already (a SIGTERM to the whole process group reaches Ray's and the
        process backend's too): never wait long for them."""
        if self.backend is not None:
            self.description = _within(
                self.backend.describe, SHUTDOWN_WAIT_S, {"backend": self.backend_name}
            )
        if self.node is not None:
            self.results.extend(self.node.results)
            self.say(f"stats: {self.node.statistics_line()}")
        if self.backend is not None:
            _within(self.backend.close, SHUTDOWN_WAIT_S, None)
        self.backend = self.node = self.links = None

    def write_results(self) -> None:
        """The results folder, staged and moved into place (``outputs.output_folder``)."""
        from cloudvslam.outputs import RESULTS, output_folder

        out, force = self.node_settings.out, self.node_settings.force
        if out is None or self.last_node is None:
            self._close_viz(None)
            return
        with output_folder(out, force, RESULTS, (self.node_settings.database,)) as staging:
            write_ros_results(
                staging,
                self.results,
                self.settings,
                self.backend_name,
                self.description,
                self.last_node,
                self.effective,
                self.node_settings.database,
            )
        self.say(f"results in {out}")
        self._close_viz(out)

    def _close_viz(self, results_folder: Path | None) -> None:
        """The viewer's recording into the results folder (dropped without one)."""
        viz, self.viz = self.viz, None
        if viz is not None and (recording := viz.close(results_folder)) is not None:
            self.say(f"recording in {recording}")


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
    session = LocalizerSession(front, node_settings, settings, backend_name, effective, say)
    stop = threading.Event()
    try:
        session.configure()
        # Ray installs its own SIGTERM handler when it starts (it exits at once): ours comes
        # after, so that SIGTERM stops the loop and the results are written, for every backend.
        _stop_on_signals(front, stop)
        session.activate()
        session.spin(stop)
        session.deactivate()
    finally:
        session.cleanup()
        session.write_results()
    assert session.last_node is not None
    return LocalizeRun(session.last_node, session.results, session.description, node_settings.out)


class ManagedSteps:
    """A ``LocalizerSession`` driven by a managed node's transitions (ROS 2 lifecycle, from
    the node's thread), while ``run`` localizes in the caller's thread whenever it is active.

    Args:
        session: The session (nothing made yet: the node starts unconfigured).
    """

    def __init__(self, session: LocalizerSession) -> None:
        self.session = session
        self.active = threading.Event()
        self.halt = threading.Event()  # the loop leaves its spin: deactivated, or stopping
        self.finished = threading.Event()  # shut down
        self._idle = threading.Event()  # the loop is not inside a frame
        self._idle.set()

    def configure(self) -> None:
        self.session.configure()
        self.session.say(f"configured: map {self.session.node_settings.database} loaded")

    def activate(self) -> None:
        self.session.activate()
        self.halt.clear()
        self.active.set()

    def deactivate(self) -> None:
        """Stop localizing (the frame in progress ends first), then unsubscribe."""
        self.active.clear()
        self.halt.set()
        if not self._idle.wait(SHUTDOWN_WAIT_S):
            logger.warning("the frame in progress did not end within %.0f s", SHUTDOWN_WAIT_S)
        self.session.deactivate()
        self.session.say("inactive: unsubscribed")

    def cleanup(self) -> None:
        if self.active.is_set():
            self.deactivate()
        self.session.cleanup()
        self.session.say("unconfigured: backend stopped, map freed")

    def shutdown(self) -> None:
        if self.session.node is not None:
            self.cleanup()
        self.finished.set()
        self.halt.set()

    def run(self, stop: threading.Event) -> None:
        """Localize while active, until shutdown, ``stop``, or the node's end."""
        while not (stop.is_set() or self.finished.is_set()) and self.session.front.running():
            if not self.active.wait(0.1):
                continue
            self._idle.clear()
            try:
                self.session.spin(self.halt)
            finally:
                self._idle.set()


def run_managed_localizer(
    front: FrontEnd,
    node_settings: NodeSettings,
    settings: Any,
    backend_name: str,
    effective: EffectiveSettings,
    say: Callable[[str], None],
) -> LocalizeRun:
    """The localizer as a managed node: it starts unconfigured, and its lifecycle
    transitions configure, activate, deactivate and clean it up; the results folder (if
    asked) holds every frame localized while active, written at the end."""
    session = LocalizerSession(front, node_settings, settings, backend_name, effective, say)
    steps = ManagedSteps(session)
    stop = threading.Event()
    _stop_on_signals(front, stop, steps.halt)
    front.manage(steps)
    say("unconfigured: waiting for the lifecycle transitions (configure, activate)")
    try:
        steps.run(stop)
    finally:
        if session.node is not None:
            if steps.active.is_set():
                steps.deactivate()
            session.cleanup()
        session.write_results()
    node = session.last_node
    return LocalizeRun(node, session.results, session.description, node_settings.out)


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


def _stop_on_signals(front: FrontEnd, stop: threading.Event, *also: threading.Event) -> None:
    """SIGTERM (roslaunch, kill, a service manager) and Ctrl-C set ``stop`` (and ``also``),
    which stops the node's loop; a second one interrupts whatever is still running."""

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        logger.info("signal %d: stopping", signum)
        stop.set()  # the node shuts down after the results are written
        for event in also:
            event.set()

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
    write_run(out, ordered, effective_config, metrics, None)  # the colour camera's poses
