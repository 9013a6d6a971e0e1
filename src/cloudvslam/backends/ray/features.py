"""The robot/cloud split on Ray: where ORB runs, and what crosses the robot's link per frame.

``extract_on="robot"`` (the default): the process that reads the frames runs ORB and sends
only keypoints and descriptors, about 2000 x (8 + 32) bytes. ``extract_on="cloud"``: it sends
the image (``image_codec``) to a ``FeatureService`` actor on the cluster, which decodes it and
runs ORB with the database's settings, and gets the features back.
"""

from __future__ import annotations

import logging
import os
import pickle
from dataclasses import dataclass

import cv2
import numpy as np
import ray

from cloudvslam.backends.ray.deploy import runtime_env
from cloudvslam.backends.ray.runtime import ACTOR_PREFIX, NAMESPACE
from cloudvslam.backends.ray.worker import WORKER_ENV
from cloudvslam.config import FeatureSettings
from cloudvslam.errors import FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.image_codec import (
    JPEG_QUALITY,
    EncodedImage,
    check_codec,
    decode_image,
    encode_image,
)
from cloudvslam.types import Features

logger = logging.getLogger(__name__)

EXTRACT_TIMEOUT_S = 10.0


def wire_bytes(value: object) -> int:
    """Bytes of ``value`` as Ray ships it: pickle protocol 5 with numpy buffers out of band."""
    buffers: list[pickle.PickleBuffer] = []
    inband = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    return len(inband) + sum(buffer.raw().nbytes for buffer in buffers)


@dataclass
class WireStats:
    """What crossed the wire from the master per frame.

    Attributes:
        extract_on: ``robot`` (features are sent) or ``cloud`` (images are sent).
        frames: Frames whose query went to the cluster.
        query_bytes: Serialized query features sent to the workers, summed (once per frame).
        image_bytes: Encoded images sent for cloud extraction, summed.
        features_back_bytes: Features returned to the master by cloud extraction, summed.
        last_frame: (index, stamp) of the last frame counted.
    """

    extract_on: str = "robot"
    frames: int = 0
    query_bytes: int = 0
    image_bytes: int = 0
    features_back_bytes: int = 0
    last_frame: tuple[int, int] | None = None

    def to_dict(self) -> dict:
        per_frame = max(1, self.frames)
        up = self.query_bytes + (self.image_bytes if self.extract_on == "cloud" else 0)
        return {
            "extract_on": self.extract_on,
            "frames": self.frames,
            "master_to_cloud_bytes_per_frame": up / per_frame,
            "cloud_to_master_bytes_per_frame": self.features_back_bytes / per_frame,
            "query_features_bytes_per_frame": self.query_bytes / per_frame,
            "image_bytes_per_frame": self.image_bytes / per_frame,
            "features_back_bytes_per_frame": self.features_back_bytes / per_frame,
        }


@ray.remote(num_cpus=0, max_restarts=-1, max_task_retries=0)
class FeatureService:
    """ORB extraction on the cluster, with the database's feature settings."""

    def __init__(self, feature_settings: dict) -> None:
        os.environ.update(WORKER_ENV)
        cv2.setNumThreads(1)
        self._extractor = FeatureExtractor(**feature_settings)

    def ready(self) -> str:
        return ray.util.get_node_ip_address()

    def extract(self, encoded: EncodedImage, source: str) -> Features:
        return self._extractor.extract(decode_image(encoded), source=source)


def start_feature_service(feature_settings: FeatureSettings, run_id: str):
    """Start the extraction actor of one run (Ray restarts it if it dies)."""
    return FeatureService.options(
        name=f"{ACTOR_PREFIX}-{run_id}-features", namespace=NAMESPACE, runtime_env=runtime_env()
    ).remote(feature_settings.model_dump())


class CloudFeatureExtractor:
    """Stands in for ``FeatureExtractor`` in the ``Localizer``: ``extract`` ships the image.

    When the service cannot answer in ``timeout_s`` (dead, restarting, unreachable) the frame
    is extracted here instead, with a warning, so that no frame is lost to it.

    Args:
        service: A ``FeatureService`` actor handle.
        codec: ``jpeg``, ``png`` or ``raw``.
        wire: Statistics that count the bytes sent and received.
        feature_settings: The database's ORB settings (for the local fallback).
    """

    def __init__(
        self,
        service,
        codec: str,
        wire: WireStats,
        feature_settings: FeatureSettings,
        timeout_s: float = EXTRACT_TIMEOUT_S,
        jpeg_quality: int = JPEG_QUALITY,
    ) -> None:
        self.codec = check_codec(codec)
        self._service = service
        self._wire = wire
        self._feature_settings = feature_settings
        self._timeout_s = timeout_s
        self._jpeg_quality = jpeg_quality
        self._local: FeatureExtractor | None = None
        self.local_fallbacks = 0

    def extract(self, image: np.ndarray, source: str = "image") -> Features:
        """ORB features of ``image``, computed on the cluster.

        Raises:
            FrameError: If the image is not a uint8 image, or does not decode on the cluster.
        """
        try:
            encoded = encode_image(image, self.codec, self._jpeg_quality)
        except FrameError as error:
            raise FrameError(f"{source}: {error}") from None
        try:
            features = ray.get(
                self._service.extract.remote(encoded, source), timeout=self._timeout_s
            )
        except ray.exceptions.RayTaskError as error:
            if isinstance(error.cause, FrameError):
                raise FrameError(str(error.cause)) from None
            return self._extract_here(image, source, error)
        except ray.exceptions.RayError as error:
            return self._extract_here(image, source, error)
        self._wire.image_bytes += wire_bytes(encoded)
        self._wire.features_back_bytes += wire_bytes(features)
        return features

    def _extract_here(self, image: np.ndarray, source: str, error: Exception) -> Features:
        logger.warning("%s: cloud extraction failed (%s); extracting locally", source, error)
        self.local_fallbacks += 1
        if self._local is None:
            self._local = FeatureExtractor.from_settings(self._feature_settings)
        return self._local.extract(image, source=source)
