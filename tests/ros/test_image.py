"""Image message conversion: round trips for every encoding, padded rows, byte order, errors.

The conversion is pure numpy, so most of these run without ROS; with rospy installed the
messages also go through rospy's own serialization.
"""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest

from cloudvslam.images import (
    ENCODINGS,
    ImageMessageError,
    bgr_or_grey_from_message,
    depth_from_message,
    fill_compressed_message,
    fill_image_message,
    image_from_compressed,
    image_from_message,
)

RNG = np.random.default_rng(0)
SAMPLES = {
    "rgb8": RNG.integers(0, 256, (7, 5, 3), dtype=np.uint8),
    "bgr8": RNG.integers(0, 256, (7, 5, 3), dtype=np.uint8),
    "mono8": RNG.integers(0, 256, (7, 5), dtype=np.uint8),
    "8UC1": RNG.integers(0, 256, (7, 5), dtype=np.uint8),
    "mono16": RNG.integers(0, 65536, (7, 5), dtype=np.uint16),
    "16UC1": RNG.integers(0, 65536, (7, 5), dtype=np.uint16),
    "32FC1": RNG.uniform(0.1, 9.0, (7, 5)).astype(np.float32),
}


def blank_image() -> SimpleNamespace:
    return SimpleNamespace(height=0, width=0, encoding="", is_bigendian=0, step=0, data=b"")


def through_rospy(message):
    """Serialize and deserialize as a real ROS 1 sensor_msgs/Image (``ros1`` puts ROS 1's
    packages ahead of the ROS 2 wheels' messages of the same name)."""
    from cloudvslam.ros.ros1 import Image

    real = Image()
    for name in ("height", "width", "encoding", "is_bigendian", "step", "data"):
        setattr(real, name, getattr(message, name))
    buffer = io.BytesIO()
    real.serialize(buffer)
    return Image().deserialize(buffer.getvalue())


def test_every_encoding_has_a_sample():
    assert set(SAMPLES) == set(ENCODINGS)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
@pytest.mark.parametrize("padding", [0, 3])
def test_round_trip_keeps_every_pixel(encoding, padding):
    image = SAMPLES[encoding]
    message = fill_image_message(blank_image(), image, encoding, row_padding=padding)
    layout = ENCODINGS[encoding]
    assert message.step == image.shape[1] * layout.channels * layout.dtype.itemsize + padding
    assert len(message.data) == message.step * message.height
    decoded = image_from_message(message)
    assert decoded.dtype == image.dtype and decoded.flags.c_contiguous
    np.testing.assert_array_equal(decoded, image)


@pytest.mark.parametrize("encoding", sorted(ENCODINGS))
def test_round_trip_through_rospy_serialization(encoding):
    image = SAMPLES[encoding]
    message = through_rospy(fill_image_message(blank_image(), image, encoding, row_padding=2))
    np.testing.assert_array_equal(image_from_message(message), image)


@pytest.mark.parametrize("encoding", ["16UC1", "32FC1"])
def test_big_endian_data_is_read_in_its_byte_order(encoding):
    image = SAMPLES[encoding]
    big = image.astype(image.dtype.newbyteorder(">"))
    padding = b"\x00" * 4
    rows = [big[row].tobytes() + padding for row in range(image.shape[0])]
    message = SimpleNamespace(
        height=image.shape[0],
        width=image.shape[1],
        encoding=encoding,
        is_bigendian=1,
        step=image.shape[1] * image.dtype.itemsize + len(padding),
        data=b"".join(rows),
    )
    np.testing.assert_array_equal(image_from_message(message), image)


def test_rgb8_becomes_bgr_for_the_feature_extractor():
    rgb = SAMPLES["rgb8"]
    message = fill_image_message(blank_image(), rgb, "rgb8")
    np.testing.assert_array_equal(bgr_or_grey_from_message(message), rgb[:, :, ::-1])
    bgr = fill_image_message(blank_image(), rgb, "bgr8")
    np.testing.assert_array_equal(bgr_or_grey_from_message(bgr), rgb)


def test_depth_in_metres_or_millimetres_with_invalid_as_nan():
    millimetres = np.array([[0, 1500], [65535, 250]], dtype=np.uint16)
    depth = depth_from_message(fill_image_message(blank_image(), millimetres, "16UC1"))
    np.testing.assert_allclose(depth, [[np.nan, 1.5], [65.535, 0.25]], rtol=1e-6)
    metres = np.array([[0.0, 1.25], [np.nan, np.inf]], dtype=np.float32)
    depth = depth_from_message(fill_image_message(blank_image(), metres, "32FC1"))
    np.testing.assert_array_equal(np.isnan(depth), [[True, False], [True, True]])
    assert depth[0, 1] == np.float32(1.25)


