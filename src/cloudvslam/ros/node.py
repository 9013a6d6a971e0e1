"""Starting a rospy node from cloudvslam, on loopback unless told otherwise, and the node's
private ROS parameters that mirror command-line options.

ROS 1 has no authentication: anyone who reaches a node's ports can publish to it, and rospy
binds its servers to every interface unless ``ROS_IP`` or ``ROS_HOSTNAME`` names a loopback
address. So a node whose ROS master is on this machine (``localhost``/127.x in
``ROS_MASTER_URI``) and that is given neither variable binds to 127.0.0.1; a node whose master
is elsewhere needs ``ROS_IP``/``ROS_HOSTNAME`` (docs/ros.md, "Several machines") and gets a
loud warning without them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import MutableMapping
from typing import Any
from urllib.parse import urlparse

from cloudvslam.errors import ConfigError
from cloudvslam.ros.ros1 import rosgraph, rospy

logger = logging.getLogger(__name__)

PARAMETER_SOURCE = "parameter server"


def _is_loopback(host: str) -> bool:
    return host in ("localhost", "::1", "ip6-localhost") or host.startswith("127.")


def bind_to_loopback_by_default(environ: MutableMapping[str, str] | None = None) -> str:
    """Set ``ROS_IP=127.0.0.1`` when the master is local and neither ROS_IP nor ROS_HOSTNAME
    is set; return what this node will bind to (for the log)."""
    environ = os.environ if environ is None else environ
    chosen = environ.get("ROS_IP") or environ.get("ROS_HOSTNAME")
    if chosen:
        return chosen
    master_host = urlparse(environ.get("ROS_MASTER_URI", "")).hostname or ""
    if _is_loopback(master_host):
        environ["ROS_IP"] = "127.0.0.1"
        return "127.0.0.1"
    logger.warning(
        "ROS_MASTER_URI points at %s and neither ROS_IP nor ROS_HOSTNAME is set: this node "
        "listens on every network interface, and ROS 1 has no authentication. Set ROS_IP "
        "to this machine's address on the robots' network (docs/ros.md)",
        master_host or "?",
    )
    return "0.0.0.0"


def init_node(name: str, argv: list[str] | None = None, anonymous: bool = False) -> None:
    """Start this process's rospy node, unless one is running already.

    Args:
        name: Node name (``__name:=`` in ``argv`` overrides it, as roslaunch passes).
        argv: Remapping arguments (``from:=to``, ``__name:=``, ``__log:=``).
        anonymous: Append a random suffix (for nodes of which several may run).

    Raises:
        ConfigError: If ROS_MASTER_URI is not set or no ROS master answers there.
    """
    if rospy.core.is_initialized():
        return
    uri = os.environ.get("ROS_MASTER_URI")
    if not uri:
        raise ConfigError(
            "ROS_MASTER_URI is not set; start roscore and export ROS_MASTER_URI "
            "(and ROS_IP or ROS_HOSTNAME), see docs/ros.md"
        )
    if not rosgraph.masterapi.is_online(uri):
        raise ConfigError(f"no ROS master answers at ROS_MASTER_URI={uri}; is roscore running?")
    bound = bind_to_loopback_by_default()
    # rospy's logging setup replaces the root logger's handlers and level (its log file):
    # put back what the CLI configured, so that warnings still reach the terminal.
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    # disable_signals: the CLI handles Ctrl-C; rospy.is_shutdown() still stops the loops.
    rospy.init_node(
        name, argv=["cloudvslam", *(argv or [])], anonymous=anonymous, disable_signals=True
    )
    for handler in handlers:
        if handler not in root.handlers:
            root.addHandler(handler)
    root.setLevel(level)
    logger.info("ROS node %s on %s, bound to %s", rospy.get_name(), uri, bound)


def remapping_arguments(arguments: list[str]) -> list[str]:
    """The ``name:=value`` arguments among extra command-line arguments (roslaunch adds some).

    Raises:
        ConfigError: For any other extra argument.
    """
    unknown = [argument for argument in arguments if ":=" not in argument]
    if unknown:
        raise ConfigError(f"unexpected arguments: {' '.join(unknown)}")
    return list(arguments)


class NodeParameters:
    """The node's private parameters (``~name``) on the parameter server."""

    label = PARAMETER_SOURCE

    def lookup(self, name: str) -> tuple[bool, Any]:
        key = f"~{name}"
        if rospy.has_param(key):
            return True, rospy.get_param(key)
        return False, None

    def where(self, name: str) -> str:
        return rospy.resolve_name(f"~{name}")

    def names(self) -> list[str]:
        prefix = rospy.resolve_name("~").rstrip("/") + "/"
        return [
            name[len(prefix) :]
            for name in rospy.get_param_names()
            if name.startswith(prefix) and "/" not in name[len(prefix) :]
        ]

    def declare(self, name: str, value: Any, description: str) -> None:
        """ROS 1 parameters are not declared."""


def shutdown(reason: str) -> None:
    rospy.signal_shutdown(reason)


def running() -> bool:
    return not rospy.is_shutdown()
