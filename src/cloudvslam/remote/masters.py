"""The explicit registry of masters in the cloud: where the whole localization runs while
the robot only sends frames. ``remote`` is ``cloudvslam serve`` over TCP; ``ray`` (with
``extract_on = cloud``) a master actor on the cluster. Each factory imports its master when
called.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from cloudvslam.config import LocalizationConfig
from cloudvslam.database import LandmarkMap
from cloudvslam.errors import ConfigError
from cloudvslam.playback import Waker
from cloudvslam.types import Frame, LocalizationResult


class CloudMaster(Protocol):
    """A master in the cloud, as the robot sees it: a frame processor with a welcome."""

    window: int
    welcome: dict

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None: ...

    def collect(self) -> list[LocalizationResult]: ...

    def describe(self) -> dict: ...

    def close(self) -> None: ...


CloudMasterFactory = Callable[[LocalizationConfig, Path | None, Waker], tuple[CloudMaster, dict]]


def _remote_master(
    config: LocalizationConfig, database: Path | None, waker: Waker
) -> tuple[CloudMaster, dict]:
    from cloudvslam.remote.client import RemoteMaster
    from cloudvslam.remote.security import ClientTls, read_token

    backend = config.backend
    assert backend.address is not None  # checked by BackendSettings
    tls = None
    if backend.uses_tls:
        tls = ClientTls(
            ca=None if backend.tls_ca is None else Path(backend.tls_ca),
            pin_sha256=backend.tls_pin_sha256,
            cert=None if backend.tls_cert is None else Path(backend.tls_cert),
            key=None if backend.tls_key is None else Path(backend.tls_key),
        )
    master = RemoteMaster(
        backend.address,
        extract_on=backend.extract_on,
        image_codec=backend.image_codec,
        window=backend.in_flight,
        waker=waker,
        answer_timeout_s=backend.answer_timeout_s,
        connect_timeout_s=backend.connect_timeout_s,
        token=read_token(backend.token_file),
        tls=tls,
    )
    return master, master.feature_settings.model_dump()


def _ray_master(
    config: LocalizationConfig, database: Path | None, waker: Waker
) -> tuple[CloudMaster, dict]:
    from cloudvslam.database.store import LandmarkDatabase
    from cloudvslam.remote.ray_master import MapPackage, RayCloudMaster
    from cloudvslam.retrieval.retriever import Retriever

    if database is None:
        raise ConfigError("the ray backend needs --db (the driver ships the map to the cluster)")
    with LandmarkDatabase(database) as store:
        feature_settings = store.feature_settings
        retriever = Retriever.from_database(store)
    package = MapPackage(LandmarkMap.load(database), retriever, feature_settings)
    return RayCloudMaster(package, config, waker), feature_settings.model_dump()


# Where the whole localization runs in the cloud: `remote` always, `ray` with extract_on=cloud.
CLOUD_MASTERS: dict[str, CloudMasterFactory] = {"remote": _remote_master, "ray": _ray_master}


def wants_cloud_master(config: LocalizationConfig) -> bool:
    """Whether a run sends frames to a master in the cloud instead of localizing here."""
    return config.backend.name == "remote" or config.backend.extract_on == "cloud"


def make_cloud_master(
    config: LocalizationConfig, database: Path | None, waker: Waker
) -> tuple[CloudMaster, dict]:
    """Start the configured master in the cloud; returns it and the map's feature settings.

    Raises:
        ConfigError: If the backend has no cloud master.
        BackendError: If the master cannot be reached or started.
    """
    factory = CLOUD_MASTERS.get(config.backend.name)
    if factory is None:
        raise ConfigError(
            f"the {config.backend.name} backend has no master in the cloud; extract_on=cloud "
            f"needs one of {', '.join(CLOUD_MASTERS)}"
        )
    return factory(config, database, waker)
