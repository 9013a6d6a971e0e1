"""The ``cloudvslam`` command line: one typer app; heavy imports happen inside the commands.

Library code raises ``CloudVslamError`` subclasses; ``main`` turns them into one red line and
exit code 1 (evo's ``launch()`` pattern). The commands live in ``data`` (scenes, databases),
``run`` (localize, evaluate, demo, fleet) and ``cloud`` (serve, camera); ``ros``, ``ros2``
and ``cluster`` are the ROS 1, ROS 2 and Ray groups of their own packages.
"""

from __future__ import annotations

import logging
import signal
import sys
from typing import Annotated, Any

import typer

from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.ray.cli import app as cluster_app
from cloudvslam.backends.registry import register_backend
from cloudvslam.cli import cloud, data, doctor, run
from cloudvslam.cli.apps import app, db_app
from cloudvslam.cli.common import error_console, say
from cloudvslam.errors import CloudVslamError
from cloudvslam.ros.cli import app as ros_app
from cloudvslam.ros2.cli import app as ros2_app

# The commands, in the order of the data flow: data and maps, localization, the cloud side.
app.command()(data.synth)
app.command("build-db")(data.build_db)
db_app.command("add")(data.db_add)
db_app.command("index")(data.db_index)
db_app.command("info")(data.db_info)
db_app.command("export-poses")(data.db_export_poses)
app.command()(run.localize)
app.command()(run.evaluate)
app.command()(run.demo)
app.command()(run.fleet)
app.command()(cloud.serve)
app.command()(cloud.camera)
app.command()(doctor.doctor)
# Front-ends in their own modules; importing them imports neither rospy nor ray.
app.add_typer(ros_app, name="ros")
app.add_typer(ros2_app, name="ros2")
app.add_typer(cluster_app, name="cluster")


def _ros_backend(*arguments: Any) -> SearchBackend:
    from cloudvslam.ros.backend import search_backend

    return search_backend(*arguments)


def _ros2_backend(*arguments: Any) -> SearchBackend:
    from cloudvslam.ros2.backend import search_backend

    return search_backend(*arguments)


# --backend ros / ros2 for every command (the transports live in the front-end packages,
# which import backends: the registry learns of them here, above both).
register_backend("ros", _ros_backend)
register_backend("ros2", _ros2_backend)


@app.callback()
def _configure(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log progress details.")] = False,
) -> None:
    from rich.logging import RichHandler

    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=error_console, show_path=False)],
    )


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that every command cleans up the same way."""


def _terminate(*_: object) -> None:
    raise _Terminated


def main() -> None:
    """Console entry point: errors as one line and exit code 1; Ctrl-C 130, SIGTERM 143."""
    signal.signal(signal.SIGTERM, _terminate)
    try:
        app()
    except CloudVslamError as error:
        say(error_console, "error:", "bold red", str(error))
        sys.exit(1)
    except _Terminated:
        say(error_console, "terminated", "yellow", "")
        sys.exit(143)
    except KeyboardInterrupt:
        say(error_console, "interrupted", "yellow", "")
        sys.exit(130)
