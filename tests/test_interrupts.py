"""Ctrl-C and SIGTERM keep the work: an interrupted ``localize`` writes the frames it finished
as a complete results folder marked partial, says so on one line and exits 130 (Ctrl-C) or
143 (SIGTERM), without a traceback from it or its worker processes; an interrupted build says
how far it got and leaves the destination as it was; a full disk is one error line.

The localize runs are real processes on a terminal (a pseudo-terminal, so that the progress
bar draws), signalled once the bar reports a few frames: the frames play in real time at
4 Hz, so the rest of the run takes seconds of recorded time however fast the machine is.
"""

from __future__ import annotations

import json
import os
import pty
import re
import resource
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from cloudvslam.backends.shared_memory import shared_folder
from cloudvslam.database.interrupts import Interrupted
from cloudvslam.outputs import MARKER

CLI = [sys.executable, "-m", "cloudvslam.cli"]
FRAMES_BEFORE_SIGNAL = 3
GIVE_UP_S = 180.0  # a hung run fails the test instead of hanging CI (no timing margin)
_ANSI = re.compile(rb"\x1b\[[0-9;?]*[A-Za-z]")


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path, int]:
    """A room at 160 x 120 and 4 Hz, two laps of 24 frames; a map of the first lap."""
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset
    from cloudvslam.synth import SynthSettings, synthesize

    root = tmp_path_factory.mktemp("interrupts")
    settings = SynthSettings.at_size(160, 120, scene="room", fps=4.0, lap_seconds=6.0)
    summary = synthesize(root / "scene", settings, workers=1)
    lap = summary.lap_start_indices[1]
    database = root / "map.db"
    build_database(open_dataset(root / "scene"), database, selection=FrameSelection(0, lap))
    return root / "scene", database, lap


def _ctrl_c_as_at_a_terminal() -> None:
    """The child's SIGINT as a shell in the foreground gives it (the default): a process
    inherits an ignored SIGINT, and the test process's may have been left ignored by an
    earlier test in the same session (ROS's in-process nodes install their own handlers)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_and_signal(arguments: list[str], sent: signal.Signals, group: bool) -> tuple[int, str, int]:
    """Run ``cloudvslam ARGUMENTS`` with stderr on a terminal; once its progress bar shows
    ``FRAMES_BEFORE_SIGNAL`` frames, send ``sent`` (to its process group, as a terminal's
    Ctrl-C does, if ``group``). Returns the exit code, the terminal's text and the pid."""
    controller, terminal = pty.openpty()
    process = subprocess.Popen(
        [*CLI, *arguments],
        stdin=subprocess.DEVNULL,
        stdout=terminal,
        stderr=terminal,
        start_new_session=True,
        preexec_fn=_ctrl_c_as_at_a_terminal,
    )
    os.close(terminal)
    seen, signalled = b"", False
    give_up = time.monotonic() + GIVE_UP_S
    try:
        while time.monotonic() < give_up:
            ready, _, _ = select.select([controller], [], [], 1.0)
            if not ready:
                continue
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # the process closed the terminal
                break
            if not chunk:
                break
            seen += chunk
            counts = re.findall(rb"(\d+)/(\d+)", _ANSI.sub(b"", seen))
            if not signalled and counts and int(counts[-1][0]) >= FRAMES_BEFORE_SIGNAL:
                (os.killpg if group else os.kill)(process.pid, sent)
                signalled = True
        code = process.wait(timeout=GIVE_UP_S)
    finally:
        os.close(controller)
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    text = _ANSI.sub(b"", seen).decode(errors="replace").replace("\r", "\n")
    assert signalled, f"the run ended before {FRAMES_BEFORE_SIGNAL} frames:\n{text}"
    return code, text, process.pid


def check_partial_run(out: Path, text: str, frames: int, signal_name: str) -> None:
    """The one line, and a complete results folder of the frames it names."""
    from cloudvslam.pipeline import evaluate_path
    from cloudvslam.results import read_run

    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    reports = [line.strip() for line in text.splitlines() if "interrupted after" in line]
    assert len(reports) == 1, text
    match = re.fullmatch(
        rf"interrupted after (\d+) of {frames} frames; partial results in (.+)", reports[0]
    )
    assert match and Path(match[2]) == out, reports
    finished = int(match[1])
    assert FRAMES_BEFORE_SIGNAL <= finished < frames
    stamps, poses, log, metrics = read_run(out)
    assert len(log) == finished and len(stamps) == len(poses) <= finished
    assert metrics["run"]["partial"] == {"frames": finished, "of": frames, "signal": signal_name}
    assert json.loads((out / MARKER).read_text()) == {"kind": "results", "partial": True}
    assert (out / "trajectory.png").is_file()
    assert not [entry for entry in out.parent.iterdir() if entry.name.endswith(".partial")]
    # What `cloudvslam evaluate` runs: the partial folder scores against the ground truth.
    assert evaluate_path(out, out.parent / "scene").queries == finished


