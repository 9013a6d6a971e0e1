"""rclpy and the ROS 2 message packages (the wheels ``scripts/setup_ros2.sh`` installs).

The only module of cloudvslam that imports rclpy or a ROS 2 message package; the ROS 2 nodes
import them from here. ROS 1's Debian folder (appended to ``sys.path`` by
``scripts/setup_ros.sh``) holds packages of the same names; a ROS 2 process never loads
anything from it, so it is taken off ``sys.path`` first. ``tf2_msgs`` has no wheel: ``TFMessage``
is None unless a ROS 2 ``tf2_msgs`` is importable (docs/ros2.md says how to get one).

A process is a ROS 1 process or a ROS 2 process, never both: importing this module after
rospy raises ``ConfigError``.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

from cloudvslam.errors import ConfigError

ROS1_SITE = os.environ.get("CLOUDVSLAM_ROS1_SITE", "/usr/lib/python3/dist-packages")


def _leave_ros1_out() -> None:
    if "rospy" in sys.modules:
        raise ConfigError(
            "ROS 1 and ROS 2 cannot run in one process: rospy is imported already; run the "
            "`cloudvslam ros` and `cloudvslam ros2` commands in separate processes"
        )
    sys.path[:] = [entry for entry in sys.path if entry.rstrip("/") != ROS1_SITE.rstrip("/")]


_leave_ros1_out()

try:
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Path as PathMessage
    from rclpy.executors import Executor, MultiThreadedExecutor
    from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
    from rclpy.lifecycle.managed_entity import ManagedEntity
    from rclpy.node import Node
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
        qos_profile_sensor_data,
    )
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_msgs.msg import String, UInt8MultiArray
except ImportError as error:
    raise ConfigError(
        f"ROS 2 (rclpy) is not importable ({error}); run scripts/setup_ros2.sh (see docs/ros2.md)"
    ) from None

try:
    from tf2_msgs.msg import TFMessage

    if not hasattr(type(TFMessage), "__import_type_support__"):
        TFMessage = None  # a ROS 1 (genpy) tf2_msgs, not usable with rclpy
except ImportError:
    TFMessage = None

try:  # std_srvs (a wheel, in the ros2 extra): the localizer's ~/relocalize service
    from std_srvs.srv import Trigger
except ImportError:
    Trigger = None

try:  # diagnostic_msgs (a wheel, in the ros2 extra): the localizer's /diagnostics
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
except ImportError:
    DiagnosticArray = DiagnosticStatus = KeyValue = None

EventsExecutor: Callable[[], Executor] | None
try:  # rclpy's C++ events executor (Kilted); Jazzy's rclpy has none
    from rclpy.experimental import EventsExecutor
except ImportError:
    EventsExecutor = None

__all__ = [
    "CameraInfo",
    "CompressedImage",
    "DiagnosticArray",
    "DiagnosticStatus",
    "DurabilityPolicy",
    "EventsExecutor",
    "HistoryPolicy",
    "Image",
    "KeyValue",
    "LifecycleNode",
    "LifecycleState",
    "ManagedEntity",
    "MultiThreadedExecutor",
    "Node",
    "PathMessage",
    "PoseStamped",
    "PoseWithCovarianceStamped",
    "QoSProfile",
    "ReliabilityPolicy",
    "String",
    "TFMessage",
    "Time",
    "TransformStamped",
    "TransitionCallbackReturn",
    "Trigger",
    "UInt8MultiArray",
    "qos_profile_sensor_data",
    "rclpy",
]
