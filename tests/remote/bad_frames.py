"""Frames a robot should never send, for the limit and soak tests: made without ever holding
what they declare."""

from __future__ import annotations

import functools
import struct
import zlib

import numpy as np

from cloudvslam.image_codec import encode_image
from cloudvslam.remote.protocol import MAGIC, VERSION, FrameMessage
from cloudvslam.types import Camera

CAMERA = Camera(320, 240, 262.5, 262.5, 160.0, 120.0)
MEGABYTE = 1 << 20


def message_head(kind: int, length: int) -> bytes:
    return struct.pack("<4sBBI", MAGIC, VERSION, kind, length)


@functools.cache
def zero_depth_stream(height: int, width: int) -> bytes:
    """A valid zlib stream of a (height, width) float32 zero image, made without ever holding
    the image: one 1 MB block of zeros repeats (each sync-flushed block is the same bytes)."""
    total = height * width * 4
    assert total % MEGABYTE == 0
    compressor, zeros = zlib.compressobj(9), bytes(MEGABYTE)
    first = compressor.compress(zeros) + compressor.flush(zlib.Z_SYNC_FLUSH)
    repeated = compressor.compress(zeros) + compressor.flush(zlib.Z_SYNC_FLUSH)
    checksum = 1
    for _ in range(total // MEGABYTE):
        checksum = zlib.adler32(zeros, checksum)
    end = compressor.flush()[:-4] + checksum.to_bytes(4, "big")
    return first + repeated * (total // MEGABYTE - 1) + end


def raw_frame(index: int = 1, camera: Camera = CAMERA) -> FrameMessage:
    pixels = np.full((camera.height, camera.width, 3), 7, np.uint8)
    return FrameMessage(index, 10 * index, 0, camera, image=encode_image(pixels, "raw"))


def with_depth(body: bytes, height: int, width: int, stream: bytes) -> bytes:
    """A frame body (encoded without depth) with this depth header and stream instead."""
    return body[:-12] + struct.pack("<III", height, width, len(stream)) + stream
