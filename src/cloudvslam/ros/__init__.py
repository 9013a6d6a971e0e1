"""ROS 1 front-end: dataset playback, the localizer node, and the paper's master/worker search.

Importing this package does not import rospy: ``image`` and ``wire`` are pure numpy (the
rosbag dataset reader uses ``image`` without ROS installed); ``messages``, ``node``,
``player``, ``localizer_node``, ``worker`` and ``backend`` import rospy and the message
packages. ``cli`` is the ``cloudvslam ros`` command group (``play``, ``localize``, ``worker``).
"""

# Topic names of the TUM RGB-D bags (https://cvg.cit.tum.de/data/datasets/rgbd-dataset).
COLOR_TOPIC = "/camera/rgb/image_color"
DEPTH_TOPIC = "/camera/depth/image"
CAMERA_INFO_TOPIC = "/camera/rgb/camera_info"
GROUND_TRUTH_TOPIC = "/ground_truth/pose"
# Where the master and workers of ``--backend ros`` meet: features, assignments, results,
# workers (heartbeats) and settings below it.
SEARCH_NAMESPACE = "/cloudvslam/search"
