"""How a localizer is put together from a database: the map loaded once, a backend started
and warmed, the localizer over it. Every front-end (CLI, ``serve``, the cloud master, ROS nodes,
a fleet) builds its localizers here, so that they all agree.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.backends.base import SearchBackend
from cloudvslam.backends.registry import make_backend
from cloudvslam.config import FeatureSettings, LocalizationConfig
from cloudvslam.database import LandmarkDatabase, LandmarkMap
from cloudvslam.features import FeatureExtractor
from cloudvslam.localization import FeatureExtraction, Localizer
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.search.task import TaskSettings


def task_settings_of(config: LocalizationConfig) -> TaskSettings:
    return TaskSettings(
        match=config.match, verify=config.verify, candidates=config.search.candidates
    )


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
