"""The explicit registry of backends (where the search rounds run): name -> factory.

Each factory imports its transport when called, so that importing the registry imports
neither Ray nor ROS; transports import ``backends.base``, never this module. The ROS
transports are registered from above (``register_backend``): this package imports no
front-end.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import BackendSettings
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.search.task import TaskSettings

BackendFactory = Callable[[BackendSettings, Path, TaskSettings, LandmarkMap], SearchBackend]


def _inline(
    settings: BackendSettings, database: Path, task_settings: TaskSettings, landmarks: LandmarkMap
) -> SearchBackend:
    from cloudvslam.backends.inline import inline_backend

    return inline_backend(landmarks, task_settings)


def _process(
    settings: BackendSettings, database: Path, task_settings: TaskSettings, landmarks: LandmarkMap
) -> SearchBackend:
    from cloudvslam.backends.process import ProcessTransport

    transport = ProcessTransport(
        landmarks, task_settings, settings.workers, hung_after_s=settings.hung_after_s
    )
    return SearchBackend(transport)


def _ray(
    settings: BackendSettings, database: Path, task_settings: TaskSettings, landmarks: LandmarkMap
) -> SearchBackend:
    from cloudvslam.backends.ray.transport import RayTransport

    transport = RayTransport.from_settings(settings, database, task_settings, landmarks)
    return SearchBackend(transport, networked=True)


# Explicit registry: backend name -> factory. Factories import their transport when called,
# so that importing the registry imports neither Ray nor ROS. The ROS transports (``ros``,
# ``ros2``) live in the front-end packages, which import this one: they are added by the
# command line (``cloudvslam.cli``), above both, with ``register_backend``.
BACKENDS: dict[str, BackendFactory] = {
    "inline": _inline,
    "process": _process,
    "ray": _ray,
}


def register_backend(name: str, factory: BackendFactory) -> None:
    """Make ``factory`` the backend called ``name`` (a front-end's transport)."""
    BACKENDS[name] = factory


def make_backend(
    settings: BackendSettings,
    database_path: Path,
    task_settings: TaskSettings,
    landmark_map: LandmarkMap | None = None,
) -> SearchBackend:
    """Start the backend named in ``settings``.

    Args:
        settings: Backend name, worker count, cluster address.
        database_path: The database the workers load (where they read it themselves).
        task_settings: Matching and verification settings for the workers.
        landmark_map: The map, already loaded by the caller (read from the database if None).

    Raises:
        ConfigError: For an unknown backend name, or one whose optional dependency is missing.
        BackendError: If the backend cannot start.
    """
    factory = BACKENDS.get(settings.name)
    if factory is None:
        raise ConfigError(f"unknown backend {settings.name!r}; known: {', '.join(BACKENDS)}")
    if landmark_map is None:
        landmark_map = LandmarkMap.load(Path(database_path))
    try:
        return factory(settings, Path(database_path), task_settings, landmark_map)
    except ImportError as error:
        raise ConfigError(
            f"backend {settings.name!r} needs a package that is not installed ({error.name})"
        ) from None
