"""The master in the cloud: one session per robot, each with its own localizer.

The paper's master subscribes to the robot's image topic: it extracts the features, runs the
rounds on the workers and sends back the pose. A ``MasterSession`` is that for one robot: its
own prior, its own feature extractor (OpenCV's ORB is not shared between threads), the camera
each frame says it was taken with. Sessions share the map and the backend (whose round engine
keeps their rounds apart), so several robots of different cameras are served at once without
disturbing each other's state.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
from dataclasses import dataclass

from cloudvslam.assembly import LoadedMap, make_localizer
from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import LocalizationConfig
from cloudvslam.errors import FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.image_codec import decode_image
from cloudvslam.localization import Localizer
from cloudvslam.remote.protocol import FrameMessage
from cloudvslam.types import Frame, LocalizationResult, QueryFeatures, Status

logger = logging.getLogger(__name__)

_SESSION_NUMBERS = itertools.count(1)


@dataclass
class SessionStats:
    """What one robot's session did."""

    frames: int = 0
    localized: int = 0
    refused: int = 0
    bytes_in: int = 0
    bytes_out: int = 0


class MasterSession:
    """Localizes one robot's frames, in the order they come.

    Args:
        loaded: The map, shared by every session.
        config: Localization settings (the robot's deadline comes with each frame).
        backend: The backend, shared by every session.
        robot: The robot's name, for logs.
    """

    def __init__(
        self, loaded: LoadedMap, config: LocalizationConfig, backend: SearchBackend, robot: str
    ) -> None:
        self.number = next(_SESSION_NUMBERS)
        self.robot = robot
        self.stats = SessionStats()
        self.localizer: Localizer = make_localizer(
            loaded, config, backend, FeatureExtractor.from_settings(loaded.feature_settings)
        )
        self._lock = threading.Lock()

    def handle(self, message: FrameMessage) -> LocalizationResult:
        """The result of one frame; a frame that cannot be decoded is an error result."""
        with self._lock:  # one frame of a robot at a time: the next one needs this one's prior
            started = time.perf_counter()
            deadline_s = None if message.deadline_ms is None else message.deadline_ms / 1e3
            if message.features is not None:
                query = QueryFeatures(
                    message.frame_index,
                    message.timestamp_ns,
                    message.camera,
                    message.features,
                    message.keypoint_depth_m,
                )
                result = self.localizer.localize_features(query, deadline_s, message.use_prior)
                result.timings_ms["total"] = (time.perf_counter() - started) * 1e3
            else:
                assert message.image is not None
                try:
                    image = decode_image(message.image)
                except FrameError as error:
                    return LocalizationResult(
                        message.frame_index,
                        message.timestamp_ns,
                        Status.ERROR,
                        message=f"{self.robot} frame {message.frame_index}: {error}",
                    )
                decoded = time.perf_counter()
                frame = Frame(
                    message.frame_index,
                    message.timestamp_ns,
                    image,
                    message.camera,
                    depth_m=message.depth_m,
                    source=f"{self.robot} frame {message.frame_index}",
                )
                remaining = None if deadline_s is None else deadline_s - (decoded - started)
                result = self.localizer.localize(frame, remaining, message.use_prior)
                result.timings_ms["decode"] = (decoded - started) * 1e3
            self.stats.frames += 1
            self.stats.localized += result.status is Status.OK
            return result
