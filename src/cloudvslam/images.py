"""Conversion between ``sensor_msgs/Image`` / ``sensor_msgs/CompressedImage`` and numpy.

Pure numpy and OpenCV, no ROS: the functions read and fill the message fields by name, so
they work on rospy (ROS 1) and rclpy (ROS 2) messages, on messages deserialized by ``rosbags``
and on any object with the same fields; the bag readers and both ROS front-ends share them.
(Debian's ``cv_bridge`` does not work with numpy 2 or OpenCV 5; ROS 2's is not a wheel.)

Field meanings, from the message definition (``sensor_msgs/Image``, the same in ROS 1 and 2):
``height`` rows, ``width`` columns, ``encoding`` the pixel layout, ``is_bigendian`` the byte
order of multi-byte pixels, ``step`` the length of one row in bytes (at least ``width`` times
the pixel size; rows may be padded), ``data`` ``step * height`` bytes. ``CompressedImage``
has ``format`` (``"jpeg"``, ``"png"``, or image_transport's ``"rgb8; jpeg compressed bgr8"``)
and the encoded file in ``data``.
"""

from __future__ import annotations

import struct
import sys
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, cast

import cv2
import numpy as np

from cloudvslam.errors import FrameError


class ImageMessageError(FrameError):
    """An image message that cannot be converted (wrong size, unknown encoding, bad data)."""


class ImageFields(Protocol):
    """The ``sensor_msgs/Image`` fields that ``fill_image_message`` writes."""

    height: int
    width: int
    encoding: str
    is_bigendian: int
    step: int
    data: Any  # bytes (rospy), a uint8 array (rosbags), an array.array (rclpy)


class CompressedImageFields(Protocol):
    """The ``sensor_msgs/CompressedImage`` fields that ``fill_compressed_message`` writes."""

    format: str
    data: Any  # as in ImageFields


ImageT = TypeVar("ImageT", bound=ImageFields)
CompressedImageT = TypeVar("CompressedImageT", bound=CompressedImageFields)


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
MAX_PIXELS = 1 << 28  # 268 megapixels: larger images are refused, not allocated
# JPEG start-of-frame markers (SOF0..SOF15 without DHT 0xC4, JPG 0xC8, DAC 0xCC).
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_HOST_BIG_ENDIAN = sys.byteorder == "big"


def write_image(path: object, image: np.ndarray, parameters: list[int] | None = None) -> None:
    """Write an image file as OpenCV encodes it (the format from the name's suffix).

    Raises:
        OSError: If the file could not be written (``cv2.imwrite`` says so only by returning
            False: a full disk, a file-size limit, a missing folder).
    """
    if not cv2.imwrite(str(path), image, parameters or []):
        raise OSError(f"could not write the image {path}")


def image_from_message(message: object, source: str = "image message") -> np.ndarray:
    """The pixels of a ``sensor_msgs/Image`` as a numpy array in the message's channel order.

    Args:
        message: An object with ``height``, ``width``, ``encoding``, ``is_bigendian``, ``step``
            and ``data`` (bytes as rospy gives, a uint8 array as rosbags gives, or an
            ``array.array('B')`` as rclpy gives).
        source: Names the message in error messages (topic and stamp).

    Returns:
        (H, W, 3) uint8 for rgb8/bgr8, (H, W) uint8 / uint16 / float32 for the one-channel
        encodings; a copy in native byte order, owning its memory.

    Raises:
        ImageMessageError: For an unknown encoding, a zero size, a ``step`` shorter than a
            row, or ``data`` whose length is not ``step * height``.
    """
    encoding = _text_field(message, "encoding", source)
    if encoding not in ENCODINGS:
        raise ImageMessageError(
            f"{source}: unsupported encoding {encoding[:40]!r}; supported: {', '.join(ENCODINGS)}"
        )
    layout = ENCODINGS[encoding]
    height, width, step = (
        _size_field(message, name, source) for name in ("height", "width", "step")
    )
    row_bytes = width * layout.channels * layout.dtype.itemsize
    if height <= 0 or width <= 0:
        raise ImageMessageError(f"{source}: empty image ({width}x{height})")
    if step < row_bytes:
        raise ImageMessageError(
            f"{source}: step {step} is shorter than a row of {width} {encoding} pixels "
            f"({row_bytes} bytes)"
        )
    raw = _bytes_of(getattr(message, "data", None), source)
    if raw.size != step * height:
        raise ImageMessageError(
            f"{source}: {raw.size} data bytes, expected step * height = {step} * {height} = "
            f"{step * height}"
        )
    rows = raw.reshape(height, step)[:, :row_bytes]
    dtype = layout.dtype
    if dtype.itemsize > 1:
        big_endian = getattr(message, "is_bigendian", 0)
        if not isinstance(big_endian, int | np.integer):
            raise ImageMessageError(f"{source}: is_bigendian {str(big_endian)[:40]!r} is not 0/1")
        dtype = dtype.newbyteorder(">" if big_endian else "<")
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(height, width, layout.channels)
    pixels = pixels.astype(layout.dtype, copy=True)  # native byte order, own memory
    return pixels[:, :, 0] if layout.channels == 1 else pixels


