"""The inputs of the pose stage, captured from a real localization run, and how far two
rotations are: for the pose kernels' equivalence test and bench_pose, which compare
implementations on them."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cloudvslam.assembly import load_map, task_settings_of
from cloudvslam.backends.inline import inline_backend
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.datasets import open_dataset
from cloudvslam.localization import Localizer


def inline_localizer(database: Path, **settings) -> Localizer:
    """A localizer of ``database`` on the inline backend with ``settings`` (sections of
    LocalizationConfig: ``pose={"mode": "pnp"}``), as ``cloudvslam localize`` builds it."""
    loaded = load_map(database)
    config = make_settings(LocalizationConfig, settings)
    backend = inline_backend(loaded.landmark_map, task_settings_of(config))
    return Localizer.from_config(
        loaded.landmark_map, backend, loaded.extractor, config, loaded.retriever
    )


def capture_pose_inputs(dataset_path: Path, database: Path, indices: Iterable[int]) -> tuple:
    """``(landmark_map, pose settings, reprojection_px, captured)`` of an inline run of the
    default settings over the frames ``indices`` (with depth), where ``captured`` holds the
    arguments ``(query, ranked, use_motion)`` of every call of the pose stage."""
    localizer = inline_localizer(database)
    captured = []
    original = localizer.pose.estimate

    def spy(query, ranked, use_motion=True, with_covariance=True):
        captured.append((query, list(ranked), use_motion))
        return original(query, ranked, use_motion, with_covariance)

    localizer.pose.estimate = spy
    dataset = open_dataset(dataset_path)
    for index in indices:
        localizer.localize(dataset.load_frame(index, with_depth=True))
    return localizer.map, localizer.pose.settings, localizer.pose.reprojection_px, captured


def rotation_difference_rad(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between the rotations of two poses, accurate for tiny angles (the skew part
    of a^T b; an arccos of the trace, or cv2.Rodrigues, rounds those to 0)."""
    relative = a[:3, :3].T @ b[:3, :3]
    skew = 0.5 * np.array(
        [
            relative[2, 1] - relative[1, 2],
            relative[0, 2] - relative[2, 0],
            relative[1, 0] - relative[0, 1],
        ]
    )
    return float(np.arcsin(min(1.0, float(np.linalg.norm(skew)))))
