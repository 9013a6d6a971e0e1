"""Textures: deterministic, distinct per surface, and giving ORB many distinctive features."""

import cv2
import numpy as np
import pytest

from cloudvslam.synth import SynthSettings, make_scene, make_trajectory
from cloudvslam.synth.generate import render_frame
from cloudvslam.synth.textures import Texture, draw_texture


def test_textures_are_deterministic_and_differ_per_stream_and_seed():
    texture = Texture.for_surface(seed=3, stream=5, size_u=2.0, size_v=1.3, pixels_per_metre=100)
    assert texture.width_px == 200 and texture.height_px == 130
    image = draw_texture(texture)
    assert image.shape == (130, 200, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image, draw_texture(texture))
    for other in (Texture(3, 6, 200, 130, 100), Texture(4, 5, 200, 130, 100)):
        assert np.abs(draw_texture(other).astype(int) - image).mean() > 20


def test_a_texture_is_not_a_repeated_tile_nor_flat():
    image = draw_texture(Texture(0, 0, 400, 400, 200)).astype(int)
    assert image.std() > 30
    assert np.abs(image[:, :200] - image[:, 200:]).mean() > 20
    assert np.abs(image[:200] - image[200:]).mean() > 20


@pytest.fixture(scope="module")
def room_frames():
    settings = SynthSettings()
    scene = make_scene(settings)
    trajectory = make_trajectory(settings, scene)
    orb = cv2.ORB_create(2000)

    def features(index):
        color, _ = render_frame(scene, settings.camera, trajectory.world_from_cam[index])
        return orb.detectAndCompute(cv2.cvtColor(color, cv2.COLOR_BGR2GRAY), None)

    return trajectory, features


def test_orb_finds_many_features_that_match_the_same_place_only(room_frames):
    trajectory, features = room_frames
    lap_two = trajectory.lap_start_indices[1]
    positions = trajectory.world_from_cam[:, :3, 3]
    database = 100
    query = lap_two + int(
        np.argmin(np.linalg.norm(positions[lap_two:] - positions[database], axis=1))
    )
    elsewhere = database + lap_two // 2  # half a lap on, facing the other way
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)

    def ratio_matches(first, second):
        pairs = matcher.knnMatch(first[1], second[1], k=2)
        return sum(
            1 for pair in pairs if len(pair) == 2 and pair[0].distance < 0.8 * pair[1].distance
        )

    reference = features(database)
    assert len(reference[0]) >= 1000
    same_place = ratio_matches(reference, features(query))
    other_place = ratio_matches(reference, features(elsewhere))
    assert same_place > 300
    assert same_place > 5 * other_place
