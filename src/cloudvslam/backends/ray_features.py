"""The robot/cloud split: where ORB runs, and what crosses the robot's link per frame.

``extract_on="robot"`` (the default, the split the paper found best): the process that reads
the frames runs ORB and sends only keypoints and descriptors, about 2000 x (8 + 32) bytes.
``extract_on="cloud"``: it sends the image to a ``FeatureService`` actor on the cluster, which
decodes it and runs ORB with the database's settings, and gets the features back (the master,
which ranks candidates and computes the pose, runs in the same process as the robot side).

Images are sent ``jpeg`` (quality 90, what a camera driver or ROS's compressed transport
sends; lossy, so the features differ slightly from those of the original image), ``png``
(lossless: the same features as on the robot, so the same results) or ``raw`` (BGR bytes).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import cv2
import numpy as np
import ray

from cloudvslam.backends.ray_runtime import ACTOR_PREFIX, NAMESPACE
from cloudvslam.backends.ray_worker import WORKER_ENV
from cloudvslam.config import FeatureSettings
from cloudvslam.errors import ConfigError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.types import Features

logger = logging.getLogger(__name__)

IMAGE_CODECS = ("jpeg", "png", "raw")
JPEG_QUALITY = 90
EXTRACT_TIMEOUT_S = 10.0


@dataclass
class EncodedImage:
    """An image as it is sent: ``payload`` holds JPEG or PNG bytes, or the raw pixels."""

    codec: str
    payload: bytes | np.ndarray
    shape: tuple[int, ...]


def encode_image(image: np.ndarray, codec: str, jpeg_quality: int = JPEG_QUALITY) -> EncodedImage:
    """Encode a (H, W, 3) BGR or (H, W) grey uint8 image for sending.

    Raises:
        ConfigError: For an unknown codec.
        FrameError: If OpenCV cannot encode the image.
    """
    if codec == "raw":
        return EncodedImage(codec, np.ascontiguousarray(image), image.shape)
    if codec == "jpeg":
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    elif codec == "png":
        ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ConfigError(f"unknown image codec {codec!r}; known: {', '.join(IMAGE_CODECS)}")
    if not ok:
        raise FrameError(f"cannot encode a {image.shape} image as {codec}")
    return EncodedImage(codec, data.tobytes(), image.shape)


def decode_image(encoded: EncodedImage) -> np.ndarray:
    """The pixels of an ``EncodedImage``.

    Raises:
        FrameError: If the payload does not decode.
    """
    if encoded.codec == "raw":
        return np.asarray(encoded.payload)
    flags = cv2.IMREAD_COLOR if len(encoded.shape) == 3 else cv2.IMREAD_GRAYSCALE
    image = cv2.imdecode(np.frombuffer(encoded.payload, np.uint8), flags)
    if image is None:
        raise FrameError(f"cannot decode a {encoded.codec} image of {len(encoded.payload)} bytes")
    return image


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
        name=f"{ACTOR_PREFIX}-{run_id}-features",
        namespace=NAMESPACE,
        runtime_env={"env_vars": WORKER_ENV},
    ).remote(feature_settings.model_dump())


class CloudFeatureExtractor:
    """Stands in for ``FeatureExtractor`` in the ``Localizer``: ``extract`` ships the image.

    When the service cannot answer in ``timeout_s`` (dead, restarting, unreachable) the frame
    is extracted here instead, with a warning, so that no frame is lost to it.

    Args:
        service: A ``FeatureService`` actor handle.
        codec: ``jpeg``, ``png`` or ``raw``.
        backend: The ``RayBackend``; its ``wire`` statistics count the bytes.
        feature_settings: The database's ORB settings (for the local fallback).
    """

    def __init__(
        self,
        service,
        codec: str,
        backend,
        feature_settings: FeatureSettings,
        timeout_s: float = EXTRACT_TIMEOUT_S,
        jpeg_quality: int = JPEG_QUALITY,
    ) -> None:
        if codec not in IMAGE_CODECS:
            raise ConfigError(f"unknown image codec {codec!r}; known: {', '.join(IMAGE_CODECS)}")
        self.codec = codec
        self._service = service
        self._backend = backend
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
        from cloudvslam.backends.ray_backend import wire_bytes

        if image is None or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
            shape = None if image is None else (image.dtype, image.shape)
            raise FrameError(f"{source}: not a uint8 grey or BGR image ({shape})")
        encoded = encode_image(image, self.codec, self._jpeg_quality)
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
        wire = self._backend.wire
        wire.image_bytes += wire_bytes(encoded)
        wire.features_back_bytes += wire_bytes(features)
        return features

    def _extract_here(self, image: np.ndarray, source: str, error: Exception) -> Features:
        logger.warning("%s: cloud extraction failed (%s); extracting locally", source, error)
        self.local_fallbacks += 1
        if self._local is None:
            self._local = FeatureExtractor.from_settings(self._feature_settings)
        return self._local.extract(image, source=source)
