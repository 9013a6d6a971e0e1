"""Scenes of textured rectangles, and the builders of the room, corridor and building scenes.

World axes: metres, x and y horizontal, z up (gravity is -z), the floor at z = 0. The walking
route of every scene is horizontal, so the camera path spans the x-y plane.

A rectangle is one-sided and shows its texture like an image on a screen: seen from its
visible side, texture columns run along ``axis_u`` (to the right) and rows along ``axis_v``
(down), so the visible side is the one its normal ``axis_v x axis_u`` points to. Walls face into
the room, boxes face out, and text on walls is upright and not mirrored.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from cloudvslam.synth.textures import Texture

CEILING_HEIGHT_M = 2.6
CELL_M = 2.0  # grid cell of the corridor and building scenes = corridor width
BUILDING_BLOCK_CELLS = 10  # a building corridor row: 20 m
BUILDING_ROW_SPACING_CELLS = 3  # corridor rows 6 m apart: a 4 m solid block between


@dataclass(frozen=True, eq=False)
class Rectangle:
    """A textured rectangle ``origin + a * axis_u + b * axis_v``, 0 <= a < size_u, 0 <= b < size_v.

    Attributes:
        origin: (3,) corner in world coordinates, metres.
        axis_u, axis_v: (3,) orthogonal unit vectors along the sides.
        size_u, size_v: Side lengths in metres.
        texture: Its texture, stretched over the whole rectangle.
    """

    origin: np.ndarray
    axis_u: np.ndarray
    axis_v: np.ndarray
    size_u: float
    size_v: float
    texture: Texture

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal of the visible side."""
        return np.cross(self.axis_v, self.axis_u)


@dataclass(frozen=True, eq=False)
class Scene:
    """Textured rectangles and the route a camera walks among them.

    Attributes:
        name: The builder's name ("room", ...).
        rectangles: The surfaces.
        route_xy: (K, 2) corners of the closed walking route (x, y in metres), in walking order.
        corner_radius_m: How far before a corner the route starts to turn.
        default_lap_seconds: The time of one lap unless set; None = walk at 0.5 m/s.
    """

    name: str
    rectangles: tuple[Rectangle, ...]
    route_xy: np.ndarray
    corner_radius_m: float
    default_lap_seconds: float | None = None

    @cached_property
    def arrays(self) -> SceneArrays:
        return SceneArrays.of(self.rectangles)

    def candidates(self, position: np.ndarray, forward: np.ndarray, far_m: float) -> np.ndarray:
        """Indices of rectangles that may be visible from ``position`` looking along ``forward``.

        Keeps rectangles whose visible side faces the camera, that come within ``far_m`` and
        that have a corner in front of the camera.
        """
        arrays = self.arrays
        distance = np.linalg.norm(arrays.centres - position, axis=1) - arrays.radii
        near = np.flatnonzero(distance < far_m)
        facing = np.einsum("ij,ij->i", position - arrays.origins[near], arrays.normals[near]) > 0
        near = near[facing]
        ahead = (arrays.corners[near] - position) @ forward
        return near[ahead.max(axis=1) > 0]


@dataclass(frozen=True)
class SceneArrays:
    """The rectangles of a scene as arrays, for culling many at once."""

    origins: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)
    corners: np.ndarray  # (N, 4, 3) in order origin, +u, +u+v, +v
    centres: np.ndarray  # (N, 3)
    radii: np.ndarray  # (N,) half diagonals

    @classmethod
    def of(cls, rectangles: tuple[Rectangle, ...]) -> SceneArrays:
        origins = np.array([r.origin for r in rectangles]).reshape(-1, 3)
        side_u = np.array([r.axis_u * r.size_u for r in rectangles]).reshape(-1, 3)
        side_v = np.array([r.axis_v * r.size_v for r in rectangles]).reshape(-1, 3)
        corners = np.stack(
            [origins, origins + side_u, origins + side_u + side_v, origins + side_v], 1
        )
        normals = np.cross(side_v, side_u)
        return cls(
            origins=origins,
            normals=normals / np.linalg.norm(normals, axis=1)[:, None],
            corners=corners,
            centres=origins + (side_u + side_v) / 2,
            radii=np.linalg.norm(side_u + side_v, axis=1) / 2,
        )


