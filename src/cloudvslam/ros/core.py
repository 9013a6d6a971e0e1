"""``cloudvslam ros core``: a ROS 1 master that listens on loopback unless told otherwise.

``roscore`` starts the master and the ``rosout`` node; rosout (C++) listens on every interface
whatever ``ROS_IP`` says, and ROS 1 has no authentication. cloudvslam's nodes do not need
``/rosout`` (they log to their own files and stderr), so for a single-machine run this starts
the master alone (``rosmaster --core``) with ``ROS_IP`` set to the address asked for,
127.0.0.1 by default. For several machines give ``--host`` this machine's address on the
robots' network (docs/ros.md, "Several machines").
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import signal
import socket
import subprocess
from collections.abc import Callable

from cloudvslam.errors import ConfigError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 11311


def master_command(port: int) -> list[str]:
    """The command line of the master alone.

    Raises:
        ConfigError: If ``rosmaster`` is not installed or the port is out of range.
    """
    if not 1 <= port <= 65535:
        raise ConfigError(f"--port must be within 1..65535, got {port}")
    executable = shutil.which("rosmaster")
    if executable is None:
        raise ConfigError("rosmaster is not installed (scripts/setup_ros.sh installs ROS 1)")
    return [executable, "--core", "-p", str(port)]


def master_environment(host: str, environ: dict[str, str] | None = None) -> dict[str, str]:
    """The master's environment: ``ROS_IP`` is ``host``, no ``ROS_HOSTNAME`` (which wins).

    Raises:
        ConfigError: If ``host`` is not an IPv4 or IPv6 address.
    """
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(f"--host must be an IP address, got {host!r}") from None
    environment = dict(os.environ if environ is None else environ)
    environment.pop("ROS_HOSTNAME", None)
    environment["ROS_IP"] = host
    return environment


def check_port_free(host: str, port: int) -> None:
    """Raises ConfigError if ``host:port`` cannot be bound (rosmaster would hang, not exit)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as error:
            raise ConfigError(
                f"cannot listen on {host}:{port} ({error.strerror}); is a ROS master running "
                "there already? Choose another --port or --host"
            ) from None


def run_master(host: str, port: int, announce: Callable[[str], None]) -> int:
    """Run the master in the foreground until it exits or this process gets SIGINT/SIGTERM;
    return its exit code (0 when a signal stopped it).

    Raises:
        ConfigError: As ``master_command``, ``master_environment``, ``check_port_free``.
    """
    command, environment = master_command(port), master_environment(host)
    check_port_free(host, port)
    uri_host = f"[{host}]" if ":" in host else host
    announce(
        f"ROS master on {host}:{port} (rosmaster --core, no rosout); nodes of this run use\n"
        f"  export ROS_MASTER_URI=http://{uri_host}:{port}"
        + ("" if ipaddress.ip_address(host).is_loopback else " ROS_IP=<their address>")
    )
    process = subprocess.Popen(command, env=environment, stdin=subprocess.DEVNULL)

    def forward(signum: int, _frame: object) -> None:
        # SIGTERM: a master started in the background may ignore SIGINT (inherited SIG_IGN).
        process.send_signal(signal.SIGTERM)

    previous = {sig: signal.signal(sig, forward) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        code = process.wait()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0 if code in (0, -signal.SIGTERM) else code
