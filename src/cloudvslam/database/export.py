"""Keyframe poses of a database as a TUM trajectory (``cloudvslam db export-poses``), in the
convention of the dataset the map was built from (the database's rig: for 7-Scenes the depth
camera), so that they compare with that dataset's ground truth directly."""

from __future__ import annotations

from pathlib import Path

from cloudvslam.database.store import LandmarkDatabase
from cloudvslam.datasets.tum import write_trajectory
from cloudvslam.errors import DatabaseError


def export_poses(database_path: Path, out: Path) -> int:
    """Write every landmark's pose in TUM format, by ascending timestamp, in the database
    rig's convention.

    Args:
        database_path: The ``.db`` file.
        out: The trajectory file (``timestamp tx ty tz qx qy qz qw``, seconds).

    Returns:
        The number of poses written.

    Raises:
        DatabaseError: If the database cannot be read or ``out`` cannot be written.
    """
    with LandmarkDatabase(database_path) as database:
        rig = database.rig
        rows = sorted(
            (landmark.timestamp_ns, landmark.id, landmark.world_from_cam)
            for landmark in database.iter_landmarks()
        )
    if rig is not None:
        rows = [(stamp, landmark_id, rig.dataset_pose(pose)) for stamp, landmark_id, pose in rows]
    try:
        write_trajectory(Path(out), [row[0] for row in rows], [row[2] for row in rows])
    except OSError as error:
        raise DatabaseError(f"{out}: cannot write the trajectory ({error.strerror})") from None
    return len(rows)
