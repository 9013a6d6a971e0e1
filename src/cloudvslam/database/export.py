"""Keyframe poses of a database as a TUM trajectory (``cloudvslam db export-poses``), in the
convention of the dataset the map was built from (the database's rig: for 7-Scenes the depth
camera), so that they compare with that dataset's ground truth directly."""

from __future__ import annotations

from pathlib import Path

from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.datasets.tum import write_trajectory
from cloudvslam.outputs import check_output_file, output_file


def export_poses(database_path: Path, out: Path, force: bool = False) -> int:
    """Write every landmark's pose in TUM format, by ascending timestamp, in the database
    rig's convention.

    Args:
        database_path: The ``.db`` file.
        out: The trajectory file (``timestamp tx ty tz qx qy qz qw``, seconds), written by
            the file rule of ``cloudvslam.outputs`` (never the database itself).
        force: Replace an existing ``out``.

    Returns:
        The number of poses written.

    Raises:
        DatabaseError: If the database cannot be read.
        ConfigError: If ``out`` is the database, exists without ``force``, or cannot be
            written.
    """
    check_output_file(out, force, (database_path,))  # before the database is read
    with LandmarkDatabase(database_path) as database:
        rig = database.rig
        rows = sorted(
            (landmark.timestamp_ns, landmark.id, landmark.world_from_cam)
            for landmark in database.iter_landmarks()
        )
    if rig is not None:
        rows = [(stamp, landmark_id, rig.dataset_pose(pose)) for stamp, landmark_id, pose in rows]
    with output_file(out, force, (database_path,)) as temporary:
        write_trajectory(temporary, [row[0] for row in rows], [row[2] for row in rows])
    return len(rows)
