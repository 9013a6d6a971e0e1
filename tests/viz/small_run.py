"""The frames the viewer's tests localize in the small room, and their settings."""

from __future__ import annotations

from cloudvslam.datasets import FrameSelection

# A small first square (0.3 m) and frames 1.6 s apart: the first frame searches the whole
# database (no prior yet), the others their neighbourhood, which some expand.
SETTINGS = {"search": {"radius_m": 0.3}}


def frames_of(small_room_lap: int) -> FrameSelection:
    return FrameSelection(small_room_lap, small_room_lap + 80, 16)
