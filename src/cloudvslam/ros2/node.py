"""rclpy started once per process, on loopback unless told otherwise; ROS 2 parameters that
mirror command-line options; the QoS profiles of cloudvslam's topics.

DDS has no authentication either, and by default discovers peers on the whole subnet. So a
cloudvslam ROS 2 process given none of ``ROS_AUTOMATIC_DISCOVERY_RANGE``, ``ROS_LOCALHOST_ONLY``,
``ROS_STATIC_PEERS`` and ``FASTDDS_DEFAULT_PROFILES_FILE`` keeps every socket on loopback (a
Fast DDS profile of shared memory and UDP on 127.0.0.1; ``ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST`` with another RMW): it discovers, and is discovered by, this machine's nodes only
(other nodes of the run: ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` or the same profile).
Several machines: ``ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET`` and one ``ROS_DOMAIN_ID`` on each
(docs/ros2.md).

Callbacks run on one executor in a background thread, so that the command's own loop (the
localizer, a worker's tasks) runs in the main thread as with ROS 1. The executor is rclpy's
events executor where rclpy has it (Kilted): it waits and dispatches in C++, where the Python
multi-threaded executor rebuilds its wait set in Python on every turn, holding the GIL (py-spy
on a localizer at 30 Hz: about half of its samples). ``CLOUDVSLAM_ROS2_EXECUTOR=multithreaded``
picks the Python one. The events executor (rclpy 9.1) fails on a subscription callback that
takes a ``MessageInfo``: cloudvslam's callbacks take the message only.
"""

from __future__ import annotations

import contextlib
import importlib.metadata
import logging
import os
import threading
from collections.abc import MutableMapping
from enum import Enum
from pathlib import Path
from typing import Any

from cloudvslam.errors import ConfigError
from cloudvslam.ros2 import DISCOVERY_VARIABLES
from cloudvslam.ros2.rclpy_imports import (
    DurabilityPolicy,
    EventsExecutor,
    HistoryPolicy,
    LifecycleNode,
    MultiThreadedExecutor,
    Node,
    QoSProfile,
    ReliabilityPolicy,
    Time,
    qos_profile_sensor_data,
    rclpy,
)

logger = logging.getLogger(__name__)

PARAMETER_SOURCE = "ROS parameter"
ROS2_NODE_PARAMETERS = ("use_sim_time", "start_type_description_service")

# Images: the sensor-data profile (best effort, keep last 5) on the subscriber side, so that a
# late image is never re-sent; publishers are reliable, which serves reliable and best-effort
# subscribers alike. The subscriber keeps 5, not 1: images that queue up while the node is
# busy reach its one-frame slot, which keeps the newest and counts the others as dropped
# (a depth of 1 would let DDS replace them unseen). Poses, paths, statuses and the search:
# reliable. Camera info, the path and the search settings: transient local, so that late
# subscribers get the last one.
SENSOR_QOS = qos_profile_sensor_data
LATEST_IMAGE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT
)
RELIABLE_IMAGE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE
)
IMAGE_PUBLISHER_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.RELIABLE
)
RELIABLE_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE
)
LATCHED_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
# tf2's static listener: reliable, transient local (a late subscriber hears the mounting).
TF_STATIC_QOS = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=100,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)


def image_subscription_qos(kind: str) -> QoSProfile:
    """``sensor`` (best effort, newest only) or ``reliable`` (every image, newest kept)."""
    if kind == "sensor":
        return LATEST_IMAGE_QOS
    if kind == "reliable":
        return RELIABLE_IMAGE_QOS
    raise ConfigError(f"--image-qos must be sensor or reliable, got {kind!r}")


# Fast DDS (rmw_fastrtps_cpp, ROS 2's default RMW): shared memory and UDP on 127.0.0.1 only.
# ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST limits discovery but still binds UDP sockets to
# 0.0.0.0 and the machine's address; with this profile every socket is on loopback, and nodes
# that use the LOCALHOST range still discover this one (they send to 127.0.0.1).
# The shared-memory segment is 16 MiB, not the default 512 kB: a 640x480 RGB image (900 kB)
# or depth image (1.2 MB) does not fit in 512 kB, so Fast DDS sent every image over UDP in
# 64 kB fragments, and a best-effort subscriber lost 60 % of them at 30 Hz (bench_ros). A
# segment is sparse in /dev/shm: only what a publisher writes takes memory. Format: Fast DDS's
# XML profiles (https://fast-dds.docs.eprosima.com, "XML profiles", "Shared memory").
LOOPBACK_PROFILE = """<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns="http://www.eprosima.com">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>shm</transport_id><type>SHM</type>
        <segment_size>16777216</segment_size>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>loopback</transport_id><type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="loopback" is_default_profile="true">
      <rtps>
        <userTransports><transport_id>shm</transport_id><transport_id>loopback</transport_id></userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
"""
FAST_DDS_RMWS = ("", "rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")


