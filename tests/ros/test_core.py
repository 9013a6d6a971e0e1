"""`cloudvslam ros core`: a single-machine ROS 1 run (the master, a localizer with a search
worker over --backend ros) listens on loopback only, with no ROS_IP given to the nodes."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from ros_helpers import ROS_CLI
from testing.processes import free_port, start_logged, stop_group

from cloudvslam.errors import ConfigError
from cloudvslam.ros.core import check_port_free, master_command, master_environment


def _descendants(pid: int) -> list[int]:
    """``pid`` and every process below it (rosmaster runs under `ros core`)."""
    found, pending = [], [pid]
    while pending:
        current = pending.pop()
        found.append(current)
        children = Path(f"/proc/{current}/task/{current}/children")
        if children.is_file():
            pending += [int(child) for child in children.read_text().split()]
    return found


def _listening(pids: list[int]) -> dict[int, list[str]]:
    """The local addresses of the TCP sockets each process listens on (``ss -ltnp``)."""
    output = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    by_pid: dict[int, list[str]] = {pid: [] for pid in pids}
    for line in output.splitlines():
        for pid in re.findall(r"pid=(\d+),", line):
            if int(pid) in by_pid:
                by_pid[int(pid)].append(line.split()[3])
    return by_pid


def _wait_for(predicate, what: str, logs: list[Path], timeout_s: float = 120) -> None:
    give_up = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > give_up:
            raise AssertionError(f"no {what}:\n" + "\n".join(log.read_text() for log in logs))
        time.sleep(0.2)


def test_a_single_machine_run_listens_on_loopback_only(ros_installed, small_room_db, tmp_path):
    from cloudvslam.ros.ros1 import rosgraph

    port = free_port()
    env = {k: v for k, v in os.environ.items() if k not in ("ROS_IP", "ROS_HOSTNAME")}
    env.update(
        ROS_MASTER_URI=f"http://127.0.0.1:{port}",
        ROS_HOME=str(tmp_path / "ros_home"),
        PYTHONUNBUFFERED="1",
    )
    processes: list[tuple[str, subprocess.Popen, Path]] = []

    def start(name: str, *arguments: str) -> subprocess.Popen:
        log = tmp_path / f"{name}.log"
        process = start_logged([*ROS_CLI, *arguments], env, log)
        processes.append((name, process, log))
        return process

    try:
        core = start("core", "core", "--port", str(port))
        _wait_for(
            lambda: rosgraph.masterapi.is_online(env["ROS_MASTER_URI"]),
            "master",
            [tmp_path / "core.log"],
        )
        start("worker", "worker", "--id", "0", "--db", str(small_room_db))
        localizer = start(
            "localize",
            *("localize", "--db", str(small_room_db), "--out", str(tmp_path / "run")),
            *("--backend", "ros", "--workers", "1"),
        )
        logs = [log for _, _, log in processes]
        _wait_for(
            lambda: (
                re.search(r"^ready: backend ros \(1 workers? live\)", logs[2].read_text(), re.M)
                is not None
            ),
            "ready line",
            logs,
        )
        by_process = {name: _listening(_descendants(process.pid)) for name, process, _ in processes}
        addresses = {
            name: [address for found in by_pid.values() for address in found]
            for name, by_pid in by_process.items()
        }
        assert f"127.0.0.1:{port}" in addresses["core"], addresses
        assert addresses["worker"] and addresses["localize"], addresses  # the nodes' servers
        assert all(
            address.startswith("127.0.0.1:") for found in addresses.values() for address in found
        ), addresses
        assert localizer.poll() is None
    finally:
        for _, process, _ in reversed(processes):
            stop_group(process, signal.SIGTERM)
    assert core.returncode == 0, (tmp_path / "core.log").read_text()


def test_a_port_in_use_is_an_error_not_a_hung_master():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ConfigError, match=f"cannot listen on 127.0.0.1:{port}"):
            check_port_free("127.0.0.1", port)
    check_port_free("127.0.0.1", port)  # free again once the socket is closed


def test_the_master_needs_an_address_and_a_port_in_range():
    with pytest.raises(ConfigError, match="--host must be an IP address"):
        master_environment("robot.local")
    with pytest.raises(ConfigError, match=r"within 1\.\.65535"):
        master_command(70000)
    environment = master_environment("10.0.0.1", {"ROS_HOSTNAME": "robot", "PATH": "/bin"})
    assert environment == {"ROS_IP": "10.0.0.1", "PATH": "/bin"}