def test_rosbags_style_numpy_data_is_accepted():
    image = SAMPLES["rgb8"]
    message = fill_image_message(blank_image(), image, "rgb8", row_padding=1)
    message.data = np.frombuffer(message.data, dtype=np.uint8)  # as rosbags deserializes
    np.testing.assert_array_equal(image_from_message(message), image)


@pytest.mark.parametrize(
    ("change", "complaint"),
    [
        ({"encoding": "yuv422"}, "unsupported encoding"),
        ({"data": b"\x00" * 10}, "data bytes"),
        ({"step": 4}, "shorter than a row"),
        ({"height": 0, "data": b""}, "empty image"),
    ],
)
def test_malformed_messages_are_reported(change, complaint):
    message = fill_image_message(blank_image(), SAMPLES["rgb8"], "rgb8")
    for name, value in change.items():
        setattr(message, name, value)
    with pytest.raises(ImageMessageError, match=complaint) as raised:
        image_from_message(message, source="/camera/rgb/image_color seq 7")
    assert "seq 7" in str(raised.value)


def test_filling_rejects_an_array_of_another_layout():
    with pytest.raises(ImageMessageError, match="not a rgb8 image"):
        fill_image_message(blank_image(), SAMPLES["mono8"], "rgb8")
    with pytest.raises(ImageMessageError, match="unsupported"):
        fill_image_message(blank_image(), SAMPLES["mono8"], "bayer_rggb8")


def test_png_compression_is_lossless_for_colour_grey_and_16_bit():
    for image in (SAMPLES["bgr8"], SAMPLES["mono8"], SAMPLES["16UC1"]):
        message = fill_compressed_message(SimpleNamespace(format="", data=b""), image, "png")
        assert "png" in message.format
        decoded = image_from_compressed(message)
        assert decoded.dtype == image.dtype
        np.testing.assert_array_equal(decoded, image)


def test_jpeg_compression_is_close():
    smooth = np.zeros((48, 64, 3), np.uint8)
    smooth[:, :, 1] = np.linspace(0, 255, 64, dtype=np.uint8)
    message = fill_compressed_message(SimpleNamespace(format="", data=b""), smooth, "jpeg", 95)
    assert message.format == "bgr8; jpeg compressed bgr8"
    decoded = image_from_compressed(message)
    assert decoded.shape == smooth.shape
    assert np.abs(decoded.astype(int) - smooth).mean() < 3


def test_unsupported_or_broken_compressed_data_is_reported():
    with pytest.raises(ImageMessageError, match="unsupported compressed format"):
        image_from_compressed(SimpleNamespace(format="16UC1; compressedDepth png", data=b"x"))
    with pytest.raises(ImageMessageError, match="do not decode"):
        image_from_compressed(SimpleNamespace(format="jpeg", data=b"not a jpeg"))
    with pytest.raises(ImageMessageError, match="cannot hold"):
        fill_compressed_message(SimpleNamespace(), SAMPLES["16UC1"], "jpeg")


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("height", None),
        ("height", "7"),
        ("width", float("nan")),
        ("width", 2**63),
        ("step", -1),
        ("encoding", None),
        ("is_bigendian", "yes"),
        ("data", "text"),
        ("data", [1, 2, 300]),
        ("data", None),
    ],
)
def test_fake_messages_with_bad_fields_are_image_message_errors(field, value):
    message = fill_image_message(blank_image(), SAMPLES["mono16"], "mono16")
    setattr(message, field, value)
    with pytest.raises(ImageMessageError):
        image_from_message(message, "camera/image at 5 ns")


def test_a_compressed_image_declaring_a_huge_size_is_refused_before_decoding():
    message = fill_compressed_message(SimpleNamespace(format="", data=b""), SAMPLES["bgr8"], "png")
    data = bytearray(message.data)
    data[16:24] = (20_000).to_bytes(4, "big") * 2  # IHDR: 20000 x 20000 pixels
    message.data = bytes(data)
    with pytest.raises(ImageMessageError, match="declares 20000x20000 pixels"):
        image_from_compressed(message, "camera/image/compressed")


def test_compressed_messages_with_bad_fields_are_image_message_errors():
    for format_text, data in ((None, b"x"), ("png", "text"), ("jpeg", [1, 999]), ("png", b"")):
        with pytest.raises(ImageMessageError):
            image_from_compressed(SimpleNamespace(format=format_text, data=data), "compressed")