def localhost_by_default(environ: MutableMapping[str, str] | None = None) -> str:
    """Keep this process on loopback unless a discovery variable says otherwise; return what
    applies (for the log).

    With Fast DDS: ``profiles_variable()`` pointing at ``LOOPBACK_PROFILE`` (written
    once into the user's cache folder); with another RMW:
    ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``.
    """
    environ = os.environ if environ is None else environ
    given = {name: environ[name] for name in DISCOVERY_VARIABLES if environ.get(name)}
    if given:
        return ", ".join(f"{name}={value}" for name, value in given.items())
    if environ.get("RMW_IMPLEMENTATION", "") in FAST_DDS_RMWS:
        try:
            environ[profiles_variable()] = str(loopback_profile())
            return "Fast DDS on loopback only (cloudvslam's default profile)"
        except (OSError, RuntimeError) as error:  # RuntimeError: no home folder
            logger.warning(
                "cannot write the loopback Fast DDS profile (%s); discovery is "
                "limited to this machine, but sockets bind to every interface",
                error,
            )
    environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (cloudvslam's default)"


def profiles_variable() -> str:
    """The variable Fast DDS reads its XML profiles file from: ``FASTDDS_DEFAULT_PROFILES_FILE``
    since Fast DDS 3 (Kilted's wheels), which warns that the other is deprecated;
    ``FASTRTPS_DEFAULT_PROFILES_FILE`` for Fast DDS 2 (Jazzy's wheels, ``ros-fastrtps``), which
    reads no other."""
    try:
        importlib.metadata.version("ros-fastrtps")
    except importlib.metadata.PackageNotFoundError:
        return "FASTDDS_DEFAULT_PROFILES_FILE"
    return "FASTRTPS_DEFAULT_PROFILES_FILE"


def loopback_profile() -> Path:
    """The loopback profile's file in this user's cache folder (not a shared temporary
    folder, where another user could put a file of that name), written atomically if missing
    or different."""
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "cloudvslam"
    cache.mkdir(parents=True, exist_ok=True)
    path = cache / "fastdds-loopback.xml"
    with contextlib.suppress(OSError):
        if path.read_text() == LOOPBACK_PROFILE:
            return path
    partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
    partial.write_text(LOOPBACK_PROFILE)
    os.replace(partial, path)
    return path


EXECUTOR_VARIABLE = "CLOUDVSLAM_ROS2_EXECUTOR"
EXECUTORS = ("auto", "events", "multithreaded")


def executor_kind(environ: MutableMapping[str, str] | None = None) -> str:
    """The executor ``CLOUDVSLAM_ROS2_EXECUTOR`` asks for: ``events`` or ``multithreaded``
    (auto, the default: events where rclpy has it).

    Raises:
        ConfigError: For another value, or ``events`` where rclpy has no events executor.
    """
    environ = os.environ if environ is None else environ
    choice = environ.get(EXECUTOR_VARIABLE, "") or "auto"
    if choice not in EXECUTORS:
        raise ConfigError(f"{EXECUTOR_VARIABLE}={choice!r}: must be one of {', '.join(EXECUTORS)}")
    if choice == "events" and EventsExecutor is None:
        raise ConfigError(f"{EXECUTOR_VARIABLE}=events: this rclpy has no events executor")
    if choice == "auto":
        return "multithreaded" if EventsExecutor is None else "events"
    return choice


def ros_time(timestamp_ns: int) -> Time:
    timestamp_ns = max(0, int(timestamp_ns))
    return Time(sec=timestamp_ns // 1_000_000_000, nanosec=timestamp_ns % 1_000_000_000)


def nanoseconds(stamp: Time) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Runtime:
    """This process's rclpy: initialised once, nodes spun by one executor thread."""

    def __init__(self, arguments: list[str]) -> None:
        self.discovery = localhost_by_default()
        self.executor_kind = executor_kind()
        try:
            rclpy.init(
                args=["cloudvslam", *arguments],
                signal_handler_options=rclpy.signals.SignalHandlerOptions.NO,
            )
        except Exception as error:  # rclpy's RCLError for malformed --ros-args
            raise ConfigError(f"ROS 2 arguments {' '.join(arguments)!r}: {error}") from None
        self.executor = (
            EventsExecutor()
            if self.executor_kind == "events" and EventsExecutor is not None
            else MultiThreadedExecutor(4)
        )
        self._stopped = threading.Event()
        # Started with the first node: before it there is nothing to spin.
        self._thread = threading.Thread(target=self._spin, name="cloudvslam-rclpy", daemon=True)
        logger.info(
            "rclpy on ROS_DOMAIN_ID=%s, %s, %s executor",
            os.environ.get("ROS_DOMAIN_ID", "0"),
            self.discovery,
            self.executor_kind,
        )

    def _spin(self) -> None:
        try:
            while rclpy.ok() and not self._stopped.is_set():
                self.executor.spin_once(timeout_sec=0.1)
        except Exception as error:  # the context shut down under the executor
            if not self._stopped.is_set():
                logger.warning("the ROS 2 executor stopped: %s", error)

    def node(self, name: str, main: bool = False, lifecycle: bool = False) -> Node:
        """A node spun by the executor. The ``main`` node takes the command line's remappings
        and parameters (``--ros-args``); others (the search master) only their own name. A
        ``lifecycle`` node is a managed one (``rclpy.lifecycle``: its state services)."""
        kind: type[Node] = LifecycleNode if lifecycle else Node
        created = kind(
            name,
            use_global_arguments=main,
            automatically_declare_parameters_from_overrides=main,
        )
        self.executor.add_node(created)
        if not self._thread.is_alive() and not self._stopped.is_set():
            self._thread.start()
        return created

    def running(self) -> bool:
        return rclpy.ok() and not self._stopped.is_set()

    def shutdown(self, reason: str = "") -> None:
        if self._stopped.is_set():
            return
        logger.info("ROS 2 shutdown: %s", reason)
        self._stopped.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        for node in list(self.executor.get_nodes()):
            self.executor.remove_node(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


_runtime: Runtime | None = None


def runtime(arguments: list[str] | None = None) -> Runtime:
    """This process's runtime (started with ``arguments`` the first time)."""
    global _runtime
    if _runtime is None:
        _runtime = Runtime(arguments or [])
    return _runtime


def shutdown_runtime(reason: str) -> None:
    """Stop this process's rclpy, if it was started."""
    if _runtime is not None:
        _runtime.shutdown(reason)


def ros_arguments(arguments: list[str]) -> list[str]:
    """The ROS 2 arguments among extra command-line arguments: ``--ros-args`` and what
    follows it.

    Raises:
        ConfigError: For any other extra argument.
    """
    if not arguments:
        return []
    if arguments[0] != "--ros-args":
        raise ConfigError(
            f"unexpected arguments: {' '.join(arguments)} (ROS 2 arguments go after --ros-args)"
        )
    return list(arguments)


class NodeParameters:
    """The node's ROS 2 parameters (from ``--ros-args -p name:=value`` or ``--params-file``)."""

    label = PARAMETER_SOURCE

    def __init__(self, node: Node) -> None:
        self.node = node

    def lookup(self, name: str) -> tuple[bool, Any]:
        if self.node.has_parameter(name):
            return True, self.node.get_parameter(name).value
        return False, None

    def where(self, name: str) -> str:
        return f"{self.node.get_fully_qualified_name()}:{name}"

    def names(self) -> list[str]:
        # The parameters every rclpy node declares are not ours.
        listed = self.node.list_parameters([], 0).names
        return [name for name in listed if name not in ROS2_NODE_PARAMETERS]

    def declare(self, name: str, value: Any, description: str) -> None:
        """Declare the setting read-only with its effective value, type and description
        (``ros2 param describe``); a parameter the command line gave (declared from the
        overrides) is declared again, with its descriptor. The node reads its settings once, at
        start: ``ros2 param set`` is refused rather than silently ignored."""
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.parameter import Parameter

        value = declared_value(value)
        descriptor = ParameterDescriptor(
            description=description,
            type=int(Parameter.Type.from_parameter_value(value).value) if value is not None else 0,
            read_only=True,
            dynamic_typing=value is None,
        )
        if self.node.has_parameter(name):
            self.node.undeclare_parameter(name)
        self.node.declare_parameter(name, value, descriptor)


def declared_value(value: Any) -> Any:
    """A setting's value as a ROS 2 parameter takes it: enums, paths and the like as strings."""
    if isinstance(value, Enum):
        return str(value.value)
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)
