"""Conversion between ``sensor_msgs/Image`` / ``sensor_msgs/CompressedImage`` and numpy.

Pure numpy and OpenCV, no rospy: the functions read and fill the message fields by name, so
they work on rospy messages, on messages deserialized by ``rosbags`` and on any object with
the same fields. (Debian's ``cv_bridge`` does not work with numpy 2 or OpenCV 5.)

Field meanings, from the message definition (``sensor_msgs/Image``, ROS 1 common_msgs):
``height`` rows, ``width`` columns, ``encoding`` the pixel layout, ``is_bigendian`` the byte
order of multi-byte pixels, ``step`` the length of one row in bytes (at least ``width`` times
the pixel size; rows may be padded), ``data`` ``step * height`` bytes. ``CompressedImage``
has ``format`` (``"jpeg"``, ``"png"``, or image_transport's ``"rgb8; jpeg compressed bgr8"``)
and the encoded file in ``data``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import cv2
import numpy as np

from cloudvslam.errors import FrameError


class ImageMessageError(FrameError):
    """An image message that cannot be converted (wrong size, unknown encoding, bad data)."""


@dataclass(frozen=True)
class PixelLayout:
    """How one encoding lays out a pixel: channels and the numpy type of one channel."""

    channels: int
    dtype: np.dtype


ENCODINGS: dict[str, PixelLayout] = {
    "rgb8": PixelLayout(3, np.dtype(np.uint8)),
    "bgr8": PixelLayout(3, np.dtype(np.uint8)),
    "mono8": PixelLayout(1, np.dtype(np.uint8)),
    "8UC1": PixelLayout(1, np.dtype(np.uint8)),
    "mono16": PixelLayout(1, np.dtype(np.uint16)),
    "16UC1": PixelLayout(1, np.dtype(np.uint16)),
    "32FC1": PixelLayout(1, np.dtype(np.float32)),
}
COMPRESSED_FORMATS = ("jpeg", "png")
_HOST_BIG_ENDIAN = sys.byteorder == "big"


def image_from_message(message: object, source: str = "image message") -> np.ndarray:
    """The pixels of a ``sensor_msgs/Image`` as a numpy array in the message's channel order.

    Args:
        message: An object with ``height``, ``width``, ``encoding``, ``is_bigendian``, ``step``
            and ``data`` (bytes, or a uint8 array as rosbags gives).
        source: Names the message in error messages (topic and stamp).

    Returns:
        (H, W, 3) uint8 for rgb8/bgr8, (H, W) uint8 / uint16 / float32 for the one-channel
        encodings; a copy in native byte order, owning its memory.

    Raises:
        ImageMessageError: For an unknown encoding, a zero size, a ``step`` shorter than a
            row, or ``data`` whose length is not ``step * height``.
    """
    encoding = str(message.encoding)
    if encoding not in ENCODINGS:
        raise ImageMessageError(
            f"{source}: unsupported encoding {encoding!r}; supported: {', '.join(ENCODINGS)}"
        )
    layout = ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    row_bytes = width * layout.channels * layout.dtype.itemsize
    if height <= 0 or width <= 0:
        raise ImageMessageError(f"{source}: empty image ({width}x{height})")
    if step < row_bytes:
        raise ImageMessageError(
            f"{source}: step {step} is shorter than a row of {width} {encoding} pixels "
            f"({row_bytes} bytes)"
        )
    raw = _bytes_of(message.data)
    if raw.size != step * height:
        raise ImageMessageError(
            f"{source}: {raw.size} data bytes, expected step * height = {step} * {height} = "
            f"{step * height}"
        )
    rows = raw.reshape(height, step)[:, :row_bytes]
    dtype = layout.dtype
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if message.is_bigendian else "<")
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(height, width, layout.channels)
    pixels = pixels.astype(layout.dtype, copy=True)  # native byte order, own memory
    return pixels[:, :, 0] if layout.channels == 1 else pixels


def fill_image_message(
    message: object, image: np.ndarray, encoding: str, row_padding: int = 0
) -> object:
    """Fill a ``sensor_msgs/Image`` (or any object with its fields) with ``image``.

    Args:
        message: The message to fill; ``header`` is left alone.
        image: (H, W, 3) uint8 for rgb8/bgr8 (already in that channel order), (H, W) for the
            one-channel encodings, of the encoding's type.
        encoding: One of ``ENCODINGS``.
        row_padding: Extra zero bytes at the end of every row (``step`` grows by it).

    Returns:
        ``message``, filled in little-endian byte order.

    Raises:
        ImageMessageError: If the array does not fit the encoding.
    """
    if encoding not in ENCODINGS:
        raise ImageMessageError(
            f"unsupported encoding {encoding!r}; supported: {', '.join(ENCODINGS)}"
        )
    layout = ENCODINGS[encoding]
    expected_ndim = 2 if layout.channels == 1 else 3
    if (
        image.ndim != expected_ndim
        or (layout.channels > 1 and image.shape[2] != layout.channels)
        or image.dtype != layout.dtype
    ):
        raise ImageMessageError(
            f"a {image.dtype} {image.shape} array is not a {encoding} image "
            f"({layout.channels} channel(s) of {layout.dtype})"
        )
    height, width = image.shape[:2]
    little = np.ascontiguousarray(image, dtype=layout.dtype.newbyteorder("<"))
    rows = little.view(np.uint8).reshape(height, -1)
    if row_padding:
        rows = np.concatenate([rows, np.zeros((height, row_padding), np.uint8)], axis=1)
    message.height, message.width, message.encoding = height, width, encoding
    message.is_bigendian = 0
    message.step = int(rows.shape[1])
    message.data = rows.tobytes()
    return message


def bgr_or_grey_from_message(message: object, source: str = "image message") -> np.ndarray:
    """A colour image message as the (H, W, 3) BGR or (H, W) grey uint8 image ORB takes.

    Raises:
        ImageMessageError: If the message cannot be converted or is not an 8-bit image.
    """
    pixels = image_from_message(message, source)
    if message.encoding == "rgb8":
        return cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    if pixels.dtype != np.uint8:
        raise ImageMessageError(f"{source}: {message.encoding} is not a colour or grey image")
    return pixels


def depth_from_message(message: object, source: str = "depth message") -> np.ndarray:
    """A depth image message as (H, W) float32 metres, NaN where invalid.

    32FC1 is metres already (the TUM RGB-D bags' ``/camera/depth/image``); 16UC1 / mono16 is
    millimetres with 0 invalid (the ROS depth convention, REP 118).

    Raises:
        ImageMessageError: If the message cannot be converted or is not a depth encoding.
    """
    pixels = image_from_message(message, source)
    if pixels.dtype == np.float32:
        depth = pixels.copy()
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth
    if pixels.dtype == np.uint16:
        depth = pixels.astype(np.float32) / np.float32(1000.0)
        depth[pixels == 0] = np.nan
        return depth
    raise ImageMessageError(f"{source}: {message.encoding} is not a depth encoding")


def image_from_compressed(message: object, source: str = "compressed image") -> np.ndarray:
    """Decode a ``sensor_msgs/CompressedImage`` (JPEG or PNG).

    Returns:
        (H, W, 3) uint8 BGR for colour, (H, W) uint8 or uint16 for grey / 16-bit PNG.

    Raises:
        ImageMessageError: If the format is not JPEG or PNG, or the data does not decode.
    """
    kind = compressed_kind(str(message.format))
    if kind is None:
        raise ImageMessageError(
            f"{source}: unsupported compressed format {message.format!r}; supported: jpeg, png"
        )
    raw = _bytes_of(message.data)
    image = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    if image is None:
        raise ImageMessageError(f"{source}: {len(raw)} bytes do not decode as {kind}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def compressed_kind(format_text: str) -> str | None:
    """``"jpeg"`` or ``"png"`` from a ``CompressedImage.format`` string, else None."""
    text = format_text.lower()
    if "compresseddepth" in text.replace(" ", ""):
        return None  # compressed_depth_image_transport's own header: not supported
    for kind in COMPRESSED_FORMATS:
        if kind in text or (kind == "jpeg" and "jpg" in text):
            return kind
    return None


def fill_compressed_message(
    message: object, image: np.ndarray, kind: str = "jpeg", quality: int = 90
) -> object:
    """Fill a ``sensor_msgs/CompressedImage`` with ``image`` encoded as JPEG or PNG.

    Args:
        image: (H, W, 3) uint8 BGR, (H, W) uint8, or (H, W) uint16 (PNG only).
        kind: ``"jpeg"`` or ``"png"``.
        quality: JPEG quality 1..100.

    Returns:
        ``message`` with ``format`` in image_transport's style (``"bgr8; jpeg compressed bgr8"``).

    Raises:
        ImageMessageError: For another kind, or an image the format cannot hold.
    """
    if kind not in COMPRESSED_FORMATS:
        raise ImageMessageError(f"unsupported compressed format {kind!r}; supported: jpeg, png")
    if image.ndim == 3 and image.dtype == np.uint8 and image.shape[2] == 3:
        encoding = "bgr8"
    elif image.ndim == 2 and image.dtype == np.uint8:
        encoding = "mono8"
    elif image.ndim == 2 and image.dtype == np.uint16 and kind == "png":
        encoding = "16UC1"
    else:
        raise ImageMessageError(f"{kind} cannot hold a {image.dtype} {image.shape} image")
    parameters = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if kind == "jpeg" else []
    ok, encoded = cv2.imencode(".jpg" if kind == "jpeg" else ".png", image, parameters)
    if not ok:
        raise ImageMessageError(f"OpenCV could not encode a {image.shape} image as {kind}")
    message.format = f"{encoding}; {kind} compressed {encoding}"
    message.data = encoded.tobytes()
    return message


def _bytes_of(data: object) -> np.ndarray:
    """``data`` of a message as a flat uint8 array: bytes (rospy), an array (rosbags) or a list."""
    if isinstance(data, list | tuple):
        return np.asarray(data, dtype=np.uint8)
    return np.frombuffer(data, dtype=np.uint8)
