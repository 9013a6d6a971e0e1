"""Starting a rospy node from cloudvslam, and ROS parameters that mirror command-line options."""

from __future__ import annotations

import logging
import os
from typing import Any

import rospy

from cloudvslam.errors import ConfigError

logger = logging.getLogger(__name__)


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
    import rosgraph.masterapi

    if not rosgraph.masterapi.is_online(uri):
        raise ConfigError(f"no ROS master answers at ROS_MASTER_URI={uri}; is roscore running?")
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
    logger.info("ROS node %s on %s", rospy.get_name(), uri)


def remapping_arguments(arguments: list[str]) -> list[str]:
    """The ``name:=value`` arguments among extra command-line arguments (roslaunch adds some).

    Raises:
        ConfigError: For any other extra argument.
    """
    unknown = [argument for argument in arguments if ":=" not in argument]
    if unknown:
        raise ConfigError(f"unexpected arguments: {' '.join(unknown)}")
    return list(arguments)


def parameter(name: str, cli_value: Any, default: Any) -> Any:
    """A node setting: the command-line value if given, else the private ROS parameter
    ``~name`` (set by a launch file), else ``default``."""
    if cli_value is not None:
        return cli_value
    return rospy.get_param(f"~{name}", default)
