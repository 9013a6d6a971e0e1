"""bench_viewpoint's arithmetic against hand-made numbers: the nearest keyframe and the angle
between optical axes, bins and recall, scoring of lost, dropped and missing queries in the
dataset's pose convention, the targets, the settings variants, and the plot."""

from __future__ import annotations

import math

import numpy as np
import pytest
from bench import bench_viewpoint as viewpoint

from cloudvslam.errors import ConfigError
from cloudvslam.types import Camera, CameraRig, LocalizationResult, Status

CAMERA = Camera(64, 48, 50.0, 50.0, 31.5, 23.5)


def pose(x: float, y: float, z: float, yaw_deg: float = 0.0) -> np.ndarray:
    """A camera at (x, y, z) turned by ``yaw_deg`` about its y axis (its z axis swings
    towards +x)."""
    angle = math.radians(yaw_deg)
    result = np.eye(4)
    result[:3, :3] = [
        [math.cos(angle), 0.0, math.sin(angle)],
        [0.0, 1.0, 0.0],
        [-math.sin(angle), 0.0, math.cos(angle)],
    ]
    result[:3, 3] = (x, y, z)
    return result


def test_the_nearest_keyframe_is_nearest_by_distance_with_the_angle_between_the_axes():
    keyframes = np.stack([pose(0, 0, 0), pose(1, 0, 0, 90), pose(0, 3, 0, 45)])
    queries = np.stack(
        [
            pose(0.9, 0, 0, 30),  # 0.1 m from keyframe 1; axes 60 deg apart
            pose(0.2, 0.1, 0),  # keyframe 0, same axis
            pose(0, 2.0, 0, 40),  # keyframe 2, 1 m away, 5 deg
            pose(0.45, 0, 0, 179),  # nearer keyframe 0 (0.45 m) than 1 (0.55 m), turned round
            pose(0, 0, 0, 0.01),  # a hundredth of a degree, not rounded to 0 or 0.8
        ]
    )
    nearest, distances, angles = viewpoint.nearest_keyframes(queries, keyframes)
    assert nearest.tolist() == [1, 0, 2, 0, 0]
    np.testing.assert_allclose(distances, [0.1, math.sqrt(0.05), 1.0, 0.45, 0.0], atol=1e-12)
    np.testing.assert_allclose(angles, [60.0, 0.0, 5.0, 179.0, 0.01], atol=1e-9)


# Hand-made: seven queries, their gaps, and which were within each threshold.
DISTANCES_M = np.array([0.0, 0.05, 0.1, 0.3, 0.99, 1.0, 2.5])
ANGLES_DEG = np.array([0.0, 4.99, 5.0, 12.0, 45.0, 9.0, 30.0])
WITHIN = {
    "10cm_10deg": np.array([True, True, False, True, False, False, True]),
    "5cm_5deg": np.array([True, False, False, False, False, False, False]),
}


def test_recall_by_distance_counts_each_bin_and_leaves_none_where_a_bin_is_empty():
    rows = viewpoint.recall_by_bin(DISTANCES_M, WITHIN, viewpoint.DISTANCE_EDGES_M, "m")
    assert [row["bin"] for row in rows] == [
        "[0, 0.1) m",
        "[0.1, 0.25) m",
        "[0.25, 0.5) m",
        "[0.5, 1) m",
        ">= 1 m",
    ]
    assert [row["queries"] for row in rows] == [2, 1, 1, 1, 2]
    assert [row["10cm_10deg"] for row in rows] == [1.0, 0.0, 1.0, 0.0, 0.5]
    assert [row["5cm_5deg"] for row in rows] == [0.5, 0.0, 0.0, 0.0, 0.0]
    assert (rows[4]["low"], rows[4]["high"]) == (1.0, None)

    by_angle = viewpoint.recall_by_bin(ANGLES_DEG, WITHIN, viewpoint.ANGLE_EDGES_DEG, "deg")
    assert [row["queries"] for row in by_angle] == [2, 2, 1, 0, 2]
    assert [row["10cm_10deg"] for row in by_angle] == [1.0, 0.0, 1.0, None, 0.5]
    assert by_angle[3]["5cm_5deg"] is None


def test_the_joint_bins_and_the_overall_recall():
    result = viewpoint.viewpoint_recall(DISTANCES_M, ANGLES_DEG, WITHIN)
    assert result["overall"] == {"queries": 7, "10cm_10deg": 4 / 7, "5cm_5deg": 1 / 7}
    cells = {(cell["distance"], cell["angle"]): cell for cell in result["by_distance_and_angle"]}
    assert len(cells) == 25 and sum(cell["queries"] for cell in cells.values()) == 7
    assert cells["[0, 0.1) m", "[0, 5) deg"] == {
        "distance": "[0, 0.1) m",
        "angle": "[0, 5) deg",
        "queries": 2,
        "10cm_10deg": 1.0,
        "5cm_5deg": 0.5,
    }
    assert cells[">= 1 m", "[5, 10) deg"]["queries"] == 1  # 1.0 m, 9 deg
    assert cells[">= 1 m", ">= 30 deg"]["10cm_10deg"] == 1.0  # 2.5 m, 30 deg
    assert cells["[0.5, 1) m", "[0, 5) deg"]["10cm_10deg"] is None


def test_values_that_cannot_be_binned_are_refused():
    with pytest.raises(ValueError, match="NaN"):
        viewpoint.bin_indices(np.array([0.2, np.nan]), viewpoint.DISTANCE_EDGES_M)
    with pytest.raises(ValueError):
        viewpoint.bin_indices(np.array([-0.1]), viewpoint.DISTANCE_EDGES_M)