class _SceneBuilder:
    """Collects rectangles, giving each the next random stream of the scene's seed."""

    def __init__(self, seed: int, pixels_per_metre: float) -> None:
        self.seed = seed
        self.pixels_per_metre = pixels_per_metre
        self.rectangles: list[Rectangle] = []

    def add(self, origin, axis_u, axis_v, size_u: float, size_v: float) -> None:
        texture = Texture.for_surface(
            self.seed, len(self.rectangles), size_u, size_v, self.pixels_per_metre
        )
        self.rectangles.append(
            Rectangle(
                np.asarray(origin, np.float64),
                np.asarray(axis_u, np.float64),
                np.asarray(axis_v, np.float64),
                float(size_u),
                float(size_v),
                texture,
            )
        )

    def wall(self, start_xy, end_xy, bottom: float, top: float) -> None:
        """A vertical wall from ``start_xy`` to ``end_xy``, seen from the left of that direction."""
        start, end = np.asarray(start_xy, np.float64), np.asarray(end_xy, np.float64)
        length = float(np.linalg.norm(end - start))
        # Facing it, ``end`` is on the viewer's left: the texture runs from ``end`` to ``start``.
        right = (start - end) / length
        origin = (end[0], end[1], top)
        self.add(origin, (right[0], right[1], 0.0), (0.0, 0.0, -1.0), length, top - bottom)

    def floor(self, x0: float, y0: float, x1: float, y1: float, z: float) -> None:
        """A horizontal rectangle seen from above."""
        self.add((x0, y1, z), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), x1 - x0, y1 - y0)

    def ceiling(self, x0: float, y0: float, x1: float, y1: float, z: float) -> None:
        """A horizontal rectangle seen from below."""
        self.add((x0, y0, z), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), x1 - x0, y1 - y0)

    def box(self, x0: float, y0: float, x1: float, y1: float, top: float) -> None:
        """A box standing on the floor, seen from outside (a pillar if it reaches the ceiling)."""
        # Clockwise around the footprint, so that each side faces outwards.
        corners = [(x0, y0), (x0, y1), (x1, y1), (x1, y0), (x0, y0)]
        for start, end in itertools.pairwise(corners):
            self.wall(start, end, 0.0, top)
        if top < CEILING_HEIGHT_M:
            self.floor(x0, y0, x1, y1, top)

    def grid(self, free_cells: set[tuple[int, int]]) -> None:
        """Floor, ceiling and walls of the free cells (column, row) of a CELL_M grid."""
        steps = ((0, -1), (1, 0), (0, 1), (-1, 0))  # south, east, north, west
        for column, row in sorted(free_cells):
            x0, y0 = column * CELL_M, row * CELL_M
            x1, y1 = x0 + CELL_M, y0 + CELL_M
            self.floor(x0, y0, x1, y1, 0.0)
            self.ceiling(x0, y0, x1, y1, CEILING_HEIGHT_M)
            # Counter-clockwise around the cell: each wall faces into it.
            sides = (
                ((x0, y0), (x1, y0)),
                ((x1, y0), (x1, y1)),
                ((x1, y1), (x0, y1)),
                ((x0, y1), (x0, y0)),
            )
            for (dx, dy), (start, end) in zip(steps, sides, strict=True):
                if (column + dx, row + dy) not in free_cells:
                    self.wall(start, end, 0.0, CEILING_HEIGHT_M)

    def scene(self, name: str, route_xy, corner_radius_m: float, lap_seconds=None) -> Scene:
        return Scene(
            name,
            tuple(self.rectangles),
            np.asarray(route_xy, np.float64),
            corner_radius_m,
            lap_seconds,
        )


def build_room(seed: int, size: int = 1, pixels_per_metre: float = 200.0) -> Scene:
    """A 6 m x 4 m x 2.6 m room with boxes and a pillar; a 6.5 m loop around its middle.

    ``size`` is ignored (there is one room).
    """
    builder = _SceneBuilder(seed, pixels_per_metre)
    width, depth, height = 6.0, 4.0, CEILING_HEIGHT_M
    corners = [(0.0, 0.0), (width, 0.0), (width, depth), (0.0, depth), (0.0, 0.0)]
    for start, end in itertools.pairwise(corners):
        builder.wall(start, end, 0.0, height)
    builder.floor(0.0, 0.0, width, depth, 0.0)
    builder.ceiling(0.0, 0.0, width, depth, height)
    # Furniture along the walls, at least 0.5 m from the route, with seeded sizes.
    rng = np.random.default_rng([seed, 1_000_003])
    builder.box(
        0.3, 0.3, 0.3 + rng.uniform(0.6, 0.9), 0.3 + rng.uniform(0.5, 0.7), rng.uniform(0.6, 1.0)
    )
    builder.box(4.9, 2.6 + rng.uniform(0.0, 0.3), 5.7, 3.7, rng.uniform(0.9, 1.4))
    builder.box(5.0, 0.5, 5.4, 0.9, height)
    builder.box(2.3 + rng.uniform(0.0, 0.4), 3.35, 3.5, 3.85, rng.uniform(0.6, 0.9))
    route = [(1.8, 1.3), (4.2, 1.3), (4.2, 2.7), (1.8, 2.7)]
    return builder.scene("room", route, corner_radius_m=0.6, lap_seconds=12.0)


