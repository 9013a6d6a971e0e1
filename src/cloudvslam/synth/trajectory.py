"""A walking camera path along a scene's route, several laps, each later lap slightly offset.

The route's corners are rounded, the camera walks it at constant speed at about head height,
looking along the walking direction (the heading of a chord 0.8 m long, so it turns early and
smoothly) with a gentle seeded wobble in yaw, pitch, roll and height. The second lap (and the
fourth, ...) runs 0.15 m to the left, 3 cm higher and turned 3 degrees to the left, the third
(fifth, ...) as much the other way, so that query frames never repeat a database frame exactly.
The sideways offset and the turn can be set (``walk(lateral_m=..., yaw_deg=...)``: a query lap
far from the mapping lap, for viewpoint-change benchmarks). Offsets blend in over the first 15 %
of a lap, so the path stays smooth.

World axes as in ``scene.py`` (z up); camera axes OpenCV (x right, y down, z forward).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WALKING_SPEED_MPS = 0.5
CAMERA_HEIGHT_M = 1.35
PITCH_DEG = -6.0  # looking slightly down, as a hand-held or robot camera does
HEADING_CHORD_M = 0.4  # half length of the chord that gives the heading
# (lateral m, height m, yaw degrees) of the second lap; the third uses the negative, and so on.
# Lateral and yaw are the defaults of ``walk``'s ``lateral_m`` and ``yaw_deg`` (positive: to the
# left, turned to the left); the height offset is fixed.
LAP_OFFSET = (0.15, 0.03, 3.0)
OFFSET_BLEND = 0.15  # fraction of a lap over which the offset changes
ROUTE_SPACING_M = 0.02
# Random stream of the trajectory, apart from the surfaces' streams 0, 1, 2, ...
TRAJECTORY_STREAM = 2_000_003


@dataclass(frozen=True)
class Trajectory:
    """Camera poses at regular times.

    Attributes:
        timestamps_ns: (N,) int64 capture times.
        world_from_cam: (N, 4, 4) float64 poses.
        lap_start_indices: Index of the first frame of each lap.
        lap_seconds: Duration of one lap.
        lap_length_m: Length of the (rounded) route, one lap.
    """

    timestamps_ns: np.ndarray
    world_from_cam: np.ndarray
    lap_start_indices: tuple[int, ...]
    lap_seconds: float
    lap_length_m: float

    def __len__(self) -> int:
        return len(self.timestamps_ns)

    @property
    def path_length_m(self) -> float:
        """Length of the camera path over all laps, offsets and wobble included."""
        steps = np.diff(self.world_from_cam[:, :3, 3], axis=0)
        return float(np.linalg.norm(steps, axis=1).sum())


def round_route(route_xy: np.ndarray, corner_radius_m: float) -> np.ndarray:
    """Dense (M, 2) points of a closed route with rounded corners, last point = first point.

    Each corner is replaced by a quadratic Bezier curve from ``corner_radius_m`` before it to
    as far after it (less on short sides), which is tangent to both sides.
    """
    corners = np.asarray(route_xy, np.float64)
    count = len(corners)
    arcs = []
    for i in range(count):
        previous, corner, following = corners[i - 1], corners[i], corners[(i + 1) % count]
        incoming, outgoing = corner - previous, following - corner
        incoming_m, outgoing_m = float(np.linalg.norm(incoming)), float(np.linalg.norm(outgoing))
        radius = min(corner_radius_m, incoming_m / 2, outgoing_m / 2)
        start = corner - radius * incoming / np.linalg.norm(incoming)
        end = corner + radius * outgoing / np.linalg.norm(outgoing)
        tau = np.linspace(0.0, 1.0, max(8, math.ceil(2 * radius / ROUTE_SPACING_M)))[:, None]
        arcs.append((1 - tau) ** 2 * start + 2 * tau * (1 - tau) * corner + tau**2 * end)
    pieces = [arcs[0][-1:]]
    for i in range(1, count + 1):
        arc = arcs[i % count]
        start, end = pieces[-1][-1], arc[0]
        steps = max(1, math.ceil(np.linalg.norm(end - start) / ROUTE_SPACING_M))
        pieces.append(start + np.linspace(0, 1, steps + 1)[1:, None] * (end - start))
        pieces.append(arc[1:])
    return np.concatenate(pieces)


def walk(
    route_xy: np.ndarray,
    corner_radius_m: float,
    *,
    seed: int,
    laps: int = 2,
    fps: float = 30.0,
    lap_seconds: float | None = None,
    start_ns: int = 0,
    lateral_m: float = LAP_OFFSET[0],
    yaw_deg: float = LAP_OFFSET[2],
) -> Trajectory:
    """Poses of a camera walking ``laps`` times around a closed route.

    Args:
        route_xy: (K, 2) corners of the closed route in walking order, metres.
        corner_radius_m: Rounding of the corners.
        seed: Seed of the wobble.
        laps: Number of laps.
        fps: Frame rate.
        lap_seconds: Duration of a lap; None walks at 0.5 m/s.
        start_ns: Timestamp of the first frame.
        lateral_m: Sideways offset of the second lap from the first, metres (positive: to the
            left of the walking direction); later laps alternate its sign.
        yaw_deg: Turn of the second lap, degrees (positive: to the left); later laps
            alternate its sign.
    """
    points = round_route(route_xy, corner_radius_m)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    lap_length = float(arc[-1])
    if lap_seconds is None:
        lap_seconds = lap_length / WALKING_SPEED_MPS
    count = max(1, round(laps * lap_seconds * fps))
    times = np.arange(count) / fps
    lap = np.minimum(np.floor(times / lap_seconds), laps - 1).astype(int)
    travelled = times / lap_seconds * lap_length

    def position(s: np.ndarray) -> np.ndarray:
        s = np.mod(s, lap_length)
        return np.stack([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])], 1)

    centre = position(travelled)
    chord = position(travelled + HEADING_CHORD_M) - position(travelled - HEADING_CHORD_M)
    tangent = chord / np.linalg.norm(chord, axis=1, keepdims=True)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)

    offsets = (lateral_m, LAP_OFFSET[1], yaw_deg)
    lateral, height, yaw_offset = _lap_offsets(times / lap_seconds, lap, offsets)
    rng = np.random.default_rng([seed, TRAJECTORY_STREAM])
    xy = centre + lateral[:, None] * left
    z = CAMERA_HEIGHT_M + height + _wobble(rng, times, (0.01,), (1.6, 1.9))
    yaw = np.arctan2(tangent[:, 1], tangent[:, 0]) + np.radians(
        yaw_offset + _wobble(rng, times, (2.5, 1.5), (0.06, 0.35))
    )
    pitch = np.radians(PITCH_DEG + _wobble(rng, times, (1.5, 0.8), (0.05, 0.3)))
    roll = np.radians(_wobble(rng, times, (0.8,), (0.05, 0.2)))

    poses = np.zeros((count, 4, 4))
    poses[:, :3, :3] = _rotations(yaw, pitch, roll)
    poses[:, :3, 3] = np.column_stack([xy, z])
    poses[:, 3, 3] = 1.0
    stamps = np.array([start_ns + round(i * 1e9 / fps) for i in range(count)], dtype=np.int64)
    starts = tuple(min(count - 1, math.ceil(k * lap_seconds * fps - 1e-9)) for k in range(laps))
    return Trajectory(stamps, poses, starts, float(lap_seconds), lap_length)


def _lap_offsets(
    laps_done: np.ndarray, lap: np.ndarray, offsets: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lateral m, height m, yaw degrees) per frame: ``offsets`` times the lap's sign,
    blended in at the start of each lap."""
    sign = np.where(lap == 0, 0.0, np.where(lap % 2 == 1, 1.0, -1.0))
    previous_sign = np.where(lap <= 1, 0.0, np.where(lap % 2 == 1, -1.0, 1.0))
    blend = np.clip((laps_done - lap) / OFFSET_BLEND, 0.0, 1.0)
    blend = blend * blend * (3 - 2 * blend)  # smoothstep: no jerk at either end
    factor = previous_sign + (sign - previous_sign) * blend
    lateral, height, yaw = (value * factor for value in offsets)
    return lateral, height, yaw


def _wobble(
    rng: np.random.Generator,
    times: np.ndarray,
    amplitudes: tuple[float, ...],
    frequency_range: tuple[float, float],
) -> np.ndarray:
    """A sum of sines with seeded frequencies and phases, one per amplitude."""
    total = np.zeros_like(times)
    for amplitude in amplitudes:
        frequency = rng.uniform(*frequency_range)
        phase = rng.uniform(0, 2 * np.pi)
        total += amplitude * np.sin(2 * np.pi * frequency * times + phase)
    return total


def _rotations(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(N, 3, 3) world_from_cam rotations; yaw from +x towards +y, pitch up, roll clockwise."""
    forward = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], 1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], 1)
    down = np.cross(forward, right)
    cos, sin = np.cos(roll)[:, None], np.sin(roll)[:, None]
    right, down = cos * right + sin * down, cos * down - sin * right
    return np.stack([right, down, forward], axis=2)
