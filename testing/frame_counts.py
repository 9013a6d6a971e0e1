"""The localizer node's last line, where every image went (``LocalizerNode.counts_line``), read
back and checked against what the player published and the statuses a subscriber received:
the ROS 1 and the ROS 2 suites check it alike."""

from __future__ import annotations

import re
from dataclasses import dataclass

COUNTS_LINE = re.compile(
    r"^(\d+) images sent: (\d+) received, (\d+) lost before this node; of those received "
    r"(\d+) localized \([^)]*\), (\d+) dropped while busy, (\d+) malformed$",
    re.M,
)


@dataclass(frozen=True)
class FrameCounts:
    sent: int
    received: int
    lost: int
    localized: int
    dropped: int
    malformed: int


def assert_every_frame_accounted(log: str, statuses: list[dict], played: int) -> FrameCounts:
    """The node's counts add up to ``played`` (each frame once: localized, dropped while busy,
    lost before the node, malformed), and the statuses say the same; return the counts."""
    found = COUNTS_LINE.search(log)
    assert found, log
    counts = FrameCounts(*map(int, found.groups()))
    assert (counts.sent, counts.received + counts.lost) == (played, played), counts
    assert counts.localized + counts.dropped + counts.malformed == counts.received, counts
    assert sum(status["status"] != "dropped" for status in statuses) == (
        counts.localized + counts.malformed
    )
    assert sum(status["status"] == "dropped" for status in statuses) == counts.dropped
    assert statuses[-1]["lost_total"] == counts.lost
    return counts
