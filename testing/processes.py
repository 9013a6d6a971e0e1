"""Helpers of the tests and benchmarks that start servers and nodes as separate processes."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
from pathlib import Path


def free_port(host: str = "") -> int:
    """A TCP port nobody listens on now (on every interface unless ``host`` says)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def stop_group(process: subprocess.Popen, first: int = signal.SIGTERM, wait_s: float = 15) -> None:
    """Stop a process started with ``start_new_session=True`` and everything it started:
    ``first`` to its process group, SIGKILL if it is still there after ``wait_s``."""
    if process.poll() is not None:
        return
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, first)
    try:
        process.wait(wait_s)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(5)


def start_logged(command: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
    """Start ``command`` in a session of its own (``stop_group`` ends it and its children),
    stdout and stderr to ``log``; the process keeps the path as ``log_path``."""
    with open(log, "w") as handle:  # the child has its own copy of the descriptor
        process = subprocess.Popen(
            command,
            env=env,
            stdout=handle,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
    process.log_path = log  # type: ignore[attr-defined]
    return process
