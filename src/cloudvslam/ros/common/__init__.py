"""What the ROS 1 and ROS 2 front-ends share: everything except the thin node layer.

No module here imports rospy or rclpy. Each role's logic (the localizer node, the search
master and worker, the player, the monitor) takes a small *links* object from the node layer
(``cloudvslam.ros`` for ROS 1, ``cloudvslam.ros2`` for ROS 2) that publishes what it is given
and reports connections; the node layer subscribes and hands every message's fields to the
logic's ``on_*`` methods. The wire encoding is ``cloudvslam.ros.wire``, the image conversion
``cloudvslam.images``.
"""
