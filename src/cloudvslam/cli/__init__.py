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
from typing import Annotated, Any, NoReturn

import typer
from rich.text import Text

from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.ray.cli import app as cluster_app
from cloudvslam.backends.registry import register_backend
from cloudvslam.cli import cloud, data, doctor, run, view
from cloudvslam.cli.apps import app, db_app
from cloudvslam.cli.common import error_console, say
from cloudvslam.database.interrupts import Interrupted, Terminated, is_termination
from cloudvslam.errors import CloudVslamError
from cloudvslam.ros.cli import app as ros_app
from cloudvslam.ros2.cli import app as ros2_app

# Plain click help, not rich's option table: the table cuts long option names
# ("--depth-camera-info...") to fit a narrow terminal; click wraps the help text and never
# shortens a name. The app's mode applies to every subcommand and group.
app.rich_markup_mode = None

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
app.command()(view.view)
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


def _interrupt(signum: int, _frame: object) -> None:
    """Ctrl-C and SIGTERM raise where the command is; which one came is remembered (its exit
    code), also when what it interrupted turns it into another error (an import)."""
    _received.append(signum)
    raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt


_received: list[int] = []


def main() -> None:
    """Console entry point: errors as one line and exit code 1; Ctrl-C 130, SIGTERM 143, with
    one line that says what was kept (``Interrupted``) or that nothing was."""
    _received.clear()
    signal.signal(signal.SIGTERM, _interrupt)
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _interrupt)
    try:
        app()
    except CloudVslamError as error:
        if _interrupt_behind(error) is not None:  # an import cut short, reported as missing
            _stop(_interrupt_behind(error))
        _fail(str(error))
    except OSError as error:  # a full disk, a permission: whatever the library did not name
        where = f"{error.filename}: " if error.filename else ""
        _fail(f"{where}{error.strerror or error}")
    except SystemExit as exit_:  # typer turns Ctrl-C into exit code 130 without a word
        interrupt = _interrupt_behind(exit_)
        if exit_.code != 130 or (interrupt is None and not _received):
            raise
        _stop(interrupt)
    except BaseException as error:
        if not _received and _interrupt_behind(error) is None:
            raise
        _stop(_interrupt_behind(error))


def _fail(text: str) -> NoReturn:
    say(error_console, "error:", "bold red", text)
    sys.exit(1)


def _interrupt_behind(error: BaseException | None) -> KeyboardInterrupt | None:
    """The interrupt ``error`` is, or was raised while handling (or from)."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return error
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


def _stop(interrupt: KeyboardInterrupt | None) -> NoReturn:
    """One line, then 130 (Ctrl-C) or 143 (SIGTERM)."""
    terminated = (
        is_termination(interrupt)
        if interrupt is not None
        else bool(_received) and _received[-1] == signal.SIGTERM
    )
    if isinstance(interrupt, Interrupted):
        error_console.print(Text(str(interrupt), style="yellow"))
    else:
        say(error_console, "terminated" if terminated else "interrupted", "yellow", "")
    sys.exit(143 if terminated else 130)