def fill_image_message(
    message: ImageT, image: np.ndarray, encoding: str, row_padding: int = 0
) -> ImageT:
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
    encoding = _text_field(message, "encoding", source)  # checked by image_from_message
    if encoding == "rgb8":
        return cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)
    if pixels.dtype != np.uint8:
        raise ImageMessageError(f"{source}: {encoding} is not a colour or grey image")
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
    encoding = _text_field(message, "encoding", source)  # checked by image_from_message
    raise ImageMessageError(f"{source}: {encoding} is not a depth encoding")


def image_from_compressed(message: object, source: str = "compressed image") -> np.ndarray:
    """Decode a ``sensor_msgs/CompressedImage`` (JPEG or PNG).

    Returns:
        (H, W, 3) uint8 BGR for colour, (H, W) uint8 or uint16 for grey / 16-bit PNG.

    Raises:
        ImageMessageError: If the format is not JPEG or PNG, or the data does not decode.
    """
    format_text = _text_field(message, "format", source)
    kind = compressed_kind(format_text)
    if kind is None:
        raise ImageMessageError(
            f"{source}: unsupported compressed format {format_text[:40]!r}; supported: jpeg, png"
        )
    raw = _bytes_of(getattr(message, "data", None), source)
    size = encoded_image_size(raw)
    if size is not None and (size[0] * size[1] > MAX_PIXELS or 0 in size):
        raise ImageMessageError(
            f"{source}: the {kind} data declares {size[0]}x{size[1]} pixels (at most "
            f"{MAX_PIXELS} decoded)"
        )
    try:
        image = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED) if raw.size else None
    except cv2.error:
        image = None
    if image is None or image.size == 0:
        raise ImageMessageError(f"{source}: {len(raw)} bytes do not decode as {kind}")
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    elif image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] != 3:
        raise ImageMessageError(f"{source}: decoded {kind} has {image.shape[2]} channels")
    if image.dtype not in (np.uint8, np.uint16):
        raise ImageMessageError(f"{source}: decoded {kind} is {image.dtype}, not 8 or 16 bit")
    return image


def encoded_image_size(data: np.ndarray) -> tuple[int, int] | None:
    """(width, height) declared by a PNG or baseline/progressive JPEG header, or None.

    Read before decoding, so that a small message declaring a huge image (a decompression
    bomb) is refused instead of allocated.
    """
    header = data[:8].tobytes()
    if header == b"\x89PNG\r\n\x1a\n" and data.size >= 24:
        width, height = struct.unpack(">II", data[16:24].tobytes())
        return width, height
    if header[:2] != b"\xff\xd8":
        return None
    position, end = 2, int(data.size)
    while position + 4 <= end:
        if data[position] != 0xFF:
            return None
        marker = int(data[position + 1])
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            position += 2
            continue
        length = int(data[position + 2]) << 8 | int(data[position + 3])
        if marker in _JPEG_FRAME_MARKERS and position + 9 <= end:
            height = int(data[position + 5]) << 8 | int(data[position + 6])
            width = int(data[position + 7]) << 8 | int(data[position + 8])
            return width, height
        if length < 2:
            return None
        position += 2 + length
    return None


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
    message: CompressedImageT, image: np.ndarray, kind: str = "jpeg", quality: int = 90
) -> CompressedImageT:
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


def _bytes_of(data: object, source: str) -> np.ndarray:
    """``data`` of a message as a flat uint8 array: bytes (rospy), a numpy array (rosbags), an
    ``array.array`` (rclpy; any buffer) or a list.

    Raises:
        ImageMessageError: If it is none of these (or a list holds values outside 0..255).
    """
    try:
        if isinstance(data, list | tuple):
            array = np.array(data)
            if array.ndim != 1 or (array.size and not np.issubdtype(array.dtype, np.integer)):
                raise TypeError("a list of non-integers")
            if array.size and (array.min() < 0 or array.max() > 255):
                raise ValueError("values outside 0..255")
            return array.astype(np.uint8)
        if isinstance(data, np.ndarray):
            return np.ascontiguousarray(data).reshape(-1).view(np.uint8)
        # Any buffer; frombuffer raises TypeError for anything else.
        return np.frombuffer(cast(bytes, data), dtype=np.uint8)
    except (TypeError, ValueError, OverflowError) as error:
        raise ImageMessageError(f"{source}: data is not bytes ({error})") from None


def _size_field(message: object, name: str, source: str) -> int:
    """A non-negative integer field (``height``, ``width``, ``step``)."""
    value = getattr(message, name, None)
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ImageMessageError(f"{source}: {name} {str(value)[:40]!r} is not an integer")
    if not 0 <= value <= MAX_PIXELS:
        raise ImageMessageError(f"{source}: {name} {value} is out of range (0..{MAX_PIXELS})")
    return int(value)


def _text_field(message: object, name: str, source: str) -> str:
    value = getattr(message, name, None)
    if not isinstance(value, str):
        raise ImageMessageError(f"{source}: {name} {str(value)[:40]!r} is not text")
    return value
