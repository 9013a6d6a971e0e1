"""The ``view`` command (a results folder or a map in the Rerun viewer), and the ``--viz``
of ``localize``, ``demo`` and ``fleet`` (the viewer while they run): docs/viewer.md. Rerun
is imported only when asked for."""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager
from enum import StrEnum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from cloudvslam.cli.common import console

RRD_MAGIC = b"RRF2"  # the first bytes of an .rrd file (Rerun 0.47's encoding)

if TYPE_CHECKING:
    from cloudvslam.datasets import FrameSelection, Intrinsics
    from cloudvslam.fleet import WatchRobot
    from cloudvslam.playback import FrameProgress
    from cloudvslam.search.frame_search import SearchTrace
    from cloudvslam.viz.session import FleetViz, VizSession


def view(
    path: Annotated[
        Path, typer.Argument(help="Results folder of `localize`, or a landmark database (.db).")
    ],
    web: Annotated[
        bool,
        typer.Option(
            "--web",
            help="Serve the web viewer on 127.0.0.1 (its address is printed); Ctrl-C stops.",
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option("--out", "-o", help="Write the recording to this .rrd file instead."),
    ] = None,
    force: Annotated[bool, typer.Option(help="Replace an existing --out file.")] = False,
    robot: Annotated[str, typer.Option(help="The robot's name in the entity paths.")] = "robot",
) -> None:
    """Show a run (image, keypoints, search rounds, path against the map) or a map in Rerun.

    Without --web or --out, the native viewer of the Rerun wheel is started."""
    from cloudvslam.errors import ConfigError, DatasetError
    from cloudvslam.outputs import check_output_file, output_file
    from cloudvslam.viz import require_rerun

    require_rerun()
    if web and out is not None:
        raise ConfigError("--web and --out: choose one (serve the viewer, or write a file)")
    if not path.exists():
        raise DatasetError(f"{path}: no such results folder or map")
    if out is not None:
        # --force replaces a recording only (a file that starts as Rerun's .rrd files do).
        check_output_file(out, force, (path,), is_recording, "Rerun recording")
        with output_file(out, force, (path,)) as temporary:
            _write_recording(path, temporary, robot)
        console.print(f"recording written to {out}")
        return
    _show(path, web, robot)


def is_recording(path: Path) -> bool:
    """Whether a file starts as Rerun's ``.rrd`` files do."""
    with open(path, "rb") as handle:
        return handle.read(len(RRD_MAGIC)) == RRD_MAGIC


def _write_recording(path: Path, rrd: Path, robot: str) -> None:
    from cloudvslam.viz.live import open_file_stream

    stream = open_file_stream(rrd, (robot,))
    try:
        _record(stream, path, robot)
    finally:
        stream.disconnect()  # writes the file's footer


def _show(path: Path, web: bool, robot: str) -> None:
    import rerun as rr

    from cloudvslam.viz.live import APPLICATION_ID, serve_live
    from cloudvslam.viz.recording import default_blueprint

    stream = rr.RecordingStream(APPLICATION_ID)
    if not web:
        stream.spawn(default_blueprint=default_blueprint([robot]))
        _record(stream, path, robot)
        stream.flush()
        return
    url = serve_live(stream, robots=(robot,))
    console.print(f"viewer at {url} (Ctrl-C stops)")
    _record(stream, path, robot)
    stream.flush()
    while True:  # the viewer is served by this process
        time.sleep(1.0)


def _record(stream, path: Path, robot: str) -> None:
    from cloudvslam.viz.view import record_map, record_run

    if path.is_dir():
        for note in record_run(stream, path, robot):
            console.print(f"note: {note}")
    else:
        record_map(stream, path)


class VizMode(StrEnum):
    """``--viz``: a recording in the results folder, or the web viewer served live."""

    rrd = "rrd"
    live = "live"


VizOption = Annotated[
    VizMode | None,
    typer.Option(
        "--viz",
        help="Watch the run in Rerun: rrd writes recording.rrd into the results folder; live "
        "serves the web viewer on 127.0.0.1 (its address is printed) until Ctrl-C.",
    ),
]


def require_viewer(mode: VizMode | None) -> None:
    """With ``--viz``: stop before any work if the Rerun SDK is missing (one line, how to
    install it)."""
    if mode is not None:
        from cloudvslam.viz import require_rerun

        require_rerun()


class RunViewer:
    """What ``localize`` hands the run when ``--viz`` is given (nothing happens without it)."""

    def __init__(self, session: VizSession | None = None) -> None:
        self.session = session

    @property
    def trace(self) -> SearchTrace | None:
        """The search trace to give ``localize_dataset`` (None without ``--viz``)."""
        return None if self.session is None else self.session.logger.search_recorder

    def progress(self, update: FrameProgress) -> FrameProgress:
        """``update`` and, with ``--viz``, the viewer's logger after it."""
        if self.session is None:
            return update
        from cloudvslam.viz.live import tee_progress

        return tee_progress(update, self.session.logger.progress)

    def keep_serving(self) -> None:
        """``--viz live``: serve the viewer until Ctrl-C (the run is over)."""
        keep_serving(self.session)


def keep_serving(session: VizSession | None) -> None:
    """``--viz live``: serve the session's viewer until Ctrl-C (the run is over)."""
    if session is not None and session.url is not None:
        console.print(f"viewer at {session.url} (Ctrl-C stops)")
        while True:
            time.sleep(1.0)


@contextmanager
def run_viewer(
    mode: VizMode | None,
    out: Path,
    dataset: Path,
    database: Path | None,
    selection: FrameSelection | None,
    plane_mode: str,
    open_options: dict[str, Any] | None = None,
    intrinsics: Intrinsics | None = None,
) -> Iterator[RunViewer]:
    """The viewer of a ``localize`` (or ``demo``) run; on leaving, the recording is closed
    (``rrd``: moved into the results folder ``out`` once the run wrote it, dropped if the run
    failed)."""
    if mode is None:
        yield RunViewer()
        return
    require_viewer(mode)
    from cloudvslam.viz.session import start_viz

    session = start_viz(
        mode.value, out, dataset, database, selection, plane_mode, open_options, intrinsics
    )
    with _closed_at_end(session, out):
        yield RunViewer(session)


class FleetViewer:
    """What ``fleet`` hands ``run_fleet`` when ``--viz`` is given: ``watch``, which gives each
    robot its logger (None without ``--viz``)."""

    def __init__(self, fleet: FleetViz | None = None) -> None:
        self.session = None if fleet is None else fleet.session
        self.watch: WatchRobot | None = None if fleet is None else fleet.watch

    def keep_serving(self) -> None:
        """``--viz live``: serve the viewer until Ctrl-C (the fleet is over)."""
        keep_serving(self.session)


@contextmanager
def fleet_viewer(
    mode: VizMode | None, out: Path, database: Path, robots: tuple[str, ...], plane_mode: str
) -> Iterator[FleetViewer]:
    """The viewer of a ``fleet``: one recording, one entity tree per robot; on leaving, as
    ``run_viewer`` (``rrd``: ``recording.rrd`` in the fleet's folder ``out``)."""
    if mode is None:
        yield FleetViewer()
        return
    require_viewer(mode)
    from cloudvslam.viz.session import FleetViz

    fleet = FleetViz(mode.value, out, database, robots, plane_mode)
    with _closed_at_end(fleet.session, out):
        yield FleetViewer(fleet)


@contextmanager
def _closed_at_end(session: VizSession, out: Path) -> Iterator[None]:
    """Close the session on leaving: its recording moved into ``out`` if the block completed,
    dropped if it failed."""
    if session.url is not None:
        console.print(f"viewer at {session.url}")
    completed = False
    try:
        yield
        completed = True
    finally:
        recording = session.close(out if completed else None)
    if recording is not None:
        console.print(f"recording in {recording}")
