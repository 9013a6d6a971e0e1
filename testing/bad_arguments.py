"""Each ROS command with a bad argument, and what its one error line must say: run by the
ROS 1 and the ROS 2 suites alike (``record`` is ROS 2's only). A busy machine beside the
command, as on a robot's computer: there a ROS 2 node that exited with rclpy's threads still
running aborted ("terminate called without an active exception", exit 134) in 9 of 12 runs,
against 0 of 20 on an idle machine."""

from __future__ import annotations

import contextlib
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

BAD_ARGUMENTS = {
    "localize-no-database": (["localize", "--db", "nonexist.db"], "no such database file"),
    "localize-bad-qos": (
        ["localize", "--db", "{db}", "--image-qos", "relaible"],
        "--image-qos must be sensor or reliable, got 'relaible'",
    ),
    "localize-misspelled-option": (
        ["localize", "--db", "{db}", "--image-qso", "reliable"],
        "no such option: --image-qso (did you mean --image-qos?)",
    ),
    "localize-bad-tf-mode": (
        ["localize", "--db", "{db}", "--tf", "map-odom"],
        "--tf must be one of auto, odom, base, camera, off; got 'map-odom'",
    ),
    "localize-negative-transform-tolerance": (
        ["localize", "--db", "{db}", "--transform-tolerance", "-1"],
        "--transform-tolerance must be within 0..60 s, got -1.0",
    ),
    "play-no-dataset": (["play", "/nonexistent"], "/nonexistent: no such file or folder"),
    "worker-no-database": (["worker", "--id", "0", "--db", "nonexist.db"], "no such database"),
    "record-existing-folder": (["record", "-o", "{folder}"], "exists; write into a new path"),
    "localize-unknown-parameter": (
        ["localize", "--db", "{db}", "--ros-args", "-p", "image_topik:=/camera/x"],
        "unknown parameter /cloudvslam_localizer:image_topik (did you mean image_topic?)",
    ),
    "play-parameter-of-a-wrong-type": (
        ["play", "{folder}", "--ros-args", "-p", "rate:=fast"],
        "parameter /cloudvslam_player:rate must be a number, got 'fast'",
    ),
}
# ROS 1 has no QoS, no record; its parameters are not given with --ros-args.
ROS2_ONLY = {
    "record-existing-folder",
    "localize-bad-qos",
    "localize-unknown-parameter",
    "play-parameter-of-a-wrong-type",
}


@contextlib.contextmanager
def busy_cores(count: int = 2) -> Iterator[None]:
    """``count`` processes spinning beside the block."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(count)]
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def run_bad_arguments(
    cli: list[str], env: dict[str, str], cases: list[str], database: Path, folder: Path
) -> dict[str, subprocess.CompletedProcess]:
    """Every case's command at once, beside ``busy_cores``: each its own process, so that they
    load the machine for each other as well (a robot's computer is busy), in a fraction of the
    time the cases take one after the other."""
    commands = {
        case: [*cli, *(argument.format(db=database, folder=folder) for argument in arguments)]
        for case, (arguments, _) in BAD_ARGUMENTS.items()
        if case in cases
    }
    with busy_cores():
        running = {
            case: subprocess.Popen(
                command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
            )
            for case, command in commands.items()
        }
        results = {}
        for case, process in running.items():
            stdout, stderr = process.communicate(timeout=300)
            results[case] = subprocess.CompletedProcess(
                commands[case], process.returncode, stdout, stderr
            )
    return results


def check_bad_argument(case: str, result: subprocess.CompletedProcess) -> None:
    """The command of ``case`` (``run_bad_arguments``): exit code 1, and one error line, the
    last, saying what is wrong."""
    _, expected = BAD_ARGUMENTS[case]
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert result.returncode == 1, result.stderr
    assert errors == [result.stderr.strip().splitlines()[-1]], result.stderr
    assert expected in errors[0], result.stderr
    assert "terminate called" not in result.stderr
