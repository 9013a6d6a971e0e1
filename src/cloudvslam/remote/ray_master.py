"""The master on the cluster: ``--backend ray --extract-on cloud`` leaves the robot only its
camera, the encoding and one call per frame.

The driver (the robot's ``cloudvslam localize``) ships the map once through the object store
and starts a ``CloudMaster`` actor on a cluster node. The actor runs what ``cloudvslam serve``
runs for one robot (``remote.master.MasterSession``): it decodes each image, extracts ORB,
runs the rounds on the cluster's search workers (a ``RayTransport`` of its own) and computes
the pose. Per frame the robot JPEG-encodes the image (or sends its camera's JPEG as it is)
and makes one actor call; a few calls are in flight at once (``in_flight``), so the link's
latency overlaps the master's work. Results come back in the order the frames were sent.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ray

from cloudvslam.backends.ray.deploy import job_runtime_env, runtime_env
from cloudvslam.backends.ray.runtime import ACTOR_PREFIX, NAMESPACE, RayConnection, connect
from cloudvslam.config import FeatureSettings, LocalizationConfig
from cloudvslam.database.landmark_map import LandmarkMap
from cloudvslam.errors import BackendError, FrameError
from cloudvslam.image_codec import check_codec
from cloudvslam.playback import Waker
from cloudvslam.remote.protocol import decode_result, encode_frame, encode_result, frame_message
from cloudvslam.retrieval.retriever import Retriever
from cloudvslam.types import Frame, LocalizationResult, Status

logger = logging.getLogger(__name__)

START_TIMEOUT_S = 300.0


@dataclass
class MapPackage:
    """What the master needs of the database, as one object-store value."""

    landmark_map: LandmarkMap
    retriever: Retriever | None
    feature_settings: FeatureSettings


@ray.remote(num_cpus=0, max_restarts=0, max_task_retries=0)
class CloudMaster:
    """One robot's master on the cluster (calls run one at a time, in the order sent)."""

    def __init__(self, package: MapPackage, config: dict, robot: str) -> None:
        from cloudvslam.assembly import LoadedMap, task_settings_of
        from cloudvslam.backends.registry import make_backend
        from cloudvslam.features import FeatureExtractor
        from cloudvslam.remote.master import MasterSession

        settings = LocalizationConfig.model_validate(config)
        loaded = LoadedMap(
            package.landmark_map,
            FeatureExtractor.from_settings(package.feature_settings),
            package.retriever,
            package.feature_settings,
        )
        # The search workers: a transport of the master's own, on this same cluster.
        self._backend = make_backend(
            settings.backend, Path("in-memory"), task_settings_of(settings), loaded.landmark_map
        )
        self._backend.warm_up(loaded.landmark_map)
        self._session = MasterSession(loaded, settings, self._backend, robot)
        self._welcome = {
            "node": ray.util.get_node_ip_address(),
            "backend": self._backend.name,
            "workers": self._backend.workers,
            "landmarks": len(loaded.landmark_map),
            "pose_mode": self._session.localizer.pose_mode.value,
        }

    def ready(self) -> dict:
        return dict(self._welcome)

    def localize(self, frame: bytes) -> bytes:
        from cloudvslam.remote.protocol import decode_frame

        message = decode_frame(frame)
        return encode_result(self._session.handle(message), message.sent_ns, self._session.number)

    def describe(self) -> dict:
        return {**self._welcome, "search": self._backend.describe()}

    def close(self) -> None:
        self._backend.close()


class RayCloudMaster:
    """The robot's side of a ``CloudMaster``: a ``playback.FrameProcessor``.

    Args:
        package: The map, shipped once.
        config: Localization settings (the master's search workers use ``config.backend``).
        waker: Notified when a result comes back.

    Raises:
        BackendError: If the cluster cannot be reached or the master does not start.
    """

    def __init__(self, package: MapPackage, config: LocalizationConfig, waker: Waker) -> None:
        backend = config.backend
        self.window = backend.in_flight
        self.codec = check_codec(backend.image_codec)
        self._waker = waker
        self._connection: RayConnection | None = connect(
            backend.address, runtime_env=job_runtime_env()
        )
        self._in_flight: deque[tuple[Any, Frame, float]] = deque()
        self._failed: list[LocalizationResult] = []
        self._lock = threading.Lock()
        self.bytes_up = 0
        self.bytes_down = 0
        try:
            self._master = CloudMaster.options(  # type: ignore[attr-defined]
                name=f"{ACTOR_PREFIX}-master-{time.time_ns()}",
                namespace=NAMESPACE,
                runtime_env=runtime_env(),
                scheduling_strategy="DEFAULT",
            ).remote(ray.put(package), config.model_dump(mode="json"), "ray-driver")
            self.welcome = ray.get(self._master.ready.remote(), timeout=START_TIMEOUT_S)
        except (ray.exceptions.RayError, TimeoutError) as error:
            self.close()
            raise BackendError(f"the master on the cluster did not start: {error}") from None
        logger.info("master on %s", self.welcome["node"])

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None:
        started = time.perf_counter()
        try:
            message = frame_message(frame, deadline_s, use_prior, self.codec)
        except FrameError as error:
            with self._lock:
                self._failed.append(
                    LocalizationResult(
                        frame.index, frame.timestamp_ns, Status.ERROR, message=str(error)
                    )
                )
            self._waker.notify()
            return
        body = encode_frame(message)
        self.bytes_up += len(body)
        ref = self._master.localize.remote(body)
        frame_ms = (time.perf_counter() - started) * 1e3
        with self._lock:
            self._in_flight.append((ref, frame, frame_ms))
        ref.future().add_done_callback(lambda _: self._waker.notify())

    def collect(self) -> list[LocalizationResult]:
        with self._lock:
            done, self._failed = self._failed, []
            while self._in_flight:
                ref, frame, frame_ms = self._in_flight[0]
                ready, _ = ray.wait([ref], timeout=0)
                if not ready:
                    break
                self._in_flight.popleft()
                try:
                    body = ray.get(ref)
                    self.bytes_down += len(body)
                    result, _ = decode_result(body)
                    result.timings_ms["robot"] = frame_ms
                except ray.exceptions.RayError as error:
                    result = LocalizationResult(
                        frame.index, frame.timestamp_ns, Status.ERROR, message=f"master: {error}"
                    )
                done.append(result)
        return done

    def describe(self) -> dict:
        master = {}
        with contextlib.suppress(ray.exceptions.RayError, AttributeError):
            master = ray.get(self._master.describe.remote(), timeout=30)
        return {
            "backend": "ray",
            "master": master,
            "extract_on": "cloud",
            "image_codec": self.codec,
            "in_flight": self.window,
            "bytes_up": self.bytes_up,
            "bytes_down": self.bytes_down,
        }

    def close(self) -> None:
        master = getattr(self, "_master", None)
        if master is not None:
            with contextlib.suppress(ray.exceptions.RayError):
                ray.get(master.close.remote(), timeout=60)
            with contextlib.suppress(Exception):
                ray.kill(master, no_restart=True)
        if self._connection is not None:
            self._connection.disconnect()
            self._connection = None
