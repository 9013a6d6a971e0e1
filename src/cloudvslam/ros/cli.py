"""``cloudvslam ros``: the ROS 1 playback node, localizer node, search worker node and
monitor. The commands are ``cloudvslam.ros.common.commands`` (shared with ``ros2``); this
module gives them rospy nodes.

Every option can also come from the node's private ROS parameter of the same name with
underscores (``--deadline-ms`` is ``~deadline_ms``), as a launch file sets them; an option
given on the command line wins, and the node logs where each setting came from. Remapping
arguments (``from:=to``, roslaunch's ``__name:=``) pass through to rospy. rospy is imported
inside the commands only (``cloudvslam.ros.ros1``).
"""

from __future__ import annotations

from typing import Annotated

import typer

from cloudvslam.errors import ConfigError
from cloudvslam.ros.common.commands import (
    register_commands,
    ros_app,
    run_app,
    say,
    stop_on_sigterm,
)
from cloudvslam.ros.core import DEFAULT_HOST, DEFAULT_PORT, run_master

app = ros_app(
    "ros",
    "ROS 1 nodes: dataset playback, the localizer, search workers (--backend ros), monitor.",
)


class Ros1Front:
    """What the shared commands run on, for ROS 1 (``ros.common.run.FrontEnd``)."""

    name = "ros"

    def __init__(self) -> None:
        self.started = False  # rospy imported and the node initialized (shutdown has work)

    def start_settings(
        self, node_name: str, arguments: list[str], anonymous: bool = False, lifecycle: bool = False
    ):
        """This process's rospy node; its parameters, for the settings."""
        if lifecycle:
            raise ConfigError(
                "--lifecycle is for `cloudvslam ros2 localize`: ROS 1 has no managed nodes"
            )
        from cloudvslam.ros.common.settings import EffectiveSettings
        from cloudvslam.ros.node import NodeParameters, init_node, remapping_arguments

        self.started = True
        init_node(node_name, remapping_arguments(arguments), anonymous=anonymous)
        stop_on_sigterm(self)
        return EffectiveSettings(NodeParameters())

    def start_player(self, dataset, options):
        from cloudvslam.ros.player import start_player

        return start_player(dataset, options)

    def start_localizer(self, node_factory, options):
        from cloudvslam.ros.localizer_node import Ros1LocalizerLinks

        links = Ros1LocalizerLinks(options)
        return node_factory(links), links

    def search_transport(self, task_settings, fingerprint, workers, namespace, heartbeat, startup):
        from cloudvslam.ros.backend import RosTransport

        return RosTransport(task_settings, fingerprint, workers, namespace, heartbeat, startup)

    def start_worker(self, worker_id, landmark_map, namespace, heartbeat_period_s):
        from cloudvslam.ros.worker import start_worker

        return start_worker(worker_id, landmark_map, namespace, heartbeat_period_s)

    def start_monitor(self, image_topic: str, status_topic: str):
        from cloudvslam.ros.monitor import start_monitor

        monitor, subscribers = start_monitor(image_topic, status_topic)

        def stop() -> None:
            for subscriber in subscribers:
                subscriber.unregister()

        return monitor, stop

    def published_topics(self, links) -> dict[str, str]:
        return links.topics

    def running(self) -> bool:
        from cloudvslam.ros.node import running

        return running()

    def shutdown(self, reason: str) -> None:
        if not self.started:  # a command refused before its node (rospy is not imported)
            return
        from cloudvslam.ros.node import shutdown

        shutdown(reason)


register_commands(app, Ros1Front())


@app.command()
def core(
    port: Annotated[int, typer.Option("--port", "-p", help="The master's port.")] = DEFAULT_PORT,
    host: Annotated[
        str,
        typer.Option(
            help="Address the master listens on: 127.0.0.1 keeps a single-machine run on "
            "loopback; this machine's address on the robots' network for several machines."
        ),
    ] = DEFAULT_HOST,
) -> None:
    """A ROS master alone (rosmaster --core, no rosout), on loopback unless --host says."""
    raise typer.Exit(run_master(host, port, say))


def main() -> None:
    """Entry point of ``python -m cloudvslam.ros.cli`` (the sub-app is also ``cloudvslam ros``)."""
    run_app(app)


if __name__ == "__main__":
    main()
