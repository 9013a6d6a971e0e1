"""Watching a localizer node from outside, shared by ROS 1 and ROS 2: latency from image to
answer, drops, statuses.

The monitor subscribes to the image topic and to the node's status topic; the time from an
image's arrival here to the arrival of its status (matched by stamp) is the end-to-end
latency a robot sees, publish to answer, up to the image's transport to the monitor (about
3 ms for 640x480 on one machine). ``live_line`` is the one-line summary ``ros monitor`` prints
while it runs; ``MonitorSummary.text`` the summary at the end.
"""

from __future__ import annotations

import json
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from cloudvslam.evaluation import percentile_summary

_ANSWERED = ("ok", "lost", "no_features")
# Image stamp -> answer is a latency only when the stamps are this machine's clock (``play
# --stamp now``, a live camera): a median outside this window (ms) says they are not.
STAMP_CLOCK_WINDOW_MS = (-1_000.0, 3_600_000.0)


@dataclass
class MonitorSummary:
    """What a monitor saw.

    Attributes:
        images: Images seen on the image topic.
        statuses: Count of each status.
        dropped: Frames the node reported dropped while busy (its ``dropped_total``, or the
            count of ``dropped`` statuses if larger).
        lost: Frames the node reported lost before it (its ``lost_total``).
        end_to_end_ms: Image arrival here -> status arrival, for answered frames.
        stamp_to_answer_ms: Image stamp -> status arrival: the end-to-end latency when the
            camera stamps with the current time (``play --stamp now``); empty when the stamps
            are not this machine's clock (recorded stamps), which ``stamps_on_this_clock``
            says (None: no answered frame).
        node_latency_ms: The node's own ``latency_ms`` (arrival there -> pose published).
        node_processing_ms: The node's ``processing_ms`` (features, search and pose of a
            frame, without its wait in the node's slot).
        partial, retries: Frames with a partial search; task re-sends.
    """

    images: int = 0
    statuses: dict[str, int] = field(default_factory=dict)
    dropped: int = 0
    lost: int = 0
    end_to_end_ms: dict[str, float | None] = field(default_factory=dict)
    stamp_to_answer_ms: dict[str, float | None] = field(default_factory=dict)
    node_latency_ms: dict[str, float | None] = field(default_factory=dict)
    node_processing_ms: dict[str, float | None] = field(default_factory=dict)
    partial: int = 0
    retries: int = 0
    stamps_on_this_clock: bool | None = None

    def to_dict(self) -> dict:
        return vars(self).copy()

    def text(self) -> str:
        """The summary for people: counts, then the three latencies."""
        answered = sum(self.statuses.get(name, 0) for name in _ANSWERED)
        statuses = ", ".join(f"{name} {count}" for name, count in sorted(self.statuses.items()))
        lines = [
            f"images seen {self.images}; statuses {sum(self.statuses.values())} "
            f"({statuses or 'none'}); answered {answered}, dropped while busy "
            f"{self.dropped}, lost before the node {self.lost}, "
            f"partial {self.partial}, retries {self.retries}",
        ]
        for title, values in (
            ("image here -> answer here", self.end_to_end_ms),
            ("image stamp -> answer here", self.stamp_to_answer_ms),
            ("in the node", self.node_latency_ms),
            ("processing in the node", self.node_processing_ms),
        ):
            lines.append(f"  {title:28s} {_percentile_text(values)}")
        if self.stamps_on_this_clock is False:
            lines[2] += " (the image stamps are not this machine's clock; play --stamp now)"
        return "\n".join(lines)


def _percentile_text(values: dict[str, float | None]) -> str:
    if not values.get("count"):
        return "-"
    return (
        f"p50 {values['p50']:.1f} ms, p95 {values['p95']:.1f} ms, max {values['max']:.1f} ms "
        f"({values['count']} frames)"
    )


class Monitor:
    """Collects image arrivals and statuses (the node layer subscribes and calls ``on_*``)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._image_arrival: dict[int, float] = {}
        self._statuses: list[tuple[dict, float]] = []
        self.last_message = time.monotonic()

    def on_image(self, stamp_ns: int) -> None:
        with self._lock:
            self._image_arrival[stamp_ns] = time.perf_counter()
            self.last_message = time.monotonic()

    def on_status(self, text: str) -> None:
        arrival, wall_ns = time.perf_counter(), time.time_ns()
        try:
            status = json.loads(text)
            status["_since_stamp_ms"] = (wall_ns - int(status["stamp_ns"])) / 1e6
        except (ValueError, KeyError, TypeError):
            return  # not a localizer's status
        with self._lock:
            self._statuses.append((status, arrival))
            self.last_message = time.monotonic()

    @property
    def answered(self) -> int:
        with self._lock:
            return sum(status["status"] != "dropped" for status, _ in self._statuses)

    @property
    def count(self) -> int:
        with self._lock:
            return len(self._statuses)

    def summary(self) -> MonitorSummary:
        with self._lock:
            statuses = list(self._statuses)
            arrivals = dict(self._image_arrival)
        counts = Counter(status["status"] for status, _ in statuses)
        end_to_end, node_latency, since_stamp, processing = [], [], [], []
        for status, arrival in statuses:
            if status["status"] in _ANSWERED:
                if status["stamp_ns"] in arrivals:
                    end_to_end.append((arrival - arrivals[status["stamp_ns"]]) * 1e3)
                since_stamp.append(status["_since_stamp_ms"])
                if status.get("latency_ms") is not None:
                    node_latency.append(status["latency_ms"])
                if status.get("processing_ms") is not None:
                    processing.append(status["processing_ms"])
        reported = max((status.get("dropped_total", 0) for status, _ in statuses), default=0)
        lost = max((status.get("lost_total") or 0 for status, _ in statuses), default=0)
        on_this_clock = (
            STAMP_CLOCK_WINDOW_MS[0] <= float(np.median(since_stamp)) <= STAMP_CLOCK_WINDOW_MS[1]
            if since_stamp
            else None
        )
        return MonitorSummary(
            images=len(arrivals),
            statuses=dict(counts),
            dropped=max(reported, counts.get("dropped", 0)),
            lost=lost,
            end_to_end_ms=percentile_summary(end_to_end),
            stamp_to_answer_ms=percentile_summary(since_stamp if on_this_clock else []),
            node_latency_ms=percentile_summary(node_latency),
            node_processing_ms=percentile_summary(processing),
            partial=sum(bool(status.get("partial")) for status, _ in statuses),
            retries=sum(int(status.get("retries") or 0) for status, _ in statuses),
            stamps_on_this_clock=on_this_clock,
        )

    def live_line(self) -> str:
        """One line for people, printed while the monitor runs."""
        summary = self.summary()
        answered = sum(summary.statuses.get(name, 0) for name in _ANSWERED)
        ok = summary.statuses.get("ok", 0)
        latency = (
            summary.end_to_end_ms if summary.end_to_end_ms.get("count") else summary.node_latency_ms
        )
        latency_text = (
            f"latency p50 {latency['p50']:.1f} ms p95 {latency['p95']:.1f} ms"
            if latency.get("count")
            else ""
        )
        return (
            f"{summary.images} images, {answered} answered ({ok} ok, "
            f"{summary.statuses.get('lost', 0)} lost, {summary.statuses.get('error', 0)} "
            f"errors), {summary.dropped} dropped" + (f", {latency_text}" if latency_text else "")
        )
