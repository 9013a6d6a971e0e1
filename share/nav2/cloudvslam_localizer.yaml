# cloudvslam's localizer in place of AMCL, beside Nav2 (docs/ros2.md, "Nav2"):
#   cloudvslam ros2 localize --lifecycle --db MAP.db --ros-args --params-file THIS_FILE
# or share/launch/cloudvslam_localization.launch.py. Topics as a RealSense camera driver
# names them; every parameter is an option of `cloudvslam ros2 localize --help`.
cloudvslam_localizer:
  ros__parameters:
    image_topic: /camera/camera/color/image_raw
    camera_info_topic: /camera/camera/color/camera_info
    depth_topic: /camera/camera/aligned_depth_to_color/image_raw
    image_qos: sensor
    # REP 105: map -> odom from the robot's odometry (odom -> base_link) and the camera's
    # mounting (base_link -> the image header's frame) on TF.
    tf: odom
    map_frame: map
    odom_frame: odom
    base_frame: base_link
    transform_tolerance: 1.0
    backend: inline
    stats_period: 10.0
