"""SIGTERM and Ctrl-C under the real command line, at any moment of ``build-db`` and ``db add``:
the database holds whole keyframes or none of them, the user's file is never corrupted or
deleted, no temporary file is left, and the command ends with one line and 143 (SIGTERM) or
130 (SIGINT).

Each run is a real ``cloudvslam`` process with the CLI's own signal handlers. To make dozens of
runs affordable, one driver process imports the CLI once and forks a child per run (a fork of
an imported interpreter starts at once, where a fresh ``python -m cloudvslam.cli`` spends
seconds importing). The driver signals the child after a delay; the delays grow until a run
ends before its signal, so the sweep covers the whole build on any machine's speed. Where a
moment is too short to hit by delay (just before and after the database is published, and
while a failed build is cleaned up), the child signals itself when it reaches that function:
a real signal at a chosen place, not a stand-in for the code it interrupts.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import sqlite3
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

FIRST_DELAY_S = 0.004
DELAY_GROWTH = 2.0
MAX_RUNS = 60  # a sweep that never completes a run fails instead of looping for ever
GIVE_UP_S = 120.0
BUILD = "cloudvslam.building:build_database"  # the sweep's delays count from these calls
ADD = "cloudvslam.building:add_to_database"

# Runs ``cloudvslam`` commands as forked children; one JSON request per line on stdin, one
# JSON answer ({"code": exit code}) per line on stdout.
DRIVER = r"""
import importlib, json, os, signal, sys, time, traceback
from cloudvslam.cli import main

def signal_at(target, when, signum):
    module_name, _, attribute = target.partition(":")
    owner = importlib.import_module(module_name)
    *path, name = attribute.split(".")
    for part in path:
        owner = getattr(owner, part)
    real, fired = getattr(owner, name), []
    def wrapped(*arguments, **options):
        if when == "before" and not fired:
            fired.append(os.kill(os.getpid(), signum))
        result = real(*arguments, **options)
        if when == "after" and not fired:
            fired.append(os.kill(os.getpid(), signum))
        return result
    setattr(owner, name, wrapped)

def tell_when_reached(target, ready):
    module_name, _, name = target.partition(":")
    module = importlib.import_module(module_name)
    real = getattr(module, name)
    def wrapped(*arguments, **options):
        os.write(ready, b"r")
        return real(*arguments, **options)
    setattr(module, name, wrapped)

