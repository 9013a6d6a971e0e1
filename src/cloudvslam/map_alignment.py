"""A SLAM map's frame against a dataset's ground truth: one rigid fit of the map's keyframes.

A map built with ``--poses slam`` lives in a frame of its own (its first keyframe's, levelled);
its localizations are poses in that frame, never comparable with the dataset's ground truth as
they are. The honest comparison fits one rigid transform of the map's keyframes onto the ground
truth at their stamps (whole poses, ``geometry.align_poses``: a map's keyframes often lie near
a line, where positions alone leave a rotation free) and scores every query after it. The fit
uses the map, never the queries being scored (as ``bench_mapping`` does).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudvslam.database import LandmarkDatabase
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.datasets.base import Dataset
from cloudvslam.datasets.tum import MAX_ASSOCIATION_NS, associate_nearest
from cloudvslam.errors import DatabaseError, DatasetError
from cloudvslam.geometry import align_poses, transform_points
from cloudvslam.types import CameraRig

MIN_KEYFRAMES = 3  # a rigid fit needs three positions


@dataclass(frozen=True)
class MapAlignment:
    """``truth_from_map`` (4, 4), fitted on ``keyframes`` keyframes; their positions are
    ``rmse_m`` from the ground truth after it."""

    truth_from_map: np.ndarray
    keyframes: int
    rmse_m: float

    def to_dict(self) -> dict:
        """metrics.json's ``map_alignment``."""
        return {
            "truth_from_map": self.truth_from_map.tolist(),
            "keyframes": self.keyframes,
            "rmse_m": self.rmse_m,
        }

    def describe(self) -> str:
        return (
            f"the SLAM map's alignment onto the ground truth, fitted on its {self.keyframes} "
            f"keyframes ({self.rmse_m * 100:.1f} cm RMS after it)"
        )


def map_pose_source(database: Path) -> str | None:
    """Where a database's keyframe poses came from (``gt``, ``slam``, ``tf``), as its build
    recorded; None for a database that did not record it.

    Raises:
        DatabaseError: If the database cannot be read.
    """
    with LandmarkDatabase(database) as opened:
        text = opened.metadata.get("source", "")
    try:
        source = json.loads(text) if text else {}
    except json.JSONDecodeError:
        raise DatabaseError(f"{database}: metadata entry 'source' is not JSON") from None
    poses = source.get("poses") if isinstance(source, dict) else None
    return poses if isinstance(poses, str) else None


def align_map(
    landmark_map: LandmarkMap, truth_ns: np.ndarray, truth_poses: np.ndarray, rig: CameraRig
) -> MapAlignment:
    """The rigid fit of a map's keyframes onto a dataset's ground truth (``truth_poses`` in
    the dataset's convention, ``rig``'s), for scoring runs on that map.

    Raises:
        DatasetError: If fewer than ``MIN_KEYFRAMES`` keyframes have a ground-truth pose.
    """
    matched = associate_nearest(
        np.asarray(landmark_map.timestamps_ns, dtype=np.int64), truth_ns, MAX_ASSOCIATION_NS
    )
    found = matched >= 0
    if int(found.sum()) < MIN_KEYFRAMES:
        raise DatasetError(
            f"{int(found.sum())} of the map's {len(found)} keyframes have a ground-truth pose "
            f"in this dataset; aligning the map needs {MIN_KEYFRAMES} (another dataset's map?)"
        )
    keyframes = landmark_map.world_from_cam[found]  # colour-camera poses in the map's frame
    truths = rig.color_pose(np.asarray(truth_poses, dtype=np.float64)[matched[found]])
    truth_from_map = align_poses(keyframes, truths)
    residual = transform_points(truth_from_map, keyframes[:, :3, 3]) - truths[:, :3, 3]
    rmse = float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))
    return MapAlignment(truth_from_map, int(found.sum()), rmse)


def slam_map_alignment(database: Path, dataset: Dataset) -> MapAlignment:
    """``align_map`` of a database's keyframes onto a dataset's whole ground truth.

    Raises:
        DatabaseError: If the database cannot be read.
        DatasetError: As ``align_map``.
    """
    stamps, poses = [], []
    for index in range(len(dataset)):
        pose = dataset.ground_truth(index)
        if pose is not None:
            stamps.append(dataset.timestamp_ns(index))
            poses.append(pose)
    truth_ns = np.array(stamps, dtype=np.int64)
    truth_poses = np.array(poses, dtype=np.float64).reshape(-1, 4, 4)
    return align_map(LandmarkMap.load(database), truth_ns, truth_poses, dataset.rig)


def truth_in_map_frame(
    truth_poses: np.ndarray, rig: CameraRig, alignment: MapAlignment | None
) -> np.ndarray:
    """Ground-truth poses (dataset convention) as the colour camera's in the map's frame:
    what a run's estimates are, to draw and compare them together."""
    color = rig.color_pose(np.asarray(truth_poses, dtype=np.float64).reshape(-1, 4, 4))
    if alignment is None:
        return color
    return np.linalg.inv(alignment.truth_from_map) @ color
