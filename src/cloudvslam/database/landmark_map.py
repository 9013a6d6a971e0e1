"""The landmarks a worker searches, held in memory as a few flat arrays.

Flat arrays (all descriptors of all landmarks in one (M, 32) block, with per-landmark offsets)
make a task's gather cheap, pickle or share through an object store without copies, and feed
the Hamming kernel directly.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.errors import DatabaseError
from cloudvslam.retrieval.vocabulary import Vocabulary
from cloudvslam.types import DESCRIPTOR_BYTES, Camera, Features, Landmark

MATCHING_LEVEL = 2
"""Vocabulary-guided matching compares a query descriptor only with map descriptors in the
tree nodes of this level nearest to it (with k = 10, about 100 nodes)."""


@dataclass
class LandmarkMap:
    """All landmarks of a database (or a shard of it) in memory.

    Attributes:
        ids: (L,) int64 landmark ids, ascending.
        world_from_cam: (L, 4, 4) float64 keyframe poses.
        timestamps_ns: (L,) int64.
        camera_index: (L,) int32 index into ``cameras``.
        cameras: Distinct cameras.
        offsets: (L + 1,) int64; landmark i owns rows offsets[i]:offsets[i + 1] below.
        keypoints_uv: (M, 2) float32.
        descriptors: (M, 32) uint8.
        points_world: (M, 3) float32, NaN rows where there is no depth.
        has_points: (L,) bool, whether the landmark came with depth.
        descriptor_nodes: (M,) int32, the node of the database's vocabulary that each
            descriptor reaches at ``MATCHING_LEVEL`` (an index into ``node_centroids``), which
            vocabulary-guided matching compares within; empty without a vocabulary.
        node_centroids: (N, 32) uint8 centroids of those nodes; empty without a vocabulary.
    """

    ids: np.ndarray
    world_from_cam: np.ndarray
    timestamps_ns: np.ndarray
    camera_index: np.ndarray
    cameras: list[Camera]
    offsets: np.ndarray
    keypoints_uv: np.ndarray
    descriptors: np.ndarray
    points_world: np.ndarray
    has_points: np.ndarray
    descriptor_nodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    node_centroids: np.ndarray = field(
        default_factory=lambda: np.zeros((0, DESCRIPTOR_BYTES), np.uint8)
    )
    _row_of: dict[int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._row_of = {int(landmark_id): row for row, landmark_id in enumerate(self.ids)}

    @classmethod
    def from_landmarks(cls, landmarks: Iterable[Landmark]) -> LandmarkMap:
        landmarks = sorted(landmarks, key=lambda landmark: landmark.id)
        cameras: list[Camera] = []
        camera_index = []
        for landmark in landmarks:
            if landmark.camera not in cameras:
                cameras.append(landmark.camera)
            camera_index.append(cameras.index(landmark.camera))
        counts = [len(landmark.features) for landmark in landmarks]
        offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

        def stack(arrays: list[np.ndarray], width: int, dtype: str) -> np.ndarray:
            return np.concatenate(arrays).astype(dtype) if arrays else np.zeros((0, width), dtype)

        points = [
            landmark.points_world
            if landmark.points_world is not None
            else np.full((len(landmark.features), 3), np.nan, np.float32)
            for landmark in landmarks
        ]
        return cls(
            ids=np.array([landmark.id for landmark in landmarks], dtype=np.int64),
            world_from_cam=np.array([landmark.world_from_cam for landmark in landmarks]).reshape(
                -1, 4, 4
            ),
            timestamps_ns=np.array(
                [landmark.timestamp_ns for landmark in landmarks], dtype=np.int64
            ),
            camera_index=np.array(camera_index, dtype=np.int32),
            cameras=cameras,
            offsets=offsets,
            keypoints_uv=stack(
                [landmark.features.keypoints_uv for landmark in landmarks], 2, "float32"
            ),
            descriptors=stack(
                [landmark.features.descriptors for landmark in landmarks], DESCRIPTOR_BYTES, "uint8"
            ),
            points_world=stack(points, 3, "float32"),
            has_points=np.array(
                [landmark.points_world is not None for landmark in landmarks], dtype=bool
            ),
        )

    @classmethod
    def load(cls, path: Path) -> LandmarkMap:
        """Read every landmark of a database file into memory, with each descriptor's node of
        the database's vocabulary (if it has one)."""
        with LandmarkDatabase(path) as database:
            landmark_map = cls.from_landmarks(database.iter_landmarks())
            vocabulary = database.vocabulary()
        if vocabulary is not None:
            landmark_map.descriptor_nodes, landmark_map.node_centroids = vocabulary_nodes(
                landmark_map.descriptors, vocabulary
            )
        return landmark_map

    @property
    def has_vocabulary_nodes(self) -> bool:
        """Whether vocabulary-guided matching can run on this map."""
        return len(self.node_centroids) > 0 and len(self.descriptor_nodes) == len(self.descriptors)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def positions_xyz(self) -> np.ndarray:
        return self.world_from_cam[:, :3, 3]

    def rows(self, landmark_ids: Sequence[int]) -> np.ndarray:
        """Row indices of landmark ids.

        Raises:
            DatabaseError: If an id is not in this map.
        """
        try:
            return np.array(
                [self._row_of[int(landmark_id)] for landmark_id in landmark_ids], dtype=np.int64
            )
        except KeyError as error:
            raise DatabaseError(f"landmark {error.args[0]} is not in this map") from None

    def gather(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Descriptors of the given landmark rows as one block, and the block's offsets.

        Returns:
            descriptors (K, 32) uint8 (a view when the rows are consecutive) and (len(rows) + 1,)
            int64 offsets into it.
        """
        selection, local = self._block(rows)
        return self.descriptors[selection], local

    def gather_nodes(self, rows: np.ndarray) -> np.ndarray:
        """``descriptor_nodes`` of the given landmark rows, in ``gather``'s order."""
        return self.descriptor_nodes[self._block(rows)[0]]

    def _block(self, rows: np.ndarray) -> tuple[slice | np.ndarray, np.ndarray]:
        """Which descriptor rows the landmark rows hold (a slice when consecutive), and the
        block's (len(rows) + 1,) offsets."""
        starts, stops = self.offsets[rows], self.offsets[rows + 1]
        local = np.concatenate([[0], np.cumsum(stops - starts)]).astype(np.int64)
        if len(rows) and np.all(np.diff(rows) == 1):
            return slice(int(starts[0]), int(stops[-1])), local
        if not len(rows):
            return slice(0, 0), local
        index = np.concatenate(
            [np.arange(start, stop) for start, stop in zip(starts, stops, strict=True)]
        )
        return index, local

    def landmark(self, landmark_id: int) -> Landmark:
        """A view of one landmark (arrays are slices of the map's arrays)."""
        row = int(self.rows([landmark_id])[0])
        start, stop = self.offsets[row], self.offsets[row + 1]
        return Landmark(
            id=int(self.ids[row]),
            timestamp_ns=int(self.timestamps_ns[row]),
            world_from_cam=self.world_from_cam[row],
            camera=self.cameras[self.camera_index[row]],
            features=Features(self.keypoints_uv[start:stop], self.descriptors[start:stop]),
            points_world=self.points_world[start:stop] if self.has_points[row] else None,
        )

    def nbytes(self) -> int:
        """Memory held by the arrays."""
        arrays = (
            self.ids,
            self.world_from_cam,
            self.offsets,
            self.keypoints_uv,
            self.descriptors,
            self.points_world,
            self.descriptor_nodes,
        )
        return int(sum(array.nbytes for array in arrays))


def vocabulary_nodes(
    descriptors: np.ndarray, vocabulary: Vocabulary
) -> tuple[np.ndarray, np.ndarray]:
    """Each descriptor's node at ``MATCHING_LEVEL`` (as an index into the returned centroids)
    and the (N, 32) centroids of every node of that level.

    Args:
        descriptors: (M, 32) uint8.
    """
    level = min(MATCHING_LEVEL, vocabulary.depth)
    nodes = vocabulary.nodes_at(level)
    reached = vocabulary.descend(descriptors, level)
    local = np.searchsorted(nodes, reached).astype(np.int32)
    return local, np.ascontiguousarray(vocabulary.centroids[nodes])
