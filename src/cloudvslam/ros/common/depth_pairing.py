"""Colour and depth images paired by stamp, in our own code (``message_filters`` has no
wheel), the same for ROS 1 and ROS 2.

The node layer's depth callback hands each depth message to ``DepthPairer.add`` (kept as it
came, a few of them: converting one costs a copy, which only a paired frame needs). When the
localizer's loop takes a colour frame, ``pair`` looks for the depth image whose stamp is
nearest the colour stamp within the slop, and waits for it until ``wait_s`` after the colour
image arrived: a camera driver may publish the depth image a little after the colour one. It
waits only while depth images come (one within ``ALIVE_S``) or, before the first one, for
the colour frames of the first ``ALIVE_S``: the first colour image may come before the first
depth image. A camera that sends no depth costs the wait of its first second's frames only. The
outcome says what the frame's status reports: paired, missing (none in time) or malformed.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from cloudvslam.errors import FrameError
from cloudvslam.images import depth_from_message

KEPT = 8  # depth messages kept: 0.27 s at 30 Hz
ALIVE_S = 1.0  # the depth stream is alive while its last image is this recent


class DepthOutcome(StrEnum):
    PAIRED = "paired"
    MISSING = "missing"
    MALFORMED = "malformed"
    NO_EXTRINSIC = "no_extrinsic"  # unregistered depth whose camera or extrinsic is unknown
    OFF = "off"  # no depth subscribed (colour only, or a pose that uses none)


@dataclass
class DepthPairing:
    outcome: DepthOutcome
    depth_m: np.ndarray | None = None
    note: str = ""  # why the frame has no depth, for its status
    frame_id: str = ""  # the depth image's header frame (unregistered depth: its camera's)


@dataclass
class _Depth:
    stamp_ns: int
    message: object


class DepthPairer:
    """Depth messages by stamp, paired with colour frames.

    Args:
        topic: The depth topic (for messages).
        slop_s: Largest stamp difference of a pair.
        wait_s: How long after a colour image's arrival its depth may come.
    """

    def __init__(self, topic: str, slop_s: float, wait_s: float) -> None:
        self.topic = topic
        self.slop_ns = round(slop_s * 1e9)
        self.wait_s = wait_s
        self.received = 0
        self._last_arrival = -float("inf")
        self._first_arrival: float | None = None  # the first colour frame's (a start's grace)
        self._depths: deque[_Depth] = deque(maxlen=KEPT)
        self._arrived = threading.Condition()

    def add(self, message: object, stamp_ns: int) -> None:
        """A depth message (node layer's thread)."""
        with self._arrived:
            self.received += 1
            self._last_arrival = time.perf_counter()
            self._depths.append(_Depth(int(stamp_ns), message))
            self._arrived.notify_all()

    def pair(
        self,
        stamp_ns: int,
        arrival: float,
        shape: tuple[int, int],
        size_of: str = "the colour image",
        hint: str = " (depth must be registered to colour)",
    ) -> DepthPairing:
        """The depth image, of ``shape`` (rows, columns: ``size_of``'s), of a colour frame
        stamped ``stamp_ns`` that arrived at ``arrival`` (``time.perf_counter``)."""
        with self._arrived:
            if self._first_arrival is None:
                self._first_arrival = arrival
            alive = time.perf_counter() - self._last_arrival < ALIVE_S or (
                self.received == 0 and arrival - self._first_arrival < ALIVE_S
            )
            give_up = arrival + self.wait_s if alive else arrival
            while (found := self._nearest(stamp_ns)) is None:
                remaining = give_up - time.perf_counter()
                if remaining <= 0:
                    return DepthPairing(DepthOutcome.MISSING, note=self._missing_note(stamp_ns))
                self._arrived.wait(remaining)
            # Depth images older than the pair can no longer pair a later frame.
            while self._depths and self._depths[0].stamp_ns <= found.stamp_ns:
                self._depths.popleft()
        source = f"{self.topic} stamp {found.stamp_ns}"
        try:
            depth = depth_from_message(found.message, source)
        except FrameError as error:
            return DepthPairing(DepthOutcome.MALFORMED, note=f"{error}; the RGB pose")
        if depth.shape != shape:
            rows, columns = depth.shape
            return DepthPairing(
                DepthOutcome.MALFORMED,
                note=f"{source}: depth is {columns}x{rows}, {size_of} {shape[1]}x{shape[0]}"
                f"{hint}; the RGB pose",
            )
        header = getattr(found.message, "header", None)
        frame_id = str(getattr(header, "frame_id", "") or "")
        return DepthPairing(DepthOutcome.PAIRED, depth, frame_id=frame_id)

    def _nearest(self, stamp_ns: int) -> _Depth | None:
        best = min(self._depths, key=lambda depth: abs(depth.stamp_ns - stamp_ns), default=None)
        if best is None or abs(best.stamp_ns - stamp_ns) > self.slop_ns:
            return None
        return best

    def _missing_note(self, stamp_ns: int) -> str:
        slop_ms, wait_ms = self.slop_ns / 1e6, self.wait_s * 1e3
        if not self._depths:
            seen = "none received yet" if self.received == 0 else "none kept"
        else:
            nearest = min(abs(depth.stamp_ns - stamp_ns) for depth in self._depths) / 1e6
            seen = f"the nearest {nearest:.1f} ms away"
        return (
            f"no depth on {self.topic} within {slop_ms:g} ms of the colour stamp after "
            f"{wait_ms:g} ms ({seen}); the RGB pose"
        )
