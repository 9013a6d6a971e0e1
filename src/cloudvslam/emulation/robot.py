"""A robot-class computer and its WiFi link, emulated on one machine for benchmarks and tests.

A thin typed layer over ``scripts/emulate_robot.sh`` (which needs root and cgroup v1): the
robot's CPU budget is a cpu cgroup with a cfs quota, its link to the cloud a veth pair between
two network namespaces, shaped both ways. The script holds the mechanism; this module starts
and stops it, builds the command lines that run a program as the robot, its camera or the cloud,
and reads the counters the benchmarks report::

    with RobotEmulation(EmulationSettings(budget=0.25)) as emulation:
        subprocess.run(emulation.command("robot", ["cloudvslam", "localize", ...]), check=True)
        robot_cpu_seconds = emulation.robot_cpu_seconds()
        throttling, link = emulation.throttling(), emulation.link_counters()

Programs of the three roles share files, /tmp, /dev/shm and Unix sockets; only the network
is apart. A robot program reaches a cloud server at :attr:`RobotEmulation.cloud_address`.

On a kernel without ``sch_netem`` the script delays packets with ``delay.PacketDelayer``, run in
each namespace as ``python -m cloudvslam.emulation delay``.
"""

from __future__ import annotations

import json
import logging
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from cloudvslam.errors import BackendError, ConfigError

logger = logging.getLogger(__name__)

SCRIPT = Path(__file__).resolve().parents[3] / "scripts" / "emulate_robot.sh"
ROLES = ("robot", "camera", "cloud")


@dataclass(frozen=True)
class EmulationSettings:
    """What the emulated robot has: the defaults are the script's (a small robot on WiFi).

    Attributes:
        budget: CPU share of ONE core the robot gets (0.25 = a quarter core; > 1 allowed).
        rate: link rate each way, in tc units ("30mbit").
        delay: one-way delay in tc units ("3ms"); the round trip is about twice this.
        jitter: one-way jitter, uniform +- this ("1ms"); at most ``delay``.
        loss: random loss each way ("0.1%").
        subnet: the link's IPv4 network; the cloud end is its first host, the robot the second.
        prefix: names the namespaces (``<prefix>-robot``, ``<prefix>-cloud``) and the cgroup
            (``cloudvslam-robot``, or ``cloudvslam-robot-<prefix>`` for another prefix), so
            that two emulations can coexist.
        shaper: "netem", "nfqueue" (tbf + iptables + :class:`PacketDelayer`) or "auto"
            (netem when the kernel has it).
    """

    budget: float = 0.25
    rate: str = "30mbit"
    delay: str = "3ms"
    jitter: str = "1ms"
    loss: str = "0.1%"
    subnet: str = "10.77.0.0/24"
    prefix: str = "cvs"
    shaper: str = "auto"

    def up_arguments(self) -> list[str]:
        """The options of ``emulate_robot.sh up`` for these settings."""
        return [
            *("--budget", f"{self.budget:g}"),
            *("--rate", self.rate),
            *("--delay", self.delay),
            *("--jitter", self.jitter),
            *("--loss", self.loss),
            *("--subnet", self.subnet),
            *("--prefix", self.prefix),
            *("--shaper", self.shaper),
        ]


@dataclass(frozen=True)
class Throttling:
    """The robot cgroup's cpu.stat: how often the budget ran out.

    Attributes:
        periods: cfs periods (100 ms each) in which the robot wanted CPU.
        throttled_periods: periods in which it used its whole quota and had to wait.
        throttled_ns: total time it spent waiting, in nanoseconds.
    """

    periods: int
    throttled_periods: int
    throttled_ns: int


@dataclass(frozen=True)
class DirectionCounters:
    """What crossed the link one way, from the veth counters and the shaper's drop counters.

    Attributes:
        bytes: bytes the sending end transmitted (after shaping; Ethernet frames).
        packets: packets the sending end transmitted.
        received_bytes: bytes the receiving end got.
        received_packets: packets the receiving end got.
        dropped: packets the shaper dropped (random loss and full queues).
    """

    bytes: int
    packets: int
    received_bytes: int
    received_packets: int
    dropped: int


@dataclass(frozen=True)
class LinkCounters:
    """Both directions of the emulated link."""

    robot_to_cloud: DirectionCounters
    cloud_to_robot: DirectionCounters