def build_corridor(seed: int, size: int = 1, pixels_per_metre: float = 200.0) -> Scene:
    """A rectangular corridor loop, 10 m x 6 m outside, 2 m wide; the route along its middle.

    ``size`` is ignored.
    """
    builder = _SceneBuilder(seed, pixels_per_metre)
    free = {(column, row) for column in range(5) for row in range(3)}
    free -= {(1, 1), (2, 1), (3, 1)}
    builder.grid(free)
    route = [(1.0, 1.0), (9.0, 1.0), (9.0, 5.0), (1.0, 5.0)]
    return builder.scene("corridor", route, corner_radius_m=0.8)


def build_building(seed: int, size: int = 1, pixels_per_metre: float = 200.0) -> Scene:
    """Two blocks of ``2 * size`` corridor rows of 20 m each, walked as one long loop.

    The route serpentines up the rows of the west block, crosses to the east block along the
    top row, serpentines down and crosses back along the bottom row. Rows are 6 m apart (solid
    4 m between), every other row has a 6 m x 6 m room with two boxes, and every surface is a
    2 m panel with its own texture. One lap is about 93.6 m per unit of ``size``.
    """
    builder = _SceneBuilder(seed, pixels_per_metre)
    rng = np.random.default_rng([seed, 1_000_003])
    rows, length, spacing = 2 * size, BUILDING_BLOCK_CELLS, BUILDING_ROW_SPACING_CELLS
    blocks = (0, length + 1)  # first column of each block; one solid column between them
    free: set[tuple[int, int]] = set()
    rooms = []
    for row in range(rows):
        grid_row = row * spacing
        if row in (0, rows - 1):
            free.add((length, grid_row))  # the crossing between the blocks
        for first in blocks:
            free |= {(first + column, grid_row) for column in range(length)}
            if row < rows - 1:
                # Up the west block: west joints after even rows; down the east block: the
                # reverse, so the joints beside the middle column never meet.
                at_west = (row % 2 == 0) == (first == 0)
                joint = first if at_west else first + length - 1
                free |= {(joint, grid_row + step) for step in range(1, spacing)}
            if row % 2 == 0:
                column = first + int(rng.integers(2, length - 4))
                free |= {(column + dx, grid_row + dy) for dx in range(3) for dy in (-1, 0, 1)}
                rooms.append((column, grid_row))
    builder.grid(free)
    for column, grid_row in rooms:
        # Two boxes against the side walls, 2 m clear of the route along the room's middle.
        x0, y0 = column * CELL_M, (grid_row - 1) * CELL_M
        left = x0 + rng.uniform(0.3, 3.0)
        builder.box(left, y0 + 0.2, left + rng.uniform(0.5, 1.2), y0 + 1.0, rng.uniform(0.5, 1.5))
        left = x0 + rng.uniform(0.3, 3.0)
        top = y0 + 3 * CELL_M - 0.2
        builder.box(left, top - 0.8, left + rng.uniform(0.5, 1.2), top, rng.uniform(0.5, 1.5))

    def centre(column: int) -> float:
        return (column + 0.5) * CELL_M

    route = []
    west, east = centre(0), centre(length - 1)
    for row in range(rows):
        y = centre(row * spacing)
        turns = [(west, y)] if row in (0, rows - 1) else [(west, y), (east, y)]
        route += turns if row % 2 == 1 else turns[::-1]
    west, east = centre(length + 1), centre(2 * length)
    for row in reversed(range(rows)):
        y = centre(row * spacing)
        turns = [(east, y)] if row in (0, rows - 1) else [(west, y), (east, y)]
        route += turns if row % 2 == 1 else turns[::-1]
    return builder.scene("building", route, corner_radius_m=0.8)


# Explicit registry: scene name -> builder(seed, size, pixels_per_metre).
SCENE_BUILDERS: dict[str, Callable[..., Scene]] = {
    "room": build_room,
    "corridor": build_corridor,
    "building": build_building,
}
