"""End-to-end mapping without ground truth: a synthetic loop and the 7-Scenes split (slow)."""

from __future__ import annotations

import numpy as np
import pytest
from mapping_helpers import NoTruth, aligned_ate, positions_of
from testing.loops import add_false_loop, loop_drift

from cloudvslam.datasets import FrameSelection, open_dataset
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
def test_seven_scenes_map_without_ground_truth(seven_scenes):
    dataset = open_dataset(seven_scenes)
    result = map_sequence(NoTruth(dataset), FrameSelection(0, 500))
    truth = positions_of(dataset, result)
    odometry, _ = aligned_ate(result.odometry_world_from_cam[:, :3, 3], truth)
    optimized, _ = aligned_ate(result.world_from_cam[:, :3, 3], truth)
    print(
        f"7-Scenes 0:500 keyframe ATE: odometry {odometry * 100:.2f} cm, "
        f"optimized {optimized * 100:.2f} cm, {result.summary.keyframes} keyframes"
    )
    assert result.summary.tracking.lost == 0
    assert optimized < odometry
    # Issue 11's target: 3 cm (2.72 cm with depth ICP, bench_mapping at 5541922).
    assert optimized <= 0.03
