"""The acceptance numbers on real data: 7-Scenes redkitchen, database from frames 0:500 at
2 Hz, queries 500:1000 (issue 9: a true camera model and peer-level poses). These guard the
numbers the README and docs/results.md report (`python -m bench.bench_accuracy`)."""

import numpy as np
import pytest

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.database import LandmarkDatabase
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.datasets.tum import read_trajectory
from cloudvslam.pipeline import localize_dataset

QUERIES = FrameSelection(500, 1000)


def localize(
    seven_scenes, seven_scenes_db, tmp_path, selection=QUERIES, use_prior=True, **settings
):
    config = make_settings(LocalizationConfig, settings)
    tmp_path.mkdir(parents=True, exist_ok=True)
    return localize_dataset(
        seven_scenes, seven_scenes_db, tmp_path / "run", config, selection, use_prior=use_prior
    )


def test_the_database_holds_every_15th_frame(seven_scenes_db):
    with LandmarkDatabase(seven_scenes_db) as database:
        ids, _ = database.poses()
        assert len(ids) == 34
        sources = [database.read_landmark(int(i)).timestamp_ns for i in ids]
        # The Kinect's rig, landmark poses stored as the depth camera's (the ground truth's).
        assert database.rig.poses_of == "depth" and database.rig.depth.fx == 585.0
    assert [round(stamp * 30 / 1e9) for stamp in sources] == list(range(0, 500, 15))


@pytest.mark.slow
def test_the_default_pose_meets_the_targets(seven_scenes, seven_scenes_inline_run):
    evaluation = seven_scenes_inline_run.evaluation
    assert evaluation.queries == 500
    assert evaluation.pose_sources == {"rgbd": evaluation.localized}
    assert evaluation.success_of_queries["10cm_10deg"] >= 0.92
    assert evaluation.success_of_queries["5cm_5deg"] >= 0.75
    assert evaluation.rotation_deg.median <= 1.2
    assert evaluation.translation_m.median <= 0.03
    assert evaluation.frames_over_50cm == 0
    assert evaluation.rpe_per_frame.translation_m.median <= 0.005
    # The trajectory file is in the ground truth's convention (the depth camera's): scored
    # from the file against the published poses, it gives the same errors.
    stamps, poses = read_trajectory(seven_scenes_inline_run.out / "trajectory.txt")
    dataset = open_dataset(seven_scenes)
    published = np.array([dataset.ground_truth(round(stamp * 30 / 1e9)) for stamp in stamps])
    errors = np.linalg.norm(poses[:, :3, 3] - published[:, :3, 3], axis=1)
    assert np.median(errors) == pytest.approx(evaluation.translation_m.median, abs=1e-6)


@pytest.mark.slow
def test_pnp_pose_is_reported_beside(seven_scenes, seven_scenes_db, tmp_path):
    evaluation = localize(seven_scenes, seven_scenes_db, tmp_path, pose={"mode": "pnp"}).evaluation
    assert evaluation.pose_sources == {"pnp": evaluation.localized}
    assert evaluation.success_of_queries["10cm_10deg"] >= 0.85
    assert evaluation.translation_m.median <= 0.05
    assert evaluation.frames_over_1m == 0


@pytest.mark.slow
def test_landmark_pose_is_reported_and_coarser(seven_scenes, seven_scenes_db, tmp_path):
    evaluation = localize(
        seven_scenes, seven_scenes_db, tmp_path, pose={"mode": "landmark"}
    ).evaluation
    assert evaluation.pose_sources == {"landmark": evaluation.localized}
    assert evaluation.localized_share > 0.9
    # The pose of the best keyframe: right place, but up to half a keyframe spacing away.
    assert 0.05 < evaluation.translation_m.median < 0.5


@pytest.mark.slow
def test_relocalization_without_prior(seven_scenes, seven_scenes_db, tmp_path):
    evaluation = localize(
        seven_scenes,
        seven_scenes_db,
        tmp_path,
        use_prior=False,
        retrieval={"mode": "always", "full_top_k": 10},
    ).evaluation
    assert evaluation.stages_of_localized["full"] == 1.0
    assert evaluation.success_of_queries["10cm_10deg"] >= 0.88
    assert evaluation.frames_over_1m == 0


def test_process_backend_gives_the_inline_results(seven_scenes, seven_scenes_db, tmp_path):
    subset = FrameSelection(500, 1000, 10)
    inline = localize(seven_scenes, seven_scenes_db, tmp_path / "inline", subset).record.results
    process = localize(
        seven_scenes,
        seven_scenes_db,
        tmp_path / "process",
        subset,
        backend={"name": "process", "workers": 9},
    ).record.results
    for a, b in zip(inline, process, strict=True):
        assert (a.status, a.best_landmark_id, a.inliers, a.stage) == (
            b.status,
            b.best_landmark_id,
            b.inliers,
            b.stage,
        )
        if a.world_from_cam is not None:
            assert abs(a.world_from_cam - b.world_from_cam).max() < 1e-9
    # Offline, the results file is the same byte for byte (the Ray test checks the whole
    # split on a cluster).
    trajectory = (tmp_path / "inline" / "run" / "trajectory.txt").read_bytes()
    assert (tmp_path / "process" / "run" / "trajectory.txt").read_bytes() == trajectory
