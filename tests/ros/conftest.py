"""A real roscore on a free port, node processes, and a rospy node inside the test process.

Tests that need ROS skip when rospy or roscore is missing (and fail under CI=true, where
`.ci/run` installs them through scripts/setup_ros.sh).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import pytest
from ros_helpers import ROS_CLI
from testing.processes import free_port, start_logged, stop_group


def skip_or_fail(config, reason: str) -> None:
    """tests/conftest.py's ``skip_or_fail`` (found among the loaded conftest plugins, since
    the test folders are not packages and every conftest module is named ``conftest``)."""
    root = Path(__file__).resolve().parents[1] / "conftest.py"
    for plugin in config.pluginmanager.get_plugins():
        path = getattr(plugin, "__file__", None)
        if path and Path(path).resolve() == root:
            plugin.skip_or_fail(reason)
    raise RuntimeError(f"{root} is not loaded")


def _require_ros(config) -> None:
    from cloudvslam.errors import ConfigError

    try:
        # rospy and the message packages from Debian's folder, in front of ROS 2's wheels.
        from cloudvslam.ros import ros1  # noqa: F401
    except (ImportError, ConfigError) as error:
        skip_or_fail(config, f"rospy is not importable ({error}); run scripts/setup_ros.sh")
    if shutil.which("roscore") is None:
        skip_or_fail(config, "roscore is not installed; run scripts/setup_ros.sh")


@dataclass
class RosCore:
    uri: str
    env: dict[str, str]
    home: Path


@pytest.fixture
def ros_installed(request) -> None:
    """rospy and the ROS 1 tools are installed (skip, or fail under CI, otherwise)."""
    _require_ros(request.config)


@pytest.fixture(scope="session")
def roscore(request, tmp_path_factory) -> RosCore:
    """roscore on a free port; the test process's environment points at it for the session."""
    _require_ros(request.config)
    from cloudvslam.ros.ros1 import rosgraph

    home = tmp_path_factory.mktemp("ros_home")
    port = free_port()
    uri = f"http://127.0.0.1:{port}"
    env = dict(os.environ)
    env.pop("ROS_HOSTNAME", None)
    env.update(
        ROS_MASTER_URI=uri,
        ROS_IP="127.0.0.1",
        ROS_HOME=str(home),
        ROS_LOG_DIR=str(home / "log"),
        PYTHONUNBUFFERED="1",
    )
    log = open(home / "roscore.log", "w")  # noqa: SIM115 (closed after the core stops)
    process = subprocess.Popen(
        ["roscore", "-p", str(port)],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
    )
    saved = {name: os.environ.get(name) for name in ("ROS_MASTER_URI", "ROS_IP", "ROS_HOSTNAME")}
    try:
        give_up = time.monotonic() + 30
        while not rosgraph.masterapi.is_online(uri):
            if process.poll() is not None or time.monotonic() > give_up:
                raise RuntimeError(f"roscore did not start: {(home / 'roscore.log').read_text()}")
            time.sleep(0.1)
        os.environ.update(ROS_MASTER_URI=uri, ROS_IP="127.0.0.1")
        os.environ.pop("ROS_HOSTNAME", None)
        os.environ.setdefault("ROS_HOME", str(home))
        os.environ.setdefault("ROS_LOG_DIR", str(home / "log"))
        yield RosCore(uri, env, home)
    finally:
        with contextlib.suppress(Exception), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # rospy's notifyAll()
            from cloudvslam.ros.ros1 import rospy

            rospy.signal_shutdown("tests finished")
        stop_group(process)
        log.close()
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@pytest.fixture(scope="session")
def test_node(roscore):
    """A rospy node in the test process, for test publishers and subscribers."""
    from cloudvslam.ros.ros1 import rospy

    if not rospy.core.is_initialized():
        rospy.init_node("cloudvslam_test", anonymous=True, disable_signals=True)
    return rospy


@dataclass
class Nodes:
    """Node processes started by one test; all stopped (process groups) at its end."""

    roscore: RosCore
    logs: Path
    processes: list[subprocess.Popen] = field(default_factory=list)

    def start(
        self, name: str, *arguments: str, command: list[str] | None = None, env: dict | None = None
    ):
        process = start_logged(
            [*(command or ROS_CLI), *arguments], env or self.roscore.env, self.logs / f"{name}.log"
        )
        self.processes.append(process)
        return process

    def log(self, process) -> str:
        return process.log_path.read_text()

    def stop(self, process, first: int = signal.SIGTERM) -> None:
        stop_group(process, first)

    def stop_all(self) -> None:
        for process in reversed(self.processes):
            stop_group(process, signal.SIGTERM)


@pytest.fixture
def nodes(roscore, tmp_path):
    started = Nodes(roscore, tmp_path)
    yield started
    started.stop_all()


@pytest.fixture(scope="module")
def module_nodes(roscore, tmp_path_factory):
    """Node processes of a module's fixture, stopped after the module's tests."""
    started = Nodes(roscore, tmp_path_factory.mktemp("nodes"))
    yield started
    started.stop_all()
