"""The map's ground plane, in which neighbourhoods are squares."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_WORLD_AXES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


@dataclass(frozen=True)
class GroundPlane:
    """A plane through ``origin`` spanned by two orthonormal ``axes`` (2, 3)."""

    origin: np.ndarray
    axes: np.ndarray

    @classmethod
    def from_positions(cls, positions_xyz: np.ndarray, mode: str = "pca") -> GroundPlane:
        """The plane of the two principal axes of the landmark positions, or of two world axes.

        A robot drives on a floor, so its positions vary most along the floor's two directions;
        PCA finds that plane without knowing which world axis is up. With fewer than three
        distinct positions PCA is undefined and the world x-y plane is used.
        """
        origin = positions_xyz.mean(axis=0) if len(positions_xyz) else np.zeros(3)
        if mode in _WORLD_AXES:
            first, second = _WORLD_AXES[mode]
            return cls(origin, np.eye(3)[[first, second]])
        centred = positions_xyz - origin
        if len(positions_xyz) < 3 or np.linalg.matrix_rank(centred, tol=1e-9) < 2:
            return cls(origin, np.eye(3)[[0, 1]])
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        return cls(origin, vt[:2].copy())

    def project(self, points_xyz: np.ndarray) -> np.ndarray:
        """(N, 2) plane coordinates of (N, 3) points (or (2,) of one point)."""
        return (np.asarray(points_xyz) - self.origin) @ self.axes.T
