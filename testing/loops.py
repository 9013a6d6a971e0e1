"""The loop experiments of the mapping tests and benchmark: drift at a closed loop, and a
false loop added to a mapped graph."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cloudvslam.geometry import invert_pose
from cloudvslam.mapping import MapResult
from cloudvslam.mapping.graph import Edge, EdgeKind, Keyframe
from cloudvslam.mapping.pose_graph import optimize_pose_graph
from cloudvslam.mapping.settings import PoseGraphSettings


def loop_drift(poses: np.ndarray, truth: np.ndarray) -> float:
    """Error of the last keyframe relative to the first (the two ends of the loop), metres."""
    estimate = invert_pose(poses[0]) @ poses[-1]
    expected = invert_pose(truth[0]) @ truth[-1]
    return float(np.linalg.norm(estimate[:3, 3] - expected[:3, 3]))


@dataclass
class FalseLoop:
    """The same graph optimized from odometry without and with one false loop.

    Attributes:
        weight: The robust weight the false loop ends with.
        clean_xyz, bent_xyz: (K, 3) keyframe positions without and with it.
    """

    weight: float
    clean_xyz: np.ndarray
    bent_xyz: np.ndarray


def add_false_loop(result: MapResult, settings: PoseGraphSettings | None = None) -> FalseLoop:
    """The keyframes a quarter and three quarters round claimed to coincide, with the
    information of the strongest true loop, added to the graph of ``result``."""
    settings = settings or PoseGraphSettings()
    keyframes = [
        Keyframe(k.id, k.observation, pose.copy())
        for k, pose in zip(result.keyframes, result.odometry_world_from_cam, strict=True)
    ]
    strongest = max((e for e in result.edges if e.kind is EdgeKind.LOOP), key=lambda e: e.inliers)
    a, b = keyframes[len(keyframes) // 4].id, keyframes[3 * len(keyframes) // 4].id
    false_loop = Edge(EdgeKind.LOOP, a, b, np.eye(4), strongest.information.copy(), 500)
    clean = optimize_pose_graph(keyframes, result.edges, settings)
    bent = optimize_pose_graph(keyframes, [*result.edges, false_loop], settings)
    return FalseLoop(
        bent.edge_weights[-1],
        np.array([clean.world_from_cam[k.id][:3, 3] for k in keyframes]),
        np.array([bent.world_from_cam[k.id][:3, 3] for k in keyframes]),
    )
