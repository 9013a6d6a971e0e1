"""Each keyframe's depth surface is prepared once and shared by all its edges (a bounded
``SurfaceCache``), and the edges come out bit for bit as when every pair prepares its own
(``align_depth``)."""

from __future__ import annotations

import numpy as np
import pytest
from test_depth_alignment import CAMERA, ROOM, perturbed, render

from cloudvslam.datasets import open_dataset
from cloudvslam.errors import ConfigError
from cloudvslam.geometry import invert_pose, pose_from_rt, rotation_from_quat_xyzw
from cloudvslam.mapping import depth_alignment
from cloudvslam.mapping.depth_alignment import (
    SurfaceCache,
    align_depth,
    align_surfaces,
    prepare_surface,
    subsample_depth,
)
from cloudvslam.mapping.relative import Observation, RelativePose, refine_by_depth
from cloudvslam.mapping.settings import DepthAlignmentSettings
from cloudvslam.types import Camera, Features

# Pairs as the mapper makes them: odometry 0-1 and 1-2 (1 is a query, then a reference),
# then loops back to 0 from 2 and from 1.
PAIRS = [(0, 1), (1, 2), (0, 2), (0, 1)]


def observation(index: int, depth_m: np.ndarray, camera: Camera, step: int = 2) -> Observation:
    features = Features(np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8))
    points = np.zeros((0, 3), np.float32)
    return Observation(
        index, index, camera, features, points, subsample_depth(depth_m, camera, step)
    )


def pnp_like(reference_from_query: np.ndarray) -> RelativePose:
    """A PnP result whose pose is a few centimetres and a degree off."""
    return RelativePose(perturbed(reference_from_query), np.eye(6), 100, 200, 30, 1.0)


def room_walk() -> tuple[list[Observation], list[np.ndarray]]:
    """Three noisy depth images of the synthetic room along a short walk, and the poses."""
    rng = np.random.default_rng(11)
    world_from_cam = [
        pose_from_rt(np.eye(3), np.array([0.1, -0.2, 0.0])),
        pose_from_rt(
            rotation_from_quat_xyzw(np.array([0.01, -0.03, 0.015, 1.0])),
            np.array([0.18, -0.23, 0.09]),
        ),
        pose_from_rt(
            rotation_from_quat_xyzw(np.array([-0.02, 0.02, 0.01, 1.0])),
            np.array([0.02, -0.15, 0.16]),
        ),
    ]
    observations = []
    for index, pose in enumerate(world_from_cam):
        depth = render(pose, ROOM) + rng.normal(0.0, 0.001, (CAMERA.height, CAMERA.width))
        observations.append(observation(index, depth.astype(np.float32), CAMERA))
    return observations, world_from_cam


def assert_cached_equals_fresh(
    observations: list[Observation], world_from_cam: list[np.ndarray]
) -> None:
    settings = DepthAlignmentSettings()
    surfaces = SurfaceCache(settings.cached_surfaces)
    for first, second in PAIRS:
        reference, query = observations[first], observations[second]
        start = pnp_like(invert_pose(world_from_cam[first]) @ world_from_cam[second])
        cached = refine_by_depth(reference, query, start, settings, surfaces)
        assert reference.depth is not None and query.depth is not None
        fresh = align_depth(reference.depth, query.depth, start.reference_from_query, settings)
        assert fresh.reference_from_query is not None and fresh.information is not None
        assert cached.depth_pairs == fresh.correspondences > 0
        # The ICP moved the start, so equal poses say the same fit, not an untouched start.
        assert not np.allclose(cached.reference_from_query, start.reference_from_query)
        np.testing.assert_array_equal(cached.reference_from_query, fresh.reference_from_query)
        np.testing.assert_array_equal(cached.information, fresh.information)
    assert surfaces.prepared == 3  # three images in four pairs


def test_shared_surfaces_give_the_fresh_alignments_bit_for_bit():
    assert_cached_equals_fresh(*room_walk())


