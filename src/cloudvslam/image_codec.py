"""Images as they travel from a robot: JPEG, PNG or raw pixels, and back to pixels.

``jpeg`` (quality 90 by default) is what a camera driver or ROS's compressed transport sends:
lossy, so the features differ slightly from those of the original image; ``png`` is lossless
(the same features as on the robot); ``raw`` is the pixels themselves. A camera that delivers
JPEG already (``EncodedImage`` from the file) needs no encoding on the robot at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cloudvslam.errors import ConfigError, FrameError

IMAGE_CODECS = ("jpeg", "png", "raw")
JPEG_QUALITY = 90


@dataclass
class EncodedImage:
    """An image as it is sent: ``payload`` holds JPEG or PNG bytes, or the raw pixels.

    Attributes:
        codec: ``jpeg``, ``png`` or ``raw``.
        payload: The encoded bytes (or the (H, W[, 3]) uint8 pixels for ``raw``).
        shape: (H, W, 3) or (H, W) of the decoded image.
    """

    codec: str
    payload: bytes | np.ndarray
    shape: tuple[int, ...]

    @property
    def nbytes(self) -> int:
        return len(self.payload) if isinstance(self.payload, bytes) else self.payload.nbytes


def check_codec(codec: str) -> str:
    """``codec`` if it is one of ``IMAGE_CODECS``.

    Raises:
        ConfigError: For an unknown codec.
    """
    if codec not in IMAGE_CODECS:
        raise ConfigError(f"unknown image codec {codec!r}; known: {', '.join(IMAGE_CODECS)}")
    return codec


def encode_image(image: np.ndarray, codec: str, jpeg_quality: int = JPEG_QUALITY) -> EncodedImage:
    """Encode a (H, W, 3) BGR or (H, W) grey uint8 image for sending.

    Raises:
        ConfigError: For an unknown codec.
        FrameError: If the image is not a uint8 image or OpenCV cannot encode it.
    """
    check_codec(codec)
    if image is None or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
        shape = None if image is None else (image.dtype, image.shape)
        raise FrameError(f"not a uint8 grey or BGR image ({shape})")
    if codec == "raw":
        return EncodedImage(codec, np.ascontiguousarray(image), tuple(image.shape))
    if codec == "jpeg":
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    else:
        ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise FrameError(f"cannot encode a {image.shape} image as {codec}")
    return EncodedImage(codec, data.tobytes(), tuple(image.shape))


def decode_image(encoded: EncodedImage) -> np.ndarray:
    """The pixels of an ``EncodedImage``.

    Raises:
        FrameError: If the payload does not decode, or not to the announced shape.
    """
    image: np.ndarray | None
    if encoded.codec == "raw":
        image = np.asarray(encoded.payload)
    else:
        flags = cv2.IMREAD_COLOR if len(encoded.shape) == 3 else cv2.IMREAD_GRAYSCALE
        image = cv2.imdecode(np.frombuffer(encoded.payload, np.uint8), flags)
        if image is None:
            raise FrameError(
                f"cannot decode a {encoded.codec} image of {len(encoded.payload)} bytes"
            )
    if tuple(image.shape) != tuple(encoded.shape):
        raise FrameError(f"a {encoded.codec} image decoded to {image.shape}, not {encoded.shape}")
    return image
