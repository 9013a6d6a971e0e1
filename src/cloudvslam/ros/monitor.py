"""Watching a localizer node from outside: latency from image to answer, drops, statuses.

The monitor subscribes to the image topic and to the node's status topic; the time from an
image's arrival here to the arrival of its status (matched by stamp) is the end-to-end
latency a robot sees, publish to answer, up to the image's transport to the monitor (about
3 ms for 640x480 on one machine).
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import rospy
from sensor_msgs.msg import CompressedImage, Image
from std_msgs.msg import String

from cloudvslam.ros.messages import nanoseconds


@dataclass
class MonitorSummary:
    """What a monitor saw.

    Attributes:
        images: Images seen on the image topic.
        statuses: Count of each status.
        dropped: Frames the node reported dropped (its ``dropped_total``, or the count of
            ``dropped`` statuses if larger).
        end_to_end_ms: Image arrival here -> status arrival, for answered frames.
        stamp_to_answer_ms: Image stamp -> status arrival: the end-to-end latency when the
            camera stamps with the current time (``ros play --stamp now``); meaningless for
            recorded stamps.
        node_latency_ms: The node's own ``latency_ms`` (arrival there -> pose published).
        partial, retries: Frames with a partial search; task re-sends.
    """

    images: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    end_to_end_ms: dict[str, float] = field(default_factory=dict)
    stamp_to_answer_ms: dict[str, float] = field(default_factory=dict)
    node_latency_ms: dict[str, float] = field(default_factory=dict)
    partial: int = 0
    retries: int = 0

    def to_dict(self) -> dict:
        return vars(self).copy()


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    array = np.array(values)
    return {
        "p50": float(np.median(array)),
        "p95": float(np.percentile(array, 95)),
        "max": float(array.max()),
        "mean": float(array.mean()),
        "count": len(values),
    }


class Monitor:
    """Collects image arrivals and statuses.

    Args:
        image_topic: The topic the node localizes (``/compressed`` ones too).
        status_topic: The node's ``~status`` topic.
    """

    def __init__(self, image_topic: str, status_topic: str) -> None:
        self._lock = threading.Lock()
        self._image_arrival: dict[int, float] = {}
        self._statuses: list[tuple[dict, float]] = []
        self.last_message = time.monotonic()
        image_type = CompressedImage if image_topic.endswith("/compressed") else Image
        self._subscribers = [
            rospy.Subscriber(
                image_topic, image_type, self._on_image, queue_size=100, buff_size=1 << 26
            ),
            rospy.Subscriber(status_topic, String, self._on_status, queue_size=1000),
        ]

    def _on_image(self, message) -> None:
        with self._lock:
            self._image_arrival[nanoseconds(message.header.stamp)] = time.perf_counter()
            self.last_message = time.monotonic()

    def _on_status(self, message: String) -> None:
        arrival, wall_ns = time.perf_counter(), time.time_ns()
        status = json.loads(message.data)
        status["_since_stamp_ms"] = (wall_ns - status["stamp_ns"]) / 1e6
        with self._lock:
            self._statuses.append((status, arrival))
            self.last_message = time.monotonic()

    @property
    def answered(self) -> int:
        with self._lock:
            return sum(status["status"] != "dropped" for status, _ in self._statuses)

    def summary(self) -> MonitorSummary:
        with self._lock:
            statuses = list(self._statuses)
            arrivals = dict(self._image_arrival)
        counts = Counter(status["status"] for status, _ in statuses)
        end_to_end, node_latency, since_stamp = [], [], []
        for status, arrival in statuses:
            if status["status"] in ("ok", "lost", "no_features"):
                if status["stamp_ns"] in arrivals:
                    end_to_end.append((arrival - arrivals[status["stamp_ns"]]) * 1e3)
                since_stamp.append(status["_since_stamp_ms"])
                if status.get("latency_ms") is not None:
                    node_latency.append(status["latency_ms"])
        reported = max((status.get("dropped_total", 0) for status, _ in statuses), default=0)
        return MonitorSummary(
            images=len(arrivals),
            statuses=dict(counts),
            dropped=max(reported, counts.get("dropped", 0)),
            end_to_end_ms=_percentiles(end_to_end),
            stamp_to_answer_ms=_percentiles(since_stamp),
            node_latency_ms=_percentiles(node_latency),
            partial=sum(bool(status.get("partial")) for status, _ in statuses),
            retries=sum(int(status.get("retries") or 0) for status, _ in statuses),
        )

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.unregister()