class FakeDataset:
    """Ground truth in a depth camera's convention, as 7-Scenes has it."""

    def __init__(self, truths: list[np.ndarray | None]) -> None:
        color_from_depth = np.eye(4)
        color_from_depth[:3, 3] = (0.05, 0.0, 0.0)
        self.rig = CameraRig(CAMERA, CAMERA, color_from_depth, "depth")
        self.truths = truths

    def __len__(self) -> int:
        return len(self.truths)

    def ground_truth(self, index: int) -> np.ndarray | None:
        return self.truths[index]


def test_queries_are_scored_in_the_datasets_convention_and_failures_count():
    truths = [pose(0.1 * i, 0.0, 1.0, 10.0 * i) for i in range(7)]
    truths[6] = None  # no ground truth: not a query of any bin
    dataset = FakeDataset(truths)
    depth_from_color = np.linalg.inv(dataset.rig.color_from_depth)
    colour = {i: truth @ depth_from_color for i, truth in enumerate(truths) if truth is not None}
    off_7cm = colour[1].copy()
    off_7cm[:3, 3] += (0.0, 0.07, 0.0)
    turned_7deg = colour[2] @ pose(0, 0, 0, 7.0)
    results = [
        LocalizationResult(0, 0, Status.OK, world_from_cam=colour[0]),  # exact
        LocalizationResult(1, 1, Status.OK, world_from_cam=off_7cm),
        LocalizationResult(2, 2, Status.OK, world_from_cam=turned_7deg),
        LocalizationResult(3, 3, Status.LOST),
        LocalizationResult(4, 4, Status.DROPPED),
        # frame 5: no result at all
        LocalizationResult(6, 6, Status.OK, world_from_cam=np.eye(4)),
    ]
    scored = viewpoint.score_queries(dataset, viewpoint.FrameSelection(0, 7), results)
    assert scored.frame_indices.tolist() == [0, 1, 2, 3, 4, 5]
    assert scored.within["10cm_10deg"].tolist() == [True, True, True, False, False, False]
    assert scored.within["5cm_5deg"].tolist() == [True, False, False, False, False, False]
    # The viewpoint is the colour camera's, as the map's keyframe poses are.
    np.testing.assert_allclose(scored.world_from_cam[3], colour[3], atol=1e-12)
    # The colour camera sits 5 cm to the depth camera's -x, which is turned 30 deg.
    expected = (
        0.3 - 0.05 * math.cos(math.radians(30)),
        0.0,
        1.0 + 0.05 * math.sin(math.radians(30)),
    )
    np.testing.assert_allclose(scored.world_from_cam[3][:3, 3], expected, atol=1e-12)


def row(sequence: str, share: float | None, variant: str = "today") -> dict:
    return {"sequence": sequence, "variant": variant, "overall": {"10cm_10deg": share}}


def test_targets_are_met_only_when_every_sequence_reaches_the_share():
    names = [viewpoint.synthetic_name(*offset) for offset in viewpoint.SYNTHETIC_OFFSETS]
    rows = [
        row(names[0], 1.0),
        row(names[1], 0.96),
        row(names[2], 0.949),
        row(names[3], 0.80),
        row(viewpoint.seven_scenes_name(0.5), 0.90, variant="other"),
    ]
    verdicts = viewpoint.judge_targets(rows, "today")
    # The 1.0 m lap does not measure a 1.0 m gap (the room's loop folds it): never judged.
    assert [verdict["met"] for verdict in verdicts] == [False, None, None]
    assert [verdict["invalid"] for verdict in verdicts] == [False, True, False]
    assert verdicts[0]["figures"] == {names[0]: 1.0, names[1]: 0.96, names[2]: 0.949}
    assert viewpoint.judge_targets(rows, "other")[2] == {
        "target": viewpoint.TARGETS[2].text,
        "variant": "other",
        "figures": {"7-Scenes, map 0.5 Hz": 0.90},
        "met": False,
        "note": "",
        "invalid": False,
    }


def test_the_overall_shares_are_checked_against_the_evaluations():
    overall = {"queries": 4, "10cm_10deg": 0.75, "5cm_5deg": 0.25}
    library = {"5cm_5deg": 0.25, "10cm_10deg": 0.75, "50cm_20deg": 1.0}
    assert viewpoint.agrees(overall, library)
    assert not viewpoint.agrees(overall, {**library, "5cm_5deg": 0.5})
    assert not viewpoint.agrees(overall, None)  # no evaluation: nothing confirms the figures


def test_settings_add_one_variant_beside_todays_matching():
    single, local = (
        ("single keyframe", {"tracking": {"enabled": False}}),
        ("local map (default)", {}),
    )
    assert viewpoint.variants_of([]) == [single, local]
    variants = viewpoint.variants_of(["match.ratio=0.9", "search.radius_m=1", "pose.mode=pnp"])
    assert variants[:2] == [single, local]
    assert variants[2] == (
        "match.ratio=0.9 search.radius_m=1 pose.mode=pnp",
        {"match": {"ratio": 0.9}, "search": {"radius_m": 1}, "pose": {"mode": "pnp"}},
    )
    for bad in ("match.ratio", "ratio=0.9", "nonsense.key=1"):
        with pytest.raises(ValueError, match="setting"):
            viewpoint.parse_setting(bad)
    with pytest.raises(ConfigError):
        viewpoint.variants_of(["match.no_such_key=1"])


def test_the_plot_is_a_png(tmp_path):
    rows = []
    for name, shift in (("a", 0.0), ("b", 0.3)):
        result = viewpoint.viewpoint_recall(DISTANCES_M + shift, ANGLES_DEG, WITHIN)
        rows.append({"sequence": name, "variant": "today", **result})
    path = viewpoint.plot_recall(tmp_path / "plots" / "viewpoint.png", rows)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
