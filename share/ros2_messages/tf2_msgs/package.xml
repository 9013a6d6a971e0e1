<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tf2_msgs</name>
  <version>0.1.0</version>
  <description>
    The tf2_msgs/msg/TFMessage type of ROS 2, for cloudvslam's /tf publisher on installs made
    from PyPI wheels alone (no tf2_msgs wheel exists). Its type and type hash are those of a ROS
    installation's tf2_msgs/msg/TFMessage, so both interoperate; scripts/build_ros2_messages.sh
    builds it into the venv.
  </description>
  <maintainer email="cloudvslam@example.invalid">cloudvslam</maintainer>
  <license>BSD-3-Clause</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>geometry_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
