"""ROS 2 front-end (Kilted, from PyPI wheels): the same nodes as ``cloudvslam.ros`` over rclpy.

Only the node layer is here: every role's logic (localizer, search master and worker, player,
monitor), the wire encoding and the image conversion are shared with ROS 1
(``cloudvslam.ros.common``, ``cloudvslam.ros.wire``, ``cloudvslam.images``). Importing this
package does not import rclpy; ``rclpy_imports`` does, and only the node modules import it.
``cli`` is the ``cloudvslam ros2`` command group (``play``, ``localize``, ``worker``,
``monitor``).
"""

# The environment variables that choose where DDS discovers and listens; a process given none
# of them keeps to loopback (``node.localhost_by_default``).
DISCOVERY_VARIABLES = (
    "ROS_AUTOMATIC_DISCOVERY_RANGE",
    "ROS_LOCALHOST_ONLY",
    "ROS_STATIC_PEERS",
    "FASTDDS_DEFAULT_PROFILES_FILE",
    "FASTRTPS_DEFAULT_PROFILES_FILE",
)