def test_shared_surfaces_give_the_fresh_alignments_bit_for_bit_on_seven_scenes(seven_scenes):
    dataset = open_dataset(seven_scenes)
    indices = (0, 12, 24)  # about the mapper's keyframe spacing at the start of the sequence
    frames = [dataset.load_frame(index, with_depth=True) for index in indices]
    observations = [
        observation(index, frame.depth_m, frame.camera)
        for index, frame in zip(indices, frames, strict=True)
    ]
    # The published poses as the start (a PnP fit's stand-in; the ICP then moves it).
    world_from_cam = [dataset.rig.color_pose(dataset.ground_truth(index)) for index in indices]
    assert_cached_equals_fresh(observations, world_from_cam)


def test_each_image_is_prepared_once_across_its_pairs(monkeypatch):
    built: list[int] = []

    def counted(depth, settings):
        built.append(id(depth))
        return prepare_surface(depth, settings)

    monkeypatch.setattr(depth_alignment, "prepare_surface", counted)
    observations, world_from_cam = room_walk()
    settings = DepthAlignmentSettings()
    surfaces = SurfaceCache(settings.cached_surfaces)
    for first, second in PAIRS:
        start = pnp_like(invert_pose(world_from_cam[first]) @ world_from_cam[second])
        refine_by_depth(observations[first], observations[second], start, settings, surfaces)
    # Four pairs, eight surfaces used; three images.
    assert sorted(built) == sorted(id(item.depth) for item in observations)


def test_the_cache_keeps_the_most_recently_used_surfaces_only():
    observations, _ = room_walk()
    depths = [item.depth for item in observations]
    settings = DepthAlignmentSettings()
    surfaces = SurfaceCache(capacity=2)
    first = surfaces.surface(depths[0], settings)
    surfaces.surface(depths[1], settings)
    assert surfaces.surface(depths[0], settings) is first  # kept, now the most recent
    surfaces.surface(depths[2], settings)  # a third: the least recently used (1) goes
    assert len(surfaces) == 2 and surfaces.prepared == 3
    assert surfaces.surface(depths[0], settings) is first
    surfaces.surface(depths[1], settings)  # prepared again
    assert surfaces.prepared == 4
    none_kept = SurfaceCache(capacity=0)
    assert none_kept.surface(depths[0], settings) is not none_kept.surface(depths[0], settings)
    assert len(none_kept) == 0 and none_kept.prepared == 2


def test_only_the_sampling_settings_call_for_a_new_surface():
    observations, _ = room_walk()
    depth = observations[0].depth
    settings = DepthAlignmentSettings()
    surfaces = SurfaceCache(settings.cached_surfaces)
    surface = surfaces.surface(depth, settings)
    assert surface.cloud.size() > 0
    pairing = settings.model_copy(update={"iterations": 5, "fine_distance_m": 0.02})
    assert surfaces.surface(depth, pairing) is surface
    coarser = settings.model_copy(update={"voxel_m": 0.06})
    rebuilt = surfaces.surface(depth, coarser)
    assert rebuilt is not surface
    # A coarser grid keeps fewer points.
    assert rebuilt.cloud.size() < surface.cloud.size()
    nearer = settings.model_copy(update={"max_depth_m": 2.0})
    assert surfaces.surface(depth, nearer).valid_points < surface.valid_points


def test_an_observation_without_depth_keeps_its_pnp_pose():
    observations, world_from_cam = room_walk()
    without = Observation(5, 5, CAMERA, observations[0].features, observations[0].points_cam)
    start = pnp_like(invert_pose(world_from_cam[0]) @ world_from_cam[1])
    settings = DepthAlignmentSettings()
    surfaces = SurfaceCache(settings.cached_surfaces)
    kept = refine_by_depth(without, observations[1], start, settings, surfaces)
    assert kept is start and surfaces.prepared == 0


def test_a_surface_prepared_with_other_sampling_settings_is_refused():
    observations, world_from_cam = room_walk()
    settings = DepthAlignmentSettings()
    assert observations[0].depth is not None and observations[1].depth is not None
    reference = prepare_surface(
        observations[0].depth, settings.model_copy(update={"voxel_m": 0.05})
    )
    query = prepare_surface(observations[1].depth, settings)
    start = invert_pose(world_from_cam[0]) @ world_from_cam[1]
    with pytest.raises(ConfigError, match=r"reference surface was prepared with .*voxel_m=0\.05"):
        align_surfaces(reference, query, start, settings)
