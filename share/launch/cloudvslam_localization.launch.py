"""cloudvslam's localizer in place of AMCL, under Nav2's lifecycle manager (docs/ros2.md, "Nav2").

For a machine with ROS 2's launch and Nav2 installed (neither is a wheel); the localizer itself
runs from cloudvslam's venv (``CLOUDVSLAM``: its ``cloudvslam`` executable, default the one on
``PATH``), as a managed node (``--lifecycle``) that the lifecycle manager configures and
activates:

    ros2 launch share/launch/cloudvslam_localization.launch.py map_db:=/srv/maps/building.db

Arguments: ``map_db`` (the landmark database), ``params`` (the localizer's parameters file,
default ``share/nav2/cloudvslam_localizer.yaml``), ``occupancy_map`` (a Nav2 map_server YAML for
the costmaps' static layer, in the same map frame as the landmark database; empty: no
map_server). Run it without Nav2's own localization launch (no AMCL: one node publishes
map -> odom).
"""

import os
from pathlib import Path

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

SHARE = Path(__file__).resolve().parents[1]
LOCALIZER = "cloudvslam_localizer"


def localizer_command(map_db: str, params: str) -> list[str]:
    """The localizer's command line: a managed node with the parameters file."""
    cloudvslam = os.environ.get("CLOUDVSLAM", "cloudvslam")
    return [
        *(cloudvslam, "ros2", "localize", "--lifecycle", "--db", map_db),
        *("--ros-args", "--params-file", params, "-r", f"__node:={LOCALIZER}"),
    ]


def nodes(context):
    map_db = LaunchConfiguration("map_db").perform(context)
    params = LaunchConfiguration("params").perform(context)
    occupancy_map = LaunchConfiguration("occupancy_map").perform(context)
    managed = [LOCALIZER]
    actions = [
        ExecuteProcess(cmd=localizer_command(map_db, params), name=LOCALIZER, output="screen")
    ]
    if occupancy_map:
        managed.insert(0, "map_server")
        actions.append(
            Node(
                package="nav2_map_server",
                executable="map_server",
                name="map_server",
                output="screen",
                parameters=[{"yaml_filename": occupancy_map}],
            )
        )
    actions.append(
        Node(
            package="nav2_lifecycle_manager",
            executable="lifecycle_manager",
            name="lifecycle_manager_localization",
            output="screen",
            # cloudvslam's node keeps no bond (bondcpp is not a wheel): 0 turns the bond off.
            parameters=[{"autostart": True, "node_names": managed, "bond_timeout": 0.0}],
        )
    )
    return actions


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription(
        [
            DeclareLaunchArgument("map_db", description="the landmark database (build-db)"),
            DeclareLaunchArgument(
                "params",
                default_value=str(SHARE / "nav2" / "cloudvslam_localizer.yaml"),
                description="the localizer's parameters file",
            ),
            DeclareLaunchArgument(
                "occupancy_map",
                default_value="",
                description="a map_server YAML for the costmaps (empty: no map_server)",
            ),
            OpaqueFunction(function=nodes),
        ]
    )
