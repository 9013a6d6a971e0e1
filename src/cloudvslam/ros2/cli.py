"""``cloudvslam ros2``: the ROS 2 playback node, localizer node, search worker node and
monitor, with the same options as ``cloudvslam ros`` (``cloudvslam.ros.common.commands``);
this module gives them rclpy nodes.

Every option can also come from the node's ROS 2 parameter of the same name with underscores
(``--deadline-ms`` is ``deadline_ms``): ``--ros-args -p deadline_ms:=200`` or a parameters
file, ``--ros-args --params-file params.yaml``; a flag wins, and the node logs where each
setting came from. Everything after ``--ros-args`` goes to rclpy (remapping ``-r from:=to``,
``-r __node:=name``). rclpy is imported inside the commands only
(``cloudvslam.ros2.rclpy_imports``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from cloudvslam.errors import CloudVslamError
from cloudvslam.ros.common.commands import (
    register_commands,
    ros_app,
    run_app,
    say,
    stop_on_sigterm,
)
from cloudvslam.ros2.record_command import register_record

if TYPE_CHECKING:
    from cloudvslam.ros2.rclpy_imports import Node

app = ros_app(
    "ros2",
    "ROS 2 nodes: dataset playback, the localizer, search workers (--backend ros2), monitor.",
)


class Ros2Front:
    """What the shared commands run on, for ROS 2 (``ros.common.run.FrontEnd``)."""

    name = "ros2"

    def __init__(self) -> None:
        self.node: Node | None = None
        self.started = False  # rclpy imported and started (shutdown has work)

    def start_settings(
        self, node_name: str, arguments: list[str], anonymous: bool = False, lifecycle: bool = False
    ):
        """This process's rclpy and its main node (a managed one with ``lifecycle``); the
        node's parameters, for the settings."""
        import os

        from cloudvslam.ros.common.settings import EffectiveSettings
        from cloudvslam.ros2.node import NodeParameters, ros_arguments, runtime

        if anonymous:
            node_name = f"{node_name}_{os.getpid()}"
        self.started = True
        started = runtime(ros_arguments(arguments))
        self.node = started.node(node_name, main=True, lifecycle=lifecycle)
        stop_on_sigterm(self)
        say(
            f"ROS 2 node {self.node.get_fully_qualified_name()}: ROS_DOMAIN_ID="
            f"{os.environ.get('ROS_DOMAIN_ID', '0')}, {started.discovery}"
        )
        return EffectiveSettings(NodeParameters(self.node))

    def start_player(self, dataset, options):
        from cloudvslam.ros2.player import start_player

        return start_player(self.node, dataset, options)

    def start_localizer(self, node_factory, options):
        from cloudvslam.ros2.localizer_node import Ros2LocalizerLinks

        links = Ros2LocalizerLinks(self.node, options)
        return node_factory(links), links

    def search_transport(self, task_settings, fingerprint, workers, namespace, heartbeat, startup):
        from cloudvslam.ros2.backend import Ros2Transport

        return Ros2Transport(task_settings, fingerprint, workers, namespace, heartbeat, startup)

    def start_worker(self, worker_id, landmark_map, namespace, heartbeat_period_s):
        from cloudvslam.ros2.worker import start_worker

        return start_worker(self.node, worker_id, landmark_map, namespace, heartbeat_period_s)

    def start_monitor(self, image_topic: str, status_topic: str):
        from cloudvslam.ros2.monitor import start_monitor

        if self.node is None:
            raise CloudVslamError("the ROS 2 monitor needs the node of start_settings")
        return start_monitor(self.node, image_topic, status_topic), lambda: None

    def manage(self, steps) -> None:
        """Drive ``steps`` (``ros.common.run.ManagedSteps``) by the lifecycle node's
        transitions."""
        from cloudvslam.ros2.lifecycle import manage

        if self.node is None:
            raise CloudVslamError("a managed localizer needs the lifecycle node of start_settings")
        manage(self.node, steps)  # refuses a node that is not a lifecycle one

    def published_topics(self, links) -> dict[str, str]:
        return links.topics

    def running(self) -> bool:
        from cloudvslam.ros2.node import runtime

        return runtime().running()

    def shutdown(self, reason: str) -> None:
        if not self.started:  # a command refused before its node (rclpy is not imported)
            return
        from cloudvslam.ros2.node import shutdown_runtime

        shutdown_runtime(reason)


_front = Ros2Front()
register_commands(app, _front)
register_record(app, _front)


def main() -> None:
    """Entry point of ``python -m cloudvslam.ros2.cli``."""
    run_app(app)


if __name__ == "__main__":
    main()
