"""What crossed the wire from the master to the search workers, per frame."""

from __future__ import annotations

import pickle
from dataclasses import dataclass


def wire_bytes(value: object) -> int:
    """Bytes of ``value`` as Ray ships it: pickle protocol 5 with numpy buffers out of band."""
    buffers: list[pickle.PickleBuffer] = []
    inband = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    return len(inband) + sum(buffer.raw().nbytes for buffer in buffers)


@dataclass
class WireStats:
    """What the master sent the search workers.

    Attributes:
        frames: Frames whose query went to the cluster.
        query_bytes: Query features (keypoints and descriptors) sent, summed once per frame.
        last_frame: (index, stamp) of the last frame counted.
    """

    frames: int = 0
    query_bytes: int = 0
    last_frame: tuple[int, int] | None = None

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "query_features_bytes_per_frame": self.query_bytes / max(1, self.frames),
        }