def test_ctrl_c_at_a_terminal_keeps_the_finished_frames(scene, tmp_path):
    """Ctrl-C reaches the whole process group: the worker processes ignore it (no
    tracebacks), the parent writes what it finished."""
    dataset, database, lap = scene
    out = dataset.parent / "ctrl-c"
    arguments = ["localize", str(dataset), "--db", str(database), "--out", str(out)]
    arguments += ["--frames", f"{lap}:", "--realtime", "--backend", "process", "--workers", "1"]
    code, text, pid = run_and_signal(arguments, signal.SIGINT, group=True)
    assert code == 130, text
    check_partial_run(out, text, lap, "SIGINT")
    assert not list(shared_folder().glob(f"cloudvslam-{pid}-*"))  # the workers' memory freed


def test_sigterm_keeps_the_finished_frames_and_exits_143(scene):
    dataset, database, lap = scene
    out = dataset.parent / "sigterm"
    arguments = ["localize", str(dataset), "--db", str(database), "--out", str(out)]
    code, text, _ = run_and_signal(
        [*arguments, "--frames", f"{lap}:", "--realtime"], signal.SIGTERM, False
    )
    assert code == 143, text
    check_partial_run(out, text, lap, "SIGTERM")


def test_an_interrupted_build_writes_nothing_and_says_how_far_it_got(scene, tmp_path):
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    dataset, database, lap = scene
    out = tmp_path / "map.db"
    out.write_bytes(database.read_bytes())  # an earlier build, to be replaced with --force
    before = out.read_bytes()

    def interrupt_after_two(phase: str, done: int, total: int) -> None:
        if phase == "keyframes" and done == 2:
            raise KeyboardInterrupt  # where Ctrl-C would land, deterministically

    with pytest.raises(Interrupted) as interrupted:
        build_database(
            open_dataset(dataset),
            out,
            selection=FrameSelection(0, lap),
            overwrite=True,
            progress=interrupt_after_two,
        )
    assert re.fullmatch(
        rf"interrupted after 2 of \d+ keyframes; no database written \({re.escape(str(out))} is "
        r"as it was: a build is published whole\)",
        str(interrupted.value),
    ), str(interrupted.value)
    assert out.read_bytes() == before and sorted(tmp_path.iterdir()) == [out]


def _small_files() -> None:
    """A file-size limit as a full disk: writing past it fails with EFBIG."""
    resource.setrlimit(resource.RLIMIT_FSIZE, (2000, 2000))


def test_a_full_disk_is_one_error_line(scene, tmp_path):
    dataset, database, lap = scene
    out = tmp_path / "run"
    arguments = [*CLI, "localize", str(dataset), "--db", str(database), "--out", str(out)]
    completed = subprocess.run(
        [*arguments, "--frames", f"{lap}::6"],
        capture_output=True,
        text=True,
        preexec_fn=_small_files,
        timeout=GIVE_UP_S,
    )
    errors = [line for line in completed.stderr.splitlines() if line.startswith("error:")]
    assert completed.returncode == 1 and "Traceback" not in completed.stderr, completed.stderr
    assert errors == [f"error: {out}: cannot write the results (File too large)"], errors
    assert sorted(tmp_path.iterdir()) == []  # no folder, no staging left


def test_a_full_disk_under_synth_is_one_error_line(tmp_path):
    """OpenCV says an image was not written only by a False: the scene is not published
    half-written, and the error says which image."""
    out = tmp_path / "scene"
    arguments = [*CLI, "synth", str(out), "--width", "160", "--height", "120", "--fps", "2"]
    completed = subprocess.run(
        arguments, capture_output=True, text=True, preexec_fn=_small_files, timeout=GIVE_UP_S
    )
    errors = [line for line in completed.stderr.splitlines() if line.startswith("error:")]
    assert completed.returncode == 1 and "Traceback" not in completed.stderr, completed.stderr
    assert len(errors) == 1 and errors[0].startswith(
        f"error: {out}: cannot write the synthetic scene (could not write the image "
    ), errors
    assert sorted(tmp_path.iterdir()) == []  # no folder, no staging left