def child(request, ready):
    log = os.open(request["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    os.dup2(log, 1)
    os.dup2(log, 2)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    code = 0
    try:
        if request.get("start"):
            tell_when_reached(request["start"], ready)
        for target, when in request["triggers"]:
            signal_at(target, when, request["signal"])
        sys.argv = ["cloudvslam", *request["argv"]]
        main()
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 99
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)

for line in sys.stdin:
    request = json.loads(line)
    reader, ready = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(reader)
        child(request, ready)
    os.close(ready)
    started = os.read(reader, 1)  # b"": the child ended first
    os.close(reader)
    if request.get("delay_s") is not None and started:
        time.sleep(request["delay_s"])
        os.kill(pid, request["signal"])
    _, status = os.waitpid(pid, 0)
    code = os.waitstatus_to_exitcode(status)
    print(json.dumps({"code": code}), flush=True)
"""


class Driver:
    """The driver process: ``run`` one command, optionally signalled, and get its exit code
    and output."""

    def __init__(self, folder: Path) -> None:
        self._folder = folder
        self._runs = 0
        self._process = subprocess.Popen(
            [sys.executable, "-c", DRIVER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )

    def run(
        self,
        argv: list[str],
        sent: signal.Signals | None = None,
        delay_s: float | None = None,
        triggers: tuple[tuple[str, str], ...] = (),
        start: str | None = None,
    ) -> tuple[int, str]:
        """Run ``cloudvslam ARGV``; send ``sent`` ``delay_s`` after the child called
        ``start`` (``module:function``, the library function behind the command), or where
        the child reaches each of ``triggers`` (``module:function``, ``before`` or ``after``
        its first call). Returns the exit code and the output."""
        self._runs += 1
        log = self._folder / f"run-{self._runs}.log"
        request = {"argv": argv, "log": str(log), "delay_s": delay_s, "triggers": triggers}
        request["start"] = start
        request["signal"] = None if sent is None else int(sent)
        assert self._process.stdin is not None and self._process.stdout is not None
        self._process.stdin.write(json.dumps(request) + "\n")
        self._process.stdin.flush()
        answer = self._process.stdout.readline()
        assert answer, "the driver died"
        return json.loads(answer)["code"], log.read_text()

    def close(self) -> None:
        assert self._process.stdin is not None
        self._process.stdin.close()
        self._process.wait(timeout=GIVE_UP_S)


@pytest.fixture(scope="module")
def driver(tmp_path_factory) -> Iterator[Driver]:
    running = Driver(tmp_path_factory.mktemp("runs"))
    yield running
    running.close()


@dataclass(frozen=True)
class Scene:
    dataset: Path
    old_database: Path  # frames 0:4
    old_landmarks: int
    whole_landmarks: int  # of a build of every frame, as a build or an addition completes it


@pytest.fixture(scope="module")
def scene(tiny_room, tmp_path_factory) -> Scene:
    """The tiny room (8 frames, each a keyframe) and a map of its first 4."""
    from cloudvslam.building import build_database
    from cloudvslam.datasets import FrameSelection, open_dataset

    root = tmp_path_factory.mktemp("interrupted-build")
    old = root / "old.db"
    summary = build_database(open_dataset(tiny_room), old, selection=FrameSelection(0, 4))
    whole = build_database(open_dataset(tiny_room), root / "whole.db")
    assert 0 < summary.landmarks < whole.landmarks
    return Scene(tiny_room, old, summary.landmarks, whole.landmarks)


def landmark_ids(path: Path) -> list[int]:
    """The landmark ids of a database that SQLite finds intact."""
    connection = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        assert connection.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        return [row[0] for row in connection.execute("SELECT id FROM landmarks ORDER BY id")]
    finally:
        connection.close()


def info_landmarks(driver: Driver, path: Path) -> int:
    """The landmark count ``cloudvslam db info`` reports."""
    code, text = driver.run(["db", "info", str(path)])
    assert code == 0, text
    match = re.search(r"landmarks\s*\W\s*(\d+)", text)
    assert match, text
    return int(match[1])


def report_of(code: int, text: str, sent: signal.Signals) -> str | None:
    """The one line an interrupted run ends with (None: the run completed).

    A signal that lands while the progress display closes can cut its last drawing before
    its newline (rich, on a file): the report then follows a progress bar on its line.
    """
    assert "Traceback" not in text, text
    if code == 0:
        return None
    assert code == (143 if sent == signal.SIGTERM else 130), text
    found = [match[0].strip() for match in re.finditer(r"(interrupted|terminated)\b.*", text)]
    assert len(found) == 1, text
    last_line = text.rstrip().splitlines()[-1]
    assert last_line.endswith(found[0]), text
    assert not last_line[: -len(found[0])].strip() or "━" in last_line, text
    return found[0]


def expected_states(report: str | None) -> set[str]:
    """What the database may be after a run that ended so: ``whole`` (every keyframe),
    ``old`` (as before the run: the old database, or no file for a new build)."""
    if report is None or " holds all of them " in report:
        return {"whole"}
    if "no database written" in report or " holds none of them " in report:
        return {"old"}
    # Signalled outside the writing (before it began, or after it ended): either, but whole.
    assert report in ("terminated", "interrupted"), report
    return {"old", "whole"}


def state_of(path: Path, scene: Scene, old_bytes: bytes | None) -> str:
    """``old``, ``whole``, or what is wrong with the database at ``path``."""
    if not path.exists():
        return "old" if old_bytes is None else "deleted"
    if old_bytes is not None and path.read_bytes() == old_bytes:
        return "old"
    count = len(landmark_ids(path))
    return "whole" if count == scene.whole_landmarks else f"{count} landmarks"


def only(folder: Path, *names: str) -> None:
    """No temporary file (``.NAME.*.partial``, journals) beside the database."""
    left = sorted(entry.name for entry in folder.iterdir())
    assert left == sorted(names), left


def sweep(run_once: Callable[[signal.Signals, float], str | None]) -> int:
    """Signal after growing delays (SIGTERM and SIGINT in turn) until a run completes;
    returns how many runs were interrupted."""
    delay_s = 0.0
    for attempt in range(MAX_RUNS):
        sent = signal.SIGTERM if attempt % 2 == 0 else signal.SIGINT
        if run_once(sent, delay_s) is None:
            return attempt
        delay_s = max(delay_s * DELAY_GROWTH, FIRST_DELAY_S)
    raise AssertionError(f"{MAX_RUNS} runs, none of them completed")


def test_a_build_signalled_at_any_moment_leaves_the_old_database_or_a_whole_one(
    driver, scene, tmp_path
):
    """Runs in turn: a new build (SIGTERM), then a rebuild with --force over the old
    database (SIGINT)."""
    out = tmp_path / "map.db"
    argv = ["build-db", str(scene.dataset), "--out", str(out), "--poses", "gt"]
    old_bytes = scene.old_database.read_bytes()
    shown: list[int] = []

    def run_once(sent: signal.Signals, delay_s: float) -> str | None:
        rebuild = sent == signal.SIGINT
        if rebuild:
            out.write_bytes(old_bytes)
        code, text = driver.run([*argv, "--force"] if rebuild else argv, sent, delay_s, start=BUILD)
        report = report_of(code, text, sent)
        state = state_of(out, scene, old_bytes if rebuild else None)
        assert state in expected_states(report), (state, report)
        if rebuild and state == "old" and not shown:  # what the user sees (once: bytes say)
            shown.append(info_landmarks(driver, out))
        only(tmp_path, *([out.name] if out.exists() else []))
        with contextlib.suppress(FileNotFoundError):
            out.unlink()
        return report

    assert sweep(run_once) >= 2
    assert shown in ([], [scene.old_landmarks])


def test_an_addition_signalled_at_any_moment_adds_all_keyframes_or_none(driver, scene, tmp_path):
    path = tmp_path / "map.db"
    argv = ["db", "add", str(path), str(scene.dataset), "--frames", "4:", "--poses", "gt"]
    old_bytes, old_ids = scene.old_database.read_bytes(), landmark_ids(scene.old_database)
    shown: list[int] = []

    def run_once(sent: signal.Signals, delay_s: float) -> str | None:
        path.write_bytes(old_bytes)
        code, text = driver.run(argv, sent, delay_s, start=ADD)
        report = report_of(code, text, sent)
        state = state_of(path, scene, old_bytes)
        assert state in expected_states(report), (state, report)
        assert landmark_ids(path)[: len(old_ids)] == old_ids
        if state == "old" and not shown:
            shown.append(info_landmarks(driver, path))
        only(tmp_path, path.name)
        return report

    assert sweep(run_once) >= 2
    assert shown in ([], [len(old_ids)])


# Moments too short to hit by a delay: where the child signals itself (function, before or
# after its first call), and what the database then holds. Publishing, once begun, is not cut
# short: the interrupt follows it. Cleaning up follows a first interrupt, so that one has two.
WRITER = "cloudvslam.database.writer"
PUBLISHED = "holds all of them (the database was published before it stopped)"
BUILD_MOMENTS = {
    "just before publishing": (((f"{WRITER}:publish", "before"),), PUBLISHED),
    "just after publishing": (((f"{WRITER}:publish", "after"),), PUBLISHED),
    "again while cleaning up": (
        ((f"{WRITER}:_RowWriter.add_landmark", "before"), (f"{WRITER}:journal_path", "before")),
        "no database written",
    ),
}


@pytest.mark.parametrize(
    ("moment", "sent"),
    [
        ("just before publishing", signal.SIGTERM),
        ("just after publishing", signal.SIGINT),
        ("again while cleaning up", signal.SIGTERM),
        ("again while cleaning up", signal.SIGINT),
    ],
)
def test_a_build_signalled_while_it_publishes_says_what_it_kept(
    driver, scene, tmp_path, moment, sent
):
    out = tmp_path / "new.db"
    argv = ["build-db", str(scene.dataset), "--out", str(out), "--poses", "gt"]
    triggers, kept = BUILD_MOMENTS[moment]
    code, text = driver.run(argv, sent, triggers=triggers)
    report = report_of(code, text, sent)
    assert report is not None, text
    if kept == PUBLISHED:
        assert report.endswith(f"; {out} {PUBLISHED}"), report
        assert info_landmarks(driver, out) == len(landmark_ids(out)) == scene.whole_landmarks
        only(tmp_path, out.name)
    else:
        assert re.fullmatch(r"interrupted after 0 of \d+ keyframes; no database written .*", report)
        only(tmp_path)


@pytest.mark.parametrize("when", ["before", "after"])
def test_an_addition_signalled_as_it_commits_says_what_it_kept(driver, scene, tmp_path, when):
    """``before``: the signal comes as the new rows are counted, just before COMMIT; the
    commit is not cut short, the interrupt follows it. ``after``: the same, once counted."""
    path = tmp_path / "map.db"
    path.write_bytes(scene.old_database.read_bytes())
    argv = ["db", "add", str(path), str(scene.dataset), "--frames", "4:", "--poses", "gt"]
    trigger = (f"{WRITER}:_RowWriter.count_landmarks", when)
    code, text = driver.run(argv, signal.SIGTERM, triggers=(trigger,))
    report = report_of(code, text, signal.SIGTERM)
    assert report is not None and report.endswith(
        f"{path} holds all of them (the addition was committed before it stopped)"
    ), text
    ids, old_ids = landmark_ids(path), landmark_ids(scene.old_database)
    assert ids[: len(old_ids)] == old_ids and len(ids) == scene.whole_landmarks
    assert info_landmarks(driver, path) == len(ids)
    only(tmp_path, path.name)
