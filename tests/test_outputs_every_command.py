"""One output rule for every path a command writes (``cloudvslam.outputs``): each command that
writes a file, a folder or a socket refuses an existing file, a folder of the user's, a folder
cloudvslam made for another purpose, and its own input, with exit code 1 and one error line
naming the path, and leaves what was there byte for byte as it was.

The commands run in this process (``cloudvslam.cli.main``, as the console script does): every
check comes before any real work, so each case takes milliseconds. One ROS 2 case runs as a
real subprocess.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import typer.core
import typer.main

from cloudvslam.backends.shared_memory import shared_folder
from cloudvslam.cli import app, main
from cloudvslam.errors import ConfigError
from cloudvslam.outputs import (
    MARKER,
    check_socket_path,
    output_file,
    output_folder,
    write_marker,
)

OUTPUT_OPTIONS = {"--out", "-o", "--json", "--socket"}


@dataclass(frozen=True)
class Inputs:
    """Paths a command reads: a tiny real dataset, and stand-ins that are never opened
    (every output check runs before any input is read)."""

    dataset: Path
    database: Path
    trajectory: Path
    config: Path
    robots: Path


@dataclass(frozen=True)
class Writer:
    """How to run one writing command with its output at ``out``."""

    arguments: Callable[[Path, Inputs], list[object]]
    force: bool  # the command has --force (a replaceable output)
    own_input: Callable[[Inputs], Path] | None  # an input to give as the output
    # --force replaces only a file or folder cloudvslam wrote for the same purpose (a
    # database, a results folder); False: a single output file, which --force replaces.
    kind_checked: bool = True


# Every command that writes a path (file, folder, socket), by its command path. A new command
# with an --out/-o/--json/--socket option (or an ``out`` argument) must be added here or to
# PRINTS_ONLY: test_every_writing_command_is_listed fails until it is.
WRITERS: dict[str, Writer] = {
    "synth": Writer(lambda out, given: ["synth", out], True, None),
    # A recording (.rrd) of a results folder or a map (the viewer, docs/viewer.md).
    "view": Writer(
        lambda out, given: ["view", given.database, "--out", out],
        True,
        lambda given: given.database,
    ),
    "build-db": Writer(
        lambda out, given: ["build-db", given.dataset, "--config", given.config, "--out", out],
        True,
        lambda given: given.config,
    ),
    "localize": Writer(
        lambda out, given: ["localize", given.dataset, "--db", given.database, "--out", out],
        True,
        lambda given: given.dataset,
    ),
    "evaluate": Writer(
        lambda out, given: ["evaluate", given.trajectory, "--gt", given.dataset, "--json", out],
        True,
        lambda given: given.trajectory,
        kind_checked=False,
    ),
    "demo": Writer(
        lambda out, given: ["demo", "--dataset", given.dataset, "--out", out],
        True,
        lambda given: given.dataset,
    ),
    "fleet": Writer(
        lambda out, given: ["fleet", "--robots", given.robots, "--db", given.database, "-o", out],
        True,
        lambda given: given.database.parent,  # a folder that holds an input
    ),
    "camera": Writer(
        lambda out, given: ["camera", given.dataset, "--socket", out, "--wait", "0.1"],
        False,
        lambda given: given.dataset,
    ),
    "db export-poses": Writer(
        lambda out, given: ["db", "export-poses", given.database, out],
        True,
        lambda given: given.database,
        kind_checked=False,
    ),
    "ros localize": Writer(
        lambda out, given: ["ros", "localize", "--db", given.database, "--out", out],
        True,
        lambda given: given.database.parent,
    ),
    "ros2 localize": Writer(
        lambda out, given: ["ros2", "localize", "--db", given.database, "--out", out],
        True,
        lambda given: given.database.parent,
    ),
    "ros monitor": Writer(
        lambda out, given: ["ros", "monitor", "--json", out], True, None, kind_checked=False
    ),
    "ros2 monitor": Writer(
        lambda out, given: ["ros2", "monitor", "--json", out], True, None, kind_checked=False
    ),
    "ros2 record": Writer(lambda out, given: ["ros2", "record", "--out", out], False, None),
}
# Commands whose --json is a flag that prints JSON on stdout: they write no path.
PRINTS_ONLY = {"doctor", "db info", "cluster status"}


def _commands() -> dict[str, object]:
    found: dict[str, object] = {}

    def walk(command: object, path: list[str]) -> None:
        if isinstance(command, typer.core.TyperGroup):
            for name, sub in command.commands.items():
                walk(sub, [*path, name])
        else:
            found[" ".join(path)] = command

    walk(typer.main.get_command(app), [])
    return found


def _writes_a_path(command: object) -> bool:
    for parameter in command.params:  # type: ignore[attr-defined]
        if set(parameter.opts) & OUTPUT_OPTIONS or parameter.name in ("out", "json_out"):
            return True
    return False


def test_every_writing_command_is_listed():
    commands = _commands()
    writing = {name for name, command in commands.items() if _writes_a_path(command)}
    assert "localize" in writing and "ros2 record" in writing  # the walk sees the sub-groups
    assert writing == set(WRITERS) | PRINTS_ONLY, (
        f"not listed: {sorted(writing - set(WRITERS) - PRINTS_ONLY)}; "
        f"listed but gone: {sorted(set(WRITERS) | PRINTS_ONLY - writing)}"
    )
    for name in PRINTS_ONLY:
        (json_flag,) = [p for p in commands[name].params if "--json" in p.opts]
        assert json_flag.is_flag, f"{name} --json takes a path now: list it in WRITERS"
    for name, writer in WRITERS.items():
        options = {o for p in commands[name].params for o in p.opts}
        assert ("--force" in options) == writer.force, name


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> Inputs:
    from cloudvslam.synth import SynthSettings, synthesize

    root = tmp_path_factory.mktemp("inputs")
    dataset = root / "scene"
    tiny = SynthSettings.at_size(64, 48, scene="room", laps=1, fps=2.0, lap_seconds=2.0)
    synthesize(dataset, tiny, workers=1)
    maps = root / "maps"
    maps.mkdir()
    database = maps / "map.db"
    database.write_bytes(b"stands in for a database: never opened\n")
    trajectory = root / "run.txt"
    trajectory.write_text("# timestamp tx ty tz qx qy qz qw\n0.0 0 0 0 0 0 0 1\n")
    config = root / "build.toml"
    config.write_text("[features]\nn_features = 500\n")
    robots = root / "robots.toml"
    robots.write_text(f'[[robot]]\nname = "one"\ndataset = "{dataset}"\n')
    return Inputs(dataset, database, trajectory, config, robots)


def run_cli(arguments: list[object], capsys) -> tuple[int, list[str]]:
    """``cloudvslam ARGUMENTS`` in this process: its exit code and its stderr lines."""
    previous = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    argv = sys.argv
    sys.argv = ["cloudvslam", *map(str, arguments)]
    try:
        with pytest.raises(SystemExit) as exited:
            main()
    finally:
        sys.argv = argv
        signal.signal(signal.SIGTERM, previous[0])
        signal.signal(signal.SIGINT, previous[1])
    return exited.value.code, capsys.readouterr().err.strip().splitlines()


def snapshot(path: Path) -> dict[str, bytes] | bytes:
    """Everything at ``path`` (a file's bytes, a folder's files by relative path)."""
    if path.is_file():
        return path.read_bytes()
    return {
        str(entry.relative_to(path)): entry.read_bytes() if entry.is_file() else b"<dir>"
        for entry in sorted(path.rglob("*"))
    }


def assert_refused(arguments: list[object], protected: Path, capsys) -> str:
    """The command exits 1 with one line naming ``protected``, which is as it was, and leaves
    nothing beside it (no staging folder or temporary file)."""
    before, siblings = snapshot(protected), sorted(protected.parent.iterdir())
    memory = set(shared_folder().glob(f"cloudvslam-{os.getpid()}-*"))
    code, lines = run_cli(arguments, capsys)
    assert code == 1, lines
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert str(protected) in lines[0], lines
    assert snapshot(protected) == before
    assert sorted(protected.parent.iterdir()) == siblings
    assert set(shared_folder().glob(f"cloudvslam-{os.getpid()}-*")) == memory  # no leak
    return lines[0]


def _foreign_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "mine"
    (folder / "notes").mkdir(parents=True)
    (folder / "notes" / "todo.txt").write_text("the user's own files\n")
    (folder / "paper.tex").write_text("\\documentclass{article}\n")
    return folder


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_an_existing_file_is_refused(name, inputs, tmp_path, capsys):
    protected = tmp_path / "precious.db"
    protected.write_bytes(b"SQLite format 3\x00 the user's data")
    writer = WRITERS[name]
    line = assert_refused(writer.arguments(protected, inputs), protected, capsys)
    if writer.force and not writer.kind_checked:  # a single output file: --force replaces it
        assert "pass --force" in line, line
    if writer.force and writer.kind_checked:  # --force replaces only what cloudvslam wrote
        assert_refused([*writer.arguments(protected, inputs), "--force"], protected, capsys)


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_a_folder_of_the_users_is_refused(name, inputs, tmp_path, capsys):
    protected = _foreign_folder(tmp_path)
    writer = WRITERS[name]
    assert_refused(writer.arguments(protected, inputs), protected, capsys)
    if writer.force:
        assert_refused([*writer.arguments(protected, inputs), "--force"], protected, capsys)


@pytest.mark.parametrize("name", sorted(name for name, w in WRITERS.items() if w.own_input))
def test_its_own_input_is_refused(name, inputs, capsys):
    writer = WRITERS[name]
    assert writer.own_input is not None
    protected = writer.own_input(inputs)
    arguments = writer.arguments(protected, inputs)
    line = assert_refused([*arguments, "--force"] if writer.force else arguments, protected, capsys)
    assert "input" in line or "not a socket" in line, line


FOLDER_KINDS = {"synth": "synthetic scene", "localize": "results", "demo": "demo", "fleet": "fleet"}


@pytest.mark.parametrize("name", sorted(FOLDER_KINDS))
def test_force_replaces_only_a_folder_of_the_same_kind(name, inputs, tmp_path, capsys):
    protected = tmp_path / "made"
    protected.mkdir()
    (protected / "trajectory.txt").write_text("# made by cloudvslam, for another purpose\n")
    other = "synthetic scene" if FOLDER_KINDS[name] != "synthetic scene" else "results"
    write_marker(protected, other)
    line = assert_refused(
        [*WRITERS[name].arguments(protected, inputs), "--force"], protected, capsys
    )
    assert other in line, line


def test_a_socket_path_may_replace_only_a_stale_socket(tmp_path):
    path = tmp_path / "camera.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(str(path))
    listener.listen(1)
    with pytest.raises(ConfigError, match="another process listens"):
        check_socket_path(path)
    listener.close()  # the socket file stays: a killed camera's leftover
    check_socket_path(path)  # stale: may be replaced
    path.unlink()
    path.mkdir()
    with pytest.raises(ConfigError, match="not a socket"):
        check_socket_path(path)


def test_the_camera_replaces_a_stale_socket_and_removes_only_its_own(inputs, tmp_path):
    from cloudvslam.camera import CameraPlayer
    from cloudvslam.datasets import open_dataset

    path = tmp_path / "camera.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()
    player = CameraPlayer(open_dataset(inputs.dataset), [0], 1.0, path)
    assert player.memory_path.exists()
    player.close()
    assert not path.exists() and not player.memory_path.exists()


def test_a_file_is_written_whole_or_not_at_all(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text("old\n")
    with pytest.raises(RuntimeError), output_file(path, force=True) as temporary:
        temporary.write_text("half")
        raise RuntimeError("the disk filled up")
    assert path.read_text() == "old\n" and sorted(tmp_path.iterdir()) == [path]
    with output_file(path, force=True) as temporary:
        temporary.write_text("new\n")
    assert path.read_text() == "new\n" and sorted(tmp_path.iterdir()) == [path]


def test_a_folder_of_the_same_kind_is_replaced_whole_with_force(tmp_path):
    path = tmp_path / "run"
    with output_folder(path, False, "results") as staging:
        (staging / "trajectory.png").write_text("stale plot\n")
    with output_folder(path, True, "results") as staging:
        (staging / "trajectory.txt").write_text("new\n")
    assert sorted(entry.name for entry in path.iterdir()) == [MARKER, "trajectory.txt"]
    assert json.loads((path / MARKER).read_text())["kind"] == "results"


def test_an_error_is_one_line_whatever_the_terminal_width(inputs, tmp_path):
    protected = _foreign_folder(tmp_path / ("a-rather-long-folder-name-" * 3))
    arguments = [sys.executable, "-m", "cloudvslam.cli", "localize", str(inputs.dataset)]
    arguments += ["--db", str(inputs.database), "--out", str(protected), "--force"]
    completed = subprocess.run(
        arguments,
        capture_output=True,
        text=True,
        env={**os.environ, "COLUMNS": "40"},
        timeout=120,
    )
    lines = completed.stderr.strip().splitlines()
    assert completed.returncode == 1 and len(lines) == 1, completed.stderr
    assert str(protected) in lines[0] and "not replacing it" in lines[0]
    assert "localizing" not in completed.stderr  # no progress bar before the refusal


def test_ros2_localize_refuses_its_out_before_a_node_starts(inputs, tmp_path):
    """As a user runs it: a file at --out is refused at once (before this it was overwritten,
    or lost every result of the session at shutdown)."""
    protected = tmp_path / "results.txt"
    protected.write_text("the user's notes\n")
    arguments = [sys.executable, "-m", "cloudvslam.ros2.cli", "localize"]
    arguments += ["--db", str(inputs.database), "--out", str(protected), "--force"]
    completed = subprocess.run(
        arguments,
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = completed.stderr.strip().splitlines()
    assert completed.returncode == 1 and len(lines) == 1, completed.stderr
    assert str(protected) in lines[0] and protected.read_text() == "the user's notes\n"
    assert "ready" not in completed.stderr and "Fast DDS" not in completed.stderr
