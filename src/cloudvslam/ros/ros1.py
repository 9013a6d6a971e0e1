"""rospy and the ROS 1 message packages, imported from Debian's packages explicitly.

The only module of cloudvslam that imports rospy or a ROS 1 message package; the ROS 1 nodes
import them from here. ROS 1 (Debian's ``ros-core``, ``python3-sensor-msgs``...) lives in
``/usr/lib/python3/dist-packages``, which ``scripts/setup_ros.sh`` appends to the venv's
``sys.path``, behind the venv's own packages so that the venv's numpy and OpenCV win. The
ROS 2 wheels (``scripts/setup_ros2.sh``) install Python packages of the same names into the
venv (``std_msgs``, ``sensor_msgs``, ``geometry_msgs``, ``nav_msgs``, ``rosgraph_msgs``), which
would shadow Debian's and break rospy. So before importing rospy this module installs an
import hook that loads every ROS 1 message package (a top-level package of Debian's folder
with a ``msg`` or ``srv`` sub-package) from Debian's folder, whatever comes first on
``sys.path``. Everything else (numpy, OpenCV) still comes from the venv.

A process is a ROS 1 process or a ROS 2 process, never both: importing this module after
rclpy (or ROS 2 messages) raises ``ConfigError``.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import os
import sys
from pathlib import Path

from cloudvslam.errors import ConfigError

DEBIAN_SITE = Path(os.environ.get("CLOUDVSLAM_ROS1_SITE", "/usr/lib/python3/dist-packages"))


def is_ros1_message_package(name: str, site: Path = DEBIAN_SITE) -> bool:
    """Whether ``name`` is a ROS 1 message (or service) package in Debian's folder."""
    folder = site / name
    return (folder / "msg" / "__init__.py").is_file() or (folder / "srv" / "__init__.py").is_file()


class DebianRosFinder(importlib.abc.MetaPathFinder):
    """Finds ROS 1 message packages in Debian's folder before anything else on ``sys.path``."""

    def __init__(self, site: Path = DEBIAN_SITE) -> None:
        self.site = site

    def find_spec(self, fullname, path, target=None):
        if path is not None or "." in fullname or not is_ros1_message_package(fullname, self.site):
            return None
        return importlib.machinery.PathFinder.find_spec(fullname, [str(self.site)])


def _use_debian_ros1() -> None:
    if any(isinstance(finder, DebianRosFinder) for finder in sys.meta_path):
        return
    if "rclpy" in sys.modules:
        raise ConfigError(
            "ROS 1 and ROS 2 cannot run in one process: rclpy is imported already; run the "
            "`cloudvslam ros` and `cloudvslam ros2` commands in separate processes"
        )
    # A ROS 2 message package imported before (by name only, e.g. a test helper) is dropped,
    # so that the ROS 1 one is imported in its place.
    for name in [name for name in sys.modules if is_ros1_message_package(name.split(".")[0])]:
        module = sys.modules[name]
        origin = getattr(module, "__file__", None) or ""
        if origin and not origin.startswith(str(DEBIAN_SITE)):
            del sys.modules[name]
    sys.meta_path.insert(0, DebianRosFinder())
    if str(DEBIAN_SITE) not in sys.path:
        sys.path.append(str(DEBIAN_SITE))


_use_debian_ros1()

try:
    import genpy
    import rosgraph.masterapi
    import rosgraph.network
    import rospy
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Path as PathMessage
    from sensor_msgs.msg import CameraInfo, CompressedImage, Image
    from std_msgs.msg import String, UInt8MultiArray
    from tf2_msgs.msg import TFMessage
except ImportError as error:
    raise ConfigError(
        f"ROS 1 is not importable ({error}); run scripts/setup_ros.sh (see docs/ros.md)"
    ) from None

__all__ = [
    "CameraInfo",
    "CompressedImage",
    "Image",
    "PathMessage",
    "PoseStamped",
    "PoseWithCovarianceStamped",
    "String",
    "TFMessage",
    "TransformStamped",
    "UInt8MultiArray",
    "genpy",
    "rosgraph",
    "rospy",
]