class RobotEmulation:
    """One emulated robot and link, brought up and down with ``emulate_robot.sh``.

    A context manager: ``with RobotEmulation(...) as emulation:`` brings it up and always
    brings it down (which also stops every process still running in it).

    Args:
        settings: budget, link and names; ``EmulationSettings()`` by default.
        script: path of ``emulate_robot.sh``.
    """

    def __init__(self, settings: EmulationSettings | None = None, script: Path = SCRIPT) -> None:
        self.settings = settings or EmulationSettings()
        self.script = Path(script)
        self._status: dict[str, Any] | None = None

    def __enter__(self) -> RobotEmulation:
        self.up()
        return self

    def __exit__(
        self,
        exception_type: type[BaseException] | None,
        exception: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.down()

    def up(self) -> dict[str, Any]:
        """Creates (or updates) the emulation; a failed ``up`` leaves nothing behind.

        Returns:
            The status (see :meth:`status`).

        Raises:
            ConfigError: a setting the script rejects (its message says which).
            BackendError: the script cannot run or fails (not root, no cgroup v1, a tool).
        """
        if not self.settings.budget > 0:
            raise ConfigError(
                f"the robot's CPU budget must be > 0 cores, not {self.settings.budget}"
            )
        self._status = None
        self._run_script("up", *self.settings.up_arguments())
        return self._up_status()

    def down(self) -> None:
        """Stops what runs in the emulation and removes it; safe when it is not up."""
        self._status = None
        self._run_script("down", "--prefix", self.settings.prefix)

    def status(self) -> dict[str, Any]:
        """The script's ``status`` JSON: ``up``, ``cpu``, ``link``, ``robot``, ``cloud``,
        ``robot_to_cloud`` and ``cloud_to_robot`` (see ``emulate_robot.sh --help``)."""
        output = self._run_script("status", "--prefix", self.settings.prefix)
        try:
            return json.loads(output)
        except json.JSONDecodeError as error:
            raise BackendError(
                f"{self.script} status printed no JSON ({error}): {output}"
            ) from None

    def command(self, role: str, argv: Sequence[str]) -> list[str]:
        """The command line that runs ``argv`` as ``role`` in the emulation.

        Args:
            role: "robot" (robot namespace, charged to the CPU budget), "camera" (robot
                namespace, not charged) or "cloud" (cloud namespace).
            argv: the program and its arguments.

        Returns:
            ``argv`` behind the script's ``run`` prefix; the environment passes through and
            the exit code is the program's.

        Raises:
            ConfigError: an unknown role or an empty ``argv``.
        """
        if role not in ROLES:
            raise ConfigError(f"the role must be one of {', '.join(ROLES)}, not {role!r}")
        if not argv:
            raise ConfigError("no command to run in the emulation")
        return [str(self.script), "run", "--prefix", self.settings.prefix, role, "--", *argv]

    @property
    def robot_address(self) -> str:
        """The robot end's IPv4 address (10.77.0.2 by default)."""
        return self._up_status()["robot"]["address"]

    @property
    def cloud_address(self) -> str:
        """The cloud end's IPv4 address (10.77.0.1 by default): where robot programs connect."""
        return self._up_status()["cloud"]["address"]

    @property
    def cgroup(self) -> str:
        """The robot cgroup's name in the cpu and cpuacct hierarchies."""
        return self._up_status()["cpu"]["cgroup"]

    def robot_cpu_seconds(self) -> float:
        """CPU time the robot's processes used since ``up`` (cpuacct.usage), in seconds."""
        path = Path(self._up_status()["cpu"]["cpuacct_path"]) / "cpuacct.usage"
        return int(_read_cgroup_file(path)) / 1e9

    def throttling(self) -> Throttling:
        """How often the robot ran out of budget since ``up`` (the cgroup's cpu.stat)."""
        path = Path(self._up_status()["cpu"]["cpu_path"]) / "cpu.stat"
        fields = dict(line.split()[:2] for line in _read_cgroup_file(path).splitlines() if line)
        return Throttling(
            periods=int(fields.get("nr_periods", 0)),
            throttled_periods=int(fields.get("nr_throttled", 0)),
            throttled_ns=int(fields.get("throttled_time", 0)),
        )

    def link_counters(self) -> LinkCounters:
        """Bytes, packets and drops each way since ``up`` (the counters of both veth ends)."""
        status = self.status()
        if not status.get("up"):
            raise BackendError(f"emulation {self.settings.prefix!r} is not up")
        return LinkCounters(
            robot_to_cloud=_direction(status["robot_to_cloud"]),
            cloud_to_robot=_direction(status["cloud_to_robot"]),
        )

    def _up_status(self) -> dict[str, Any]:
        if self._status is None:
            status = self.status()
            if not status.get("up"):
                raise BackendError(
                    f"emulation {self.settings.prefix!r} is not up; call up() or use `with`"
                )
            self._status = status
        return self._status

    def _run_script(self, *arguments: str) -> str:
        if not self.script.is_file():
            raise BackendError(f"the emulation script {self.script} does not exist")
        try:
            completed = subprocess.run(
                ["bash", str(self.script), *arguments],
                capture_output=True,
                text=True,
                stdin=subprocess.DEVNULL,
                check=False,
            )
        except OSError as error:
            raise BackendError(f"cannot run {self.script}: {error}") from None
        if completed.returncode == 0:
            return completed.stdout
        message = (completed.stderr.strip().splitlines() or ["no message"])[0]
        if completed.returncode == 2:
            raise ConfigError(message)
        raise BackendError(f"{self.script.name} {arguments[0]} failed: {message}")


def _direction(counters: dict[str, int]) -> DirectionCounters:
    return DirectionCounters(
        bytes=counters["bytes"],
        packets=counters["packets"],
        received_bytes=counters["received_bytes"],
        received_packets=counters["received_packets"],
        dropped=counters["qdisc_drops"] + counters["loss_drops"],
    )


def _read_cgroup_file(path: Path) -> str:
    try:
        return path.read_text()
    except OSError as error:
        raise BackendError(f"cannot read {path}: {error}") from None
