"""A robot's small per-frame entities (scalars, estimated pose and position) gathered over a
few frames and sent as columns, one call per entity for all of them: a Rerun call's fixed
cost (checking and converting its components in Python) is far more than that of the few
numbers one frame carries, so one call per entity and frame would be much of the logger's
time.

The frames are sent when ``COLUMNS_EVERY_S`` has passed since the first one waiting (the
viewer shows them that much later, at most), and at ``flush``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import LocalizationResult, Status
from cloudvslam.viz.recording import (
    FRAME_TIMELINE,
    LATENCY_SERIES,
    TIME_TIMELINE,
    EntityLayout,
    error_colours,
    packed_colours,
)

# The longest the per-frame scalars and poses wait before being sent: a send (7 entities) costs
# ~2.5 ms of the logger's CPU, ~0.25 ms a frame at 10 frames/s.
COLUMNS_EVERY_S = 1.0
POSITION_RADIUS_M = 0.03  # of this frame's estimate in 3D
PLANE_POSITION_RADIUS_M = 0.04  # and in the ground plane


@dataclass
class _Series:
    """One entity's rows waiting: the frame and capture time (ns) of each, and its values."""

    frames: list[int] = field(default_factory=list)
    times_ns: list[int] = field(default_factory=list)
    values: list[object] = field(default_factory=list)

    def add(self, result: LocalizationResult, value: object) -> None:
        self.frames.append(result.frame_index)
        self.times_ns.append(result.timestamp_ns)
        self.values.append(value)

    def indexes(self) -> list[rr.TimeColumn]:
        return [
            rr.TimeColumn(FRAME_TIMELINE, sequence=np.array(self.frames, np.int64)),
            rr.TimeColumn(TIME_TIMELINE, timestamp=np.array(self.times_ns, "datetime64[ns]")),
        ]


class FrameColumns:
    """Gathers one robot's scalars, poses and positions, frame by frame, and sends them as
    columns (see the module docstring).

    Args:
        stream: The recording.
        layout: The robot's entity paths.
        plane: The ground plane of the 2D positions.
    """

    def __init__(self, stream: rr.RecordingStream, layout: EntityLayout, plane: GroundPlane):
        self.stream = stream
        self.layout = layout
        self.plane = plane
        self._series: dict[str, _Series] = {}
        self._first_waiting: float | None = None

    def add_scalars(self, result: LocalizationResult, dropped: int) -> None:
        """Per-stage latency (ms; NaN where the frame has none, a gap in its series),
        inliers, rounds, and the frames dropped so far."""
        latency = [result.timings_ms.get(stage, float("nan")) for stage in LATENCY_SERIES]
        self._add(self.layout.metric("latency_ms"), result, latency)
        if result.status is not Status.DROPPED:
            self._add(self.layout.metric("inliers"), result, float(result.inliers))
            self._add(self.layout.metric("rounds"), result, float(result.rounds))
        self._add(self.layout.metric("dropped"), result, float(dropped))

    def add_estimate(self, result: LocalizationResult, error_m: float) -> None:
        """The estimated pose, and its position in 3D and in the ground plane, coloured by
        its error."""
        assert result.world_from_cam is not None  # only localized frames come here
        self._add(self.layout.camera, result, result.world_from_cam)
        position = np.append(result.world_from_cam[:3, 3], error_m)  # x, y, z, error (m)
        self._add(self.layout.position_3d, result, position)

    def send_if_due(self) -> None:
        """Send what is gathered once the first row has waited ``COLUMNS_EVERY_S``."""
        waiting = self._first_waiting
        if waiting is not None and time.perf_counter() - waiting >= COLUMNS_EVERY_S:
            self.flush()

    def flush(self) -> None:
        """Send every row waiting."""
        for entity, series in self._series.items():
            self._send(entity, series)
        self._series.clear()
        self._first_waiting = None

    def _add(self, entity: str, result: LocalizationResult, value: object) -> None:
        if self._first_waiting is None:
            self._first_waiting = time.perf_counter()
        self._series.setdefault(entity, _Series()).add(result, value)

    def _send(self, entity: str, series: _Series) -> None:
        indexes = series.indexes()
        if entity == self.layout.camera:
            poses = np.array(series.values, np.float64)
            columns = rr.Transform3D.columns(translation=poses[:, :3, 3], mat3x3=poses[:, :3, :3])
            self.stream.send_columns(entity, indexes=indexes, columns=columns)
            return
        if entity == self.layout.position_3d:
            self._send_positions(series, indexes)
            return
        scalars = np.array(series.values, np.float64)
        self.stream.send_columns(
            entity, indexes=indexes, columns=rr.Scalars.columns(scalars=scalars)
        )

    def _send_positions(self, series: _Series, indexes: list[rr.TimeColumn]) -> None:
        """The positions of ``series`` (x, y, z, error each) in 3D and in the plane."""
        rows = np.array(series.values, np.float64)
        xyz = rows[:, :3]
        colours = packed_colours(error_colours(rows[:, 3]))
        count = len(xyz)
        self.stream.send_columns(
            self.layout.position_3d,
            indexes=indexes,
            columns=rr.Points3D.columns(
                positions=xyz, colors=colours, radii=np.full(count, POSITION_RADIUS_M)
            ),
        )
        self.stream.send_columns(
            self.layout.position_2d,
            indexes=indexes,
            columns=rr.Points2D.columns(
                positions=self.plane.project(xyz),
                colors=colours,
                radii=np.full(count, PLANE_POSITION_RADIUS_M),
            ),
        )
