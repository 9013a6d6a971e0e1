"""Helpers of the mapping tests: a dataset hiding its ground truth, and the aligned ATE."""

from __future__ import annotations

import numpy as np

from cloudvslam.geometry import align_rigid, pose_from_rt, rotation_from_quat_xyzw, transform_points


class NoTruth:
    """A dataset whose ground truth raises, and whose frames carry a wrong pose.

    If mapping read the ground truth it would fail; if it used the pose a frame carries, the
    map would be garbage: either way the tests below would notice.
    """

    def __init__(self, inner) -> None:
        self.inner = inner
        self.path, self.format_name, self.layout_hint = inner.path, inner.format_name, ""
        self.camera, self.rig, self.has_depth = inner.camera, inner.rig, inner.has_depth
        self.loaded: list[int] = []

    def __len__(self) -> int:
        return len(self.inner)

    def timestamp_ns(self, index: int) -> int:
        return self.inner.timestamp_ns(index)

    def ground_truth(self, index: int):
        raise AssertionError(f"ground truth of frame {index} was read")

    def load_frame(self, index: int, *, with_depth: bool = True):
        frame = self.inner.load_frame(index, with_depth=with_depth)
        rng = np.random.default_rng(index)
        frame.world_from_cam = pose_from_rt(
            rotation_from_quat_xyzw(rng.normal(size=4)), rng.normal(size=3) * 10
        )
        self.loaded.append(index)
        return frame


def poses_of(dataset, result) -> np.ndarray:
    """(K, 4, 4) ground-truth poses of a mapping result's keyframes (read by the test), of
    the colour camera (mapping estimates colour-camera poses)."""
    return np.array(
        [
            dataset.rig.color_pose(dataset.ground_truth(k.observation.frame_index))
            for k in result.keyframes
        ]
    )


def positions_of(dataset, result) -> np.ndarray:
    """(K, 3) ground-truth positions of a mapping result's keyframes (colour camera)."""
    return poses_of(dataset, result)[:, :3, 3]


def ate_after(alignment: np.ndarray, estimate_xyz: np.ndarray, truth_xyz: np.ndarray) -> float:
    """RMSE of the positions after a given alignment ``truth_from_estimate``."""
    residual = transform_points(alignment, estimate_xyz) - truth_xyz
    return float(np.sqrt(np.mean(np.sum(residual**2, axis=1))))


def aligned_ate(estimate_xyz: np.ndarray, truth_xyz: np.ndarray) -> tuple[float, np.ndarray]:
    """RMSE after one rigid alignment, and that alignment ``truth_from_estimate``."""
    alignment = align_rigid(estimate_xyz, truth_xyz)
    return ate_after(alignment, estimate_xyz, truth_xyz), alignment
