"""ROS 2 (rclpy from the wheels) in separate processes: the nodes, and an independent rclpy
probe (``ros2_probe.py``) that subscribes and publishes like a user's node would.

The test process never imports rclpy: it may have imported ROS 1 already (tests/ros), and a
process is either. The ROS 2 Python is this one unless ``CLOUDVSLAM_ROS2_PYTHON`` names
another. Every session gets its own random ROS_DOMAIN_ID, so that runs do not hear each other;
nodes keep to loopback (cloudvslam's default profile). Tests skip without rclpy, and fail under
CI=true (`.ci/run` installs the wheels through scripts/setup.sh --test). The probes run with
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, as docs/ros2.md tells a user's own nodes to; the
cloudvslam nodes get the loopback profile by default (their environment sets no discovery
variable).
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from testing.processes import start_logged, stop_group

from cloudvslam.ros2 import DISCOVERY_VARIABLES

HERE = Path(__file__).resolve().parent


def skip_or_fail(config, reason: str) -> None:
    """tests/conftest.py's ``skip_or_fail`` (see tests/ros/conftest.py for why it is found
    among the plugins)."""
    root = HERE.parent / "conftest.py"
    for plugin in config.pluginmanager.get_plugins():
        path = getattr(plugin, "__file__", None)
        if path and Path(path).resolve() == root:
            plugin.skip_or_fail(reason)
    raise RuntimeError(f"{root} is not loaded")


@dataclass
class Ros2:
    python: str
    env: dict[str, str]
    domain: int

    @property
    def probe_env(self) -> dict[str, str]:
        return {**self.env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}

    @property
    def cli(self) -> list[str]:
        return [self.python, "-m", "cloudvslam.ros2.cli"]

    @property
    def probe(self) -> list[str]:
        return [self.python, str(HERE / "ros2_probe.py")]


@pytest.fixture(scope="session")
def ros2(request, tmp_path_factory) -> Ros2:
    python = os.environ.get("CLOUDVSLAM_ROS2_PYTHON", sys.executable)
    check = subprocess.run(
        [python, "-c", "import rclpy, sensor_msgs.msg, geometry_msgs.msg, nav_msgs.msg"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    if check.returncode != 0:
        skip_or_fail(
            request.config,
            f"rclpy is not importable ({check.stderr.strip().splitlines()[-1:]}); run "
            "scripts/setup_ros2.sh",
        )
    domain = random.Random(os.getpid() ^ time.time_ns()).randint(1, 100)
    env = {name: value for name, value in os.environ.items() if name not in DISCOVERY_VARIABLES}
    home = tmp_path_factory.mktemp("ros2_home")
    env.update(ROS_DOMAIN_ID=str(domain), ROS_LOG_DIR=str(home / "log"), PYTHONUNBUFFERED="1")
    return Ros2(python, env, domain)


@dataclass
class Nodes:
    """Processes started by one test (nodes and probes); all stopped at its end."""

    ros2: Ros2
    logs: Path
    processes: list[subprocess.Popen] = field(default_factory=list)

    def start(self, name: str, *arguments: str, probe: bool = False) -> subprocess.Popen:
        command = self.ros2.probe if probe else self.ros2.cli
        process = start_logged(
            [*command, *arguments],
            self.ros2.probe_env if probe else self.ros2.env,
            self.logs / f"{name}.log",
        )
        self.processes.append(process)
        return process

    def log(self, process) -> str:
        return process.log_path.read_text()

    def wait_for_line(self, process, text: str, timeout_s: float = 120) -> None:
        give_up = time.monotonic() + timeout_s
        while text not in self.log(process):
            if process.poll() is not None or time.monotonic() > give_up:
                raise AssertionError(f"no {text!r} from the process:\n{self.log(process)}")
            time.sleep(0.1)

    def stop(self, process, first: int = signal.SIGTERM) -> None:
        stop_group(process, first)

    def stop_all(self) -> None:
        for process in reversed(self.processes):
            stop_group(process)


@pytest.fixture
def nodes(ros2, tmp_path):
    started = Nodes(ros2, tmp_path)
    yield started
    started.stop_all()
