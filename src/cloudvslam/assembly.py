"""How a localizer is put together from a database: the map loaded once, a backend started
and warmed, the localizer over it. Every front-end (CLI, ``serve``, the cloud master, ROS nodes,
a fleet) builds its localizers here, so that they all agree.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.registry import make_backend
from cloudvslam.config import FeatureSettings, LocalizationConfig
from cloudvslam.database import LandmarkDatabase, LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.features import FeatureExtractor
from cloudvslam.localization import FeatureExtraction, Localizer
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.search.task import TaskSettings
from cloudvslam.types import Camera

# A query camera fits the map's when every pixel's ray, drawn through the map's camera model,
# lands within this share of the image diagonal of that pixel (1 %: 8 px at 640 x 480). A
# recalibration of the same camera moves pixels by a few; another camera or lens, by more
# (7-Scenes' Kinect against the synthetic demo's pinhole: 15 px): most likely a map of
# somewhere else, whose every frame would be lost.
CAMERA_FIT_SHARE = 0.01


def task_settings_of(config: LocalizationConfig) -> TaskSettings:
    return TaskSettings(
        match=config.match, verify=config.verify, candidates=config.search.candidates
    )


def describe_camera(camera: Camera) -> str:
    """``640x480 fx 525.0 fy 525.0 cx 319.5 cy 239.5`` (and the distortion it has)."""
    text = (
        f"{camera.width}x{camera.height} fx {camera.fx:.1f} fy {camera.fy:.1f} "
        f"cx {camera.cx:.1f} cy {camera.cy:.1f}"
    )
    names = ("k1", "k2", "p1", "p2", "k3")
    distortion = " ".join(f"{n} {getattr(camera, n):.3g}" for n in names if getattr(camera, n))
    return f"{text} {distortion}" if distortion else text


def camera_offset_px(query: Camera, reference: Camera, steps: int = 9) -> float:
    """The largest distance (pixels) between a query pixel and where its ray lands through
    ``reference``, over a ``steps`` x ``steps`` grid that reaches the image's corners."""
    import cv2

    u, v = np.meshgrid(
        np.linspace(0.0, query.width - 1.0, steps), np.linspace(0.0, query.height - 1.0, steps)
    )
    pixels_uv = np.stack([u.ravel(), v.ravel()], axis=1)
    normalised = cv2.undistortPoints(
        pixels_uv.reshape(-1, 1, 2), query.matrix(), query.distortion
    ).reshape(-1, 2)
    rays = np.column_stack([normalised, np.ones(len(normalised))])
    landed_uv, _ = cv2.projectPoints(
        rays, np.zeros(3), np.zeros(3), reference.matrix(), reference.distortion
    )
    return float(np.max(np.linalg.norm(landed_uv.reshape(-1, 2) - pixels_uv, axis=1)))


def check_query_camera(
    query: Camera, reference: Camera, query_name: object, map_name: object
) -> None:
    """Refuse queries from a camera unlike the map's: another image size, or a model that
    moves pixels by more than ``CAMERA_FIT_SHARE`` of the image diagonal.

    Raises:
        ConfigError: Naming both cameras, and the flag that localizes anyway.
    """
    mine, theirs = describe_camera(query), describe_camera(reference)
    prefix = f"{query_name}: its camera ({mine}) does not fit the map {map_name}'s ({theirs})"
    advice = "pass --any-camera to localize anyway"
    if (query.width, query.height) != (reference.width, reference.height):
        raise ConfigError(f"{prefix}: another image size; {advice}")
    bound_px = CAMERA_FIT_SHARE * float(np.hypot(query.width, query.height))
    offset_px = camera_offset_px(query, reference)
    if offset_px > bound_px:
        raise ConfigError(
            f"{prefix}: a pixel's ray lands up to {offset_px:.0f} px away through the map's "
            f"camera (more than {bound_px:.0f} px); {advice}"
        )


def map_camera(database_path: Path) -> Camera | None:
    """The colour camera a database was built from (None: an empty database).

    Raises:
        DatabaseError: If the file is missing, corrupt or of another version.
    """
    with LandmarkDatabase(database_path) as database:
        return None if database.rig is None else database.rig.color


@dataclass
class LoadedMap:
    """What a localizer needs from a database, loaded once."""

    landmark_map: LandmarkMap
    extractor: FeatureExtractor
    retriever: Retriever | None
    feature_settings: FeatureSettings


def load_map(database_path: Path) -> LoadedMap:
    """Landmarks, the feature extractor with the database's settings, and its retriever.

    Raises:
        DatabaseError: If the file is missing, corrupt or of another version.
    """
    with LandmarkDatabase(database_path) as database:
        feature_settings = database.feature_settings
        retriever = Retriever.from_database(database)
    return LoadedMap(
        LandmarkMap.load(database_path),
        FeatureExtractor.from_settings(feature_settings),
        retriever,
        feature_settings,
    )


@contextlib.contextmanager
def started_backend(
    config: LocalizationConfig, database_path: Path, loaded: LoadedMap
) -> Iterator[SearchBackend]:
    """The configured backend, every worker warmed by a first task; closed on exit."""
    backend = make_backend(
        config.backend, database_path, task_settings_of(config), loaded.landmark_map
    )
    try:
        backend.warm_up(loaded.landmark_map)
        yield backend
    finally:
        backend.close()


def make_localizer(
    loaded: LoadedMap,
    config: LocalizationConfig,
    backend: SearchBackend,
    extractor: FeatureExtraction | None = None,
) -> Localizer:
    """The localizer every front-end (CLI, ROS node, tests) uses, so that they agree."""
    return Localizer.from_config(
        loaded.landmark_map, backend, extractor or loaded.extractor, config, loaded.retriever
    )
