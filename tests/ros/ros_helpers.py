"""Test-side ROS helpers: a collecting subscriber, waiting for subscribers to register, and
starting and stopping node processes."""

from __future__ import annotations

import sys
import threading
import time

# How the tests start the `cloudvslam ros` sub-app; works before and after it is mounted.
ROS_CLI = [sys.executable, "-m", "cloudvslam.ros.cli"]


class Collector:
    """Messages of one topic with their arrival times (``time.time()``)."""

    def __init__(self, rospy, topic: str, message_type: type, on_message=None) -> None:
        self.on_message = on_message  # called with the count and the message, in rospy's thread
        self.messages: list = []
        self.arrivals: list[float] = []
        self._condition = threading.Condition()
        self.subscriber = rospy.Subscriber(
            topic, message_type, self._on_message, queue_size=1000, buff_size=1 << 26
        )

    def _on_message(self, message) -> None:
        with self._condition:
            self.messages.append(message)
            self.arrivals.append(time.time())
            self._condition.notify_all()
        if self.on_message is not None:
            self.on_message(len(self.messages), message)

    def wait_for(self, predicate, timeout_s: float) -> bool:
        give_up = time.monotonic() + timeout_s
        with self._condition:
            while not predicate(self.messages):
                remaining = give_up - time.monotonic()
                if remaining <= 0:
                    return False
                self._condition.wait(remaining)
            return True

    def close(self) -> None:
        self.subscriber.unregister()


def wait_for_subscribers(topic: str, count: int, timeout_s: float = 60.0, process=None) -> None:
    """Wait until ``topic`` has ``count`` subscribers registered with the master."""
    from cloudvslam.ros.ros1 import rosgraph

    master = rosgraph.masterapi.Master("/cloudvslam_test_probe")
    give_up = time.monotonic() + timeout_s
    while time.monotonic() < give_up:
        _, subscribers, _ = master.getSystemState()
        for name, nodes in subscribers:
            if name == topic and len(nodes) >= count:
                return
        if process is not None and process.poll() is not None:
            raise AssertionError(
                f"node exited ({process.returncode}):\n{process.log_path.read_text()}"
            )
        time.sleep(0.1)
    raise AssertionError(f"{topic} did not get {count} subscribers within {timeout_s} s")
