"""ROS 1 front-end: dataset playback, the localizer node, the paper's master/worker search, a
monitor; and, in ``common``, what it shares with the ROS 2 front-end (``cloudvslam.ros2``).

Importing this package does not import rospy: ``wire`` and ``common`` are ROS-version free
(the ROS 2 nodes import them too); ``ros1`` imports rospy and the ROS 1 message packages from
Debian's folder, and the node modules (``node``, ``player``, ``localizer_node``, ``worker``,
``backend``, ``monitor``, ``messages``) import them from there. ``cli`` is the ``cloudvslam
ros`` command group (``play``, ``localize``, ``worker``, ``monitor``).
"""

# Topic names of the TUM RGB-D bags (https://cvg.cit.tum.de/data/datasets/rgbd-dataset), as
# the bag reader has them.
from cloudvslam.datasets.bag import (
    CAMERA_INFO_TOPIC,
    COLOR_TOPIC,
    DEPTH_CAMERA_INFO_TOPIC,
    DEPTH_TOPIC,
)
from cloudvslam.datasets.bag import POSE_TOPIC as GROUND_TRUTH_TOPIC

__all__ = [
    "CAMERA_INFO_TOPIC",
    "COLOR_TOPIC",
    "DEPTH_CAMERA_INFO_TOPIC",
    "DEPTH_TOPIC",
    "GROUND_TRUTH_TOPIC",
    "SEARCH_NAMESPACE",
]

# Where the master and workers of ``--backend ros`` meet: features, assignments, results,
# workers (heartbeats) and settings below it.
SEARCH_NAMESPACE = "/cloudvslam/search"
