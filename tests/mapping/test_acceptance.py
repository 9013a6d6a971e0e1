"""End-to-end mapping without ground truth: a synthetic loop and the 7-Scenes split (slow)."""

from __future__ import annotations

import numpy as np
import pytest
from mapping_helpers import NoTruth, aligned_ate, ate_after, poses_of
from testing.loops import add_false_loop, loop_drift

from cloudvslam.building import add_to_database, build_database
from cloudvslam.datasets import FrameSelection, open_dataset
from cloudvslam.geometry import align_poses
from cloudvslam.mapping import map_sequence


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """One lap of the synthetic corridor loop at 5 Hz: the path ends where it started."""
    from cloudvslam.synth import SynthSettings, synthesize

    folder = tmp_path_factory.mktemp("corridor") / "scene"
    synthesize(folder, SynthSettings(scene="corridor", laps=1, fps=5.0), workers=2)
    return folder


@pytest.mark.slow
def test_a_closed_loop_removes_drift_and_survives_a_false_loop(corridor):
    dataset = open_dataset(corridor)
    result = map_sequence(NoTruth(dataset), None)
    truth = np.array([dataset.ground_truth(k.observation.frame_index) for k in result.keyframes])
    before = loop_drift(result.odometry_world_from_cam, truth)
    after = loop_drift(result.world_from_cam, truth)
    print(f"corridor loop drift: odometry {before * 100:.2f} cm, optimized {after * 100:.2f} cm")
    assert result.summary.loops_accepted > 0
    assert after < before / 3
    clean_ate, _ = aligned_ate(result.world_from_cam[:, :3, 3], truth[:, :3, 3])
    odometry_ate, _ = aligned_ate(result.odometry_world_from_cam[:, :3, 3], truth[:, :3, 3])
    assert clean_ate < odometry_ate

    # A false loop with the information of the strongest true loop.
    false_loop = add_false_loop(result)
    assert false_loop.weight < 0.05
    assert (
        aligned_ate(false_loop.bent_xyz, truth[:, :3, 3])[0]
        <= 1.1 * aligned_ate(false_loop.clean_xyz, truth[:, :3, 3])[0]
    )


@pytest.mark.slow
def test_seven_scenes_two_sessions_without_ground_truth(seven_scenes, tmp_path):
    """Issue 11 on 7-Scenes: the map of 0:500, then ``db add`` of 500:1000 into it."""
    dataset = open_dataset(seven_scenes)
    database = tmp_path / "map.db"
    first = build_database(
        NoTruth(dataset), database, selection=FrameSelection(0, 500), poses="slam"
    ).mapping
    truth = poses_of(dataset, first)
    odometry, _ = aligned_ate(first.odometry_world_from_cam[:, :3, 3], truth[:, :3, 3])
    optimized, positions = aligned_ate(first.world_from_cam[:, :3, 3], truth[:, :3, 3])
    assert first.summary.tracking.lost == 0
    assert optimized < odometry
    # Issue 11's target: 3 cm (2.27 cm, bench_mapping at f1b8e87).
    assert optimized <= 0.03

    second = add_to_database(NoTruth(dataset), database, FrameSelection(500, 1000), poses="slam")
    added, added_truth = second.mapping.world_from_cam, poses_of(dataset, second.mapping)
    # The first map's alignment on whole poses (positions alone leave the rotation about its
    # nearly straight path to the noise, docs/mapping.md), carried over to the added keyframes.
    alignment = align_poses(first.world_from_cam, truth)
    first_ate = ate_after(alignment, first.world_from_cam[:, :3, 3], truth[:, :3, 3])
    added_ate = ate_after(alignment, added[:, :3, 3], added_truth[:, :3, 3])
    added_by_positions = ate_after(positions, added[:, :3, 3], added_truth[:, :3, 3])
    print(
        f"7-Scenes 0:500 keyframe ATE: odometry {odometry * 100:.2f} cm, optimized "
        f"{optimized * 100:.2f} cm, {first.summary.keyframes} keyframes; after the whole-pose "
        f"alignment {first_ate * 100:.2f} cm, db add 500:1000 {added_ate * 100:.2f} cm "
        f"(after the position-only one {added_by_positions * 100:.2f} cm)"
    )
    assert second.mapping.summary.tracking.relocalized >= 1
    # Issue 11's targets under that one alignment (2.73 and 2.29 cm at f1b8e87).
    assert first_ate <= 0.03
    assert added_ate <= 0.03
