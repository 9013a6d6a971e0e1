"""A robot-class computer and its WiFi link, emulated on one machine (scripts/emulate_robot.sh):
the robot's CPU budget and counters (``robot``), and the packet-delay daemon (``delay``)."""

from cloudvslam.emulation.robot import (
    ROLES,
    SCRIPT,
    DirectionCounters,
    EmulationSettings,
    LinkCounters,
    RobotEmulation,
    Throttling,
)

__all__ = [
    "ROLES",
    "SCRIPT",
    "DirectionCounters",
    "EmulationSettings",
    "LinkCounters",
    "RobotEmulation",
    "Throttling",
]