def test_an_interrupted_addition_leaves_the_database_as_it_was(scene, tmp_path):
    from cloudvslam.building import add_to_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    dataset, database, lap = scene
    path = tmp_path / "map.db"
    path.write_bytes(database.read_bytes())
    before = path.read_bytes()

    def interrupt_after_one(phase: str, done: int, total: int) -> None:
        if phase == "keyframes" and done == 1:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted, match=r"^interrupted after 1 of \d+ keyframes; .* rolled back"):
        add_to_database(
            open_dataset(dataset), path, FrameSelection(lap, None), progress=interrupt_after_one
        )
    assert path.read_bytes() == before and sorted(tmp_path.iterdir()) == [path]


class CountingDataset:
    """A dataset that says when its robot's player has loaded ``after`` frames."""

    def __init__(self, inner, loaded: threading.Event, after: int) -> None:
        self._inner, self._loaded, self._after, self._count = inner, loaded, after, 0

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __len__(self) -> int:
        return len(self._inner)

    def load_frame(self, index, **options):
        self._count += 1
        if self._count >= self._after:
            self._loaded.set()
        return self._inner.load_frame(index, **options)


def test_an_interrupted_fleet_keeps_what_each_robot_finished(scene, tmp_path, monkeypatch):
    """Ctrl-C (SIGINT to this process, once both robots have frames) stops every robot; each
    robot's folder holds the frames it finished, the fleet is marked partial."""
    from cloudvslam import fleet
    from cloudvslam.config import LocalizationConfig
    from cloudvslam.results import read_run

    dataset, database, lap = scene
    started = [threading.Event(), threading.Event()]
    opened = iter(started)
    real_open = fleet.open_dataset
    monkeypatch.setattr(
        fleet,
        "open_dataset",
        lambda path, *rest, **options: CountingDataset(
            real_open(path, *rest, **options), next(opened), FRAMES_BEFORE_SIGNAL
        ),
    )
    robots = [fleet.RobotSpec(name=name, dataset=dataset, frames=f"{lap}:") for name in "ab"]

    def interrupt_once_both_run() -> None:
        if all(event.wait(GIVE_UP_S) for event in started):
            os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C: it wakes the main thread's wait

    # Ctrl-C's default in this process, whatever an earlier test of the session left.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt_once_both_run, daemon=True).start()
        out = tmp_path / "fleet"
        with pytest.raises(Interrupted, match=r"^interrupted after \d+ of \d+ frames of 2 robots"):
            fleet.run_fleet(robots, database, LocalizationConfig(), out)
    finally:
        if previous is not None:  # None: a handler set outside Python, left as it is
            signal.signal(signal.SIGINT, previous)
    assert json.loads((out / MARKER).read_text()) == {"kind": "fleet", "partial": True}
    for name in "ab":
        stamps, _, log, metrics = read_run(out / name)
        partial = metrics["run"]["partial"]
        assert 0 < len(log) == partial["frames"] < partial["of"] == 24, name
        assert len(stamps) <= len(log)


def test_ctrl_c_waits_for_every_robot_to_write_its_results():
    """The fleet's wait on Ctrl-C returns only once each robot has finished, even when the
    signal lands while the robot is still running (Python 3.11's interrupted Thread.join
    marks a live thread stopped, so a join-based wait returned early: a flaky fleet test)."""
    from cloudvslam.fleet import _wait_or_stop

    stop, finished, written = threading.Event(), threading.Event(), []

    def robot() -> None:
        stop.wait(GIVE_UP_S)
        time.sleep(0.3)  # writing its results after the stop
        written.append(True)
        finished.set()

    worker = threading.Thread(target=robot, daemon=True)
    worker.start()
    timer = threading.Timer(0.1, os.kill, (os.getpid(), signal.SIGINT))
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        timer.start()
        interrupt = _wait_or_stop([finished], stop)
    finally:
        timer.cancel()
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    assert isinstance(interrupt, KeyboardInterrupt) and stop.is_set()
    assert written == [True]
