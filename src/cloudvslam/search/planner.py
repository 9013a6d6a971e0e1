"""Search planning: the paper's 3 x 3 split of a square neighbourhood, and the whole database."""

from __future__ import annotations

from collections.abc import Collection

import numpy as np

from cloudvslam.search.plane import GroundPlane
from cloudvslam.types import SearchTask


class SearchPlanner:
    """Splits landmarks into search tasks.

    Args:
        landmark_ids: (L,) ids.
        positions_xyz: (L, 3) landmark (keyframe camera) positions.
        plane: The ground plane neighbourhoods are squares in.
        grid: Cells per side of the neighbourhood (3 for the paper's 9 parts).
    """

    def __init__(
        self, landmark_ids: np.ndarray, positions_xyz: np.ndarray, plane: GroundPlane, grid: int = 3
    ) -> None:
        self.landmark_ids = np.asarray(landmark_ids, dtype=np.int64)
        self.plane = plane
        self.grid = grid
        self.positions_uv = plane.project(positions_xyz) if len(positions_xyz) else np.zeros((0, 2))

    def neighbourhood(
        self, center_xyz: np.ndarray, radius: float, exclude: Collection[int] = ()
    ) -> list[SearchTask]:
        """The landmarks in the square of half-size ``radius`` around ``center_xyz``, split into
        ``grid x grid`` equal cells, one task per non-empty cell.

        A landmark on the square's edge belongs to it; on an inner cell border it belongs to the
        cell above/right of the border (cells are half-open, the last one closed), so each
        landmark of the square is in exactly one part. Landmarks in ``exclude`` (already
        searched for this frame) are left out.
        """
        center_uv = self.plane.project(center_xyz)
        offset = self.positions_uv - center_uv
        inside = np.all(np.abs(offset) <= radius, axis=1)
        cell_size = 2.0 * radius / self.grid
        # Clipped before the cast: a tiny radius makes the quotients huge (no int holds them).
        with np.errstate(over="ignore"):
            cells = np.clip(np.floor((offset + radius) / cell_size), 0, self.grid - 1).astype(int)
        part_of = cells[:, 1] * self.grid + cells[:, 0]
        excluded = np.isin(
            self.landmark_ids, np.fromiter(exclude, dtype=np.int64, count=len(exclude))
        )
        chosen = inside & ~excluded
        tasks = []
        for part in range(self.grid * self.grid):
            ids = self.landmark_ids[chosen & (part_of == part)]
            if len(ids):
                tasks.append(SearchTask(part, tuple(ids.tolist())))
        return tasks

    def covers_all(self, center_xyz: np.ndarray, radius: float) -> bool:
        """Whether the square already holds every landmark (then expanding further is moot)."""
        offset = self.positions_uv - self.plane.project(center_xyz)
        return bool(np.all(np.abs(offset) <= radius))

    def whole(self, parts: int, exclude: Collection[int] = ()) -> list[SearchTask]:
        """Every landmark not in ``exclude``, split into ``parts`` tasks of near-equal size."""
        excluded = np.isin(
            self.landmark_ids, np.fromiter(exclude, dtype=np.int64, count=len(exclude))
        )
        return split(self.landmark_ids[~excluded], parts)


def split(landmark_ids: Collection[int], parts: int) -> list[SearchTask]:
    """Landmark ids split into at most ``parts`` tasks of near-equal size, in ascending id
    order (consecutive ids, so a worker reads one contiguous block)."""
    ordered = np.sort(np.fromiter(landmark_ids, dtype=np.int64, count=len(landmark_ids)))
    chunks = np.array_split(ordered, max(1, min(parts, len(ordered))))
    return [
        SearchTask(part, tuple(chunk.tolist())) for part, chunk in enumerate(chunks) if len(chunk)
    ]
