"""What every front-end's results folder must hold: `cloudvslam localize`'s trajectory.

A front-end that knows the dataset's rig (localize, fleet, remote) writes its poses in the
dataset's convention; a ROS node knows no rig and writes the colour camera's, saying so in
``metrics.json``. Read back as ``cloudvslam evaluate`` reads them (``poses_in_convention``),
every folder holds the same trajectory.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from cloudvslam.datasets import open_dataset
from cloudvslam.results import localized_trajectory, poses_in_convention, read_run
from cloudvslam.types import LocalizationResult


def assert_same_trajectory(
    run_folder: Path, reference: Iterable[LocalizationResult], dataset_path: Path
) -> None:
    """``run_folder``'s trajectory, in the dataset's convention, is the one `cloudvslam
    localize` writes for the ``reference`` results (same stamps, poses to 1e-6)."""
    rig = open_dataset(dataset_path).rig
    stamps, poses, _, metrics = read_run(run_folder)
    poses = poses_in_convention(poses, metrics, rig, run_folder)
    want_stamps, want_poses = localized_trajectory(list(reference), rig)
    order = np.argsort(want_stamps, kind="stable")
    assert len(want_stamps) > 0
    np.testing.assert_array_equal(stamps, want_stamps[order])
    np.testing.assert_allclose(poses, want_poses[order], rtol=0.0, atol=1e-6)
