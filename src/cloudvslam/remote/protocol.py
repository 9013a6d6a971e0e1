"""The bytes between a robot and a master in the cloud: frames up, results down.

A robot sends each frame either as its features (``features``: ORB ran on the robot) or as
its image (``jpeg``, ``png``, ``raw``: ORB runs in the cloud); the master answers each frame
with its localization result. Over TCP every message is framed as::

    magic "CVLM" | version u8 | kind u8 | length u32 | body (length bytes)

Bodies (little-endian, arrays C-order without padding; never pickle: the robot may run
another Python, or no Python at all):

    HELLO: UTF-8 JSON {"robot": name, "token": the shared secret or null}
    WELCOME, RESULT, ERROR: UTF-8 JSON objects (an ERROR has "message", one line)

A FRAME the master refuses (see below) is answered with a RESULT of status ``error`` naming
why, or with an ERROR when not even its header came; the session goes on. An ERROR in answer
to the hello (a missing or wrong token), or to a message that breaks the framing, is the
master's last word: it closes the connection.
    FRAME: frame_index i64 | timestamp_ns i64 | sent_ns i64 | width u32 | height u32
           | fx f64 | fy f64 | cx f64 | cy f64 | k1 k2 p1 p2 k3 f64 (OpenCV distortion)
           | use_prior u8 | deadline_ms f64 (NaN: none)
           | payload u8 (0 features, 1 jpeg, 2 png, 3 raw) | then
           features: n u32 | keypoints_uv f32[n, 2] | descriptors u8[n, 32]
                     | has_depth u8 | (if 1) keypoint depth f64[n] (metres, NaN: none)
           image:    channels u8 | length u32 | bytes (raw: uint8 pixels, H x W x channels)
                     | depth height u32 | depth width u32 | length u32 | zlib(f32[h, w])
                     (height 0: no depth; metres, NaN where invalid)

The depth travels only where the master's pose uses it (``--pose rgbd``, or ``auto`` with a
depth camera): per keypoint when the robot extracts the features (8 bytes each), else the
frame's registered depth image, lossless, so that the cloud computes the very pose this process
would. Version 2 added the depth and the camera's distortion; version 3 the hello's token.

Nothing a peer declares is believed before its bytes arrive: a body is received in chunks as
they come (a declared length costs nothing until then), a hello is at most
``MAX_HELLO_BYTES`` (the token is checked before any frame is read), and every decoded size
(image and depth dimensions, channels, keypoints, decompressed depth) is capped by the frame's
own camera and the absolute limits below, so that a small message cannot expand into a large
one (a zlib "bomb" is refused before it expands).
"""

from __future__ import annotations

import json
import math
import select
import struct
import time
import zlib
from dataclasses import dataclass

import numpy as np

from cloudvslam.errors import CloudVslamError, ConfigError
from cloudvslam.features import FeatureExtractor
from cloudvslam.geometry import is_rigid
from cloudvslam.image_codec import EncodedImage, encode_image
from cloudvslam.remote.tls_socket import Connection, LockedTlsSocket
from cloudvslam.rgbd_pose import keypoint_depths
from cloudvslam.types import (
    DESCRIPTOR_BYTES,
    Camera,
    Features,
    Frame,
    LocalizationResult,
    PoseSource,
    Stage,
    Status,
)

VERSION = 3
MAGIC = b"CVLM"
MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # any message, from a robot that gave its token
MAX_HELLO_BYTES = 64 * 1024  # before the token is checked
MAX_IMAGE_SIDE = 8192  # pixels, of an image or a depth image
MAX_IMAGE_PIXELS = 1 << 24  # 16.7 Mpx (4096 x 4096): 48 MB of BGR, 64 MB of float32 depth
MAX_KEYPOINTS = 100_000  # FeatureSettings.n_features' upper bound
RECEIVE_CHUNK_BYTES = 256 * 1024

HELLO, WELCOME, FRAME, RESULT, ERROR, BYE = range(1, 7)
KINDS = {HELLO: "hello", WELCOME: "welcome", FRAME: "frame", RESULT: "result", ERROR: "error"}
KINDS[BYE] = "bye"

PAYLOADS = ("features", "jpeg", "png", "raw")

_HEAD = struct.Struct("<4sBBI")
_FRAME_HEAD = struct.Struct("<qqqIIdddddddddBdB")
_COUNT = struct.Struct("<I")
_IMAGE_HEAD = struct.Struct("<BI")
_DEPTH_HEAD = struct.Struct("<III")
_HAS_DEPTH = struct.Struct("<B")


class ProtocolError(CloudVslamError):
    """A message between robot and master is truncated, foreign or of another version."""


@dataclass
class FrameMessage:
    """One frame as the robot sends it.

    Attributes:
        frame_index, timestamp_ns: The frame's position and capture time.
        sent_ns: The robot's clock when it sent the frame (echoed in the result).
        camera: The robot's camera for this frame (robots differ).
        use_prior: False searches the frame as if the robot had just been switched on.
        deadline_ms: The search deadline the robot asks for, or None.
        features: The features (``payload == "features"``), else None.
        image: The encoded image (``payload`` jpeg, png, raw), else None.
        keypoint_depth_m: With features: (n,) depth of each keypoint, or None.
        depth_m: With an image: its registered depth, float32 metres, or None.
    """

    frame_index: int
    timestamp_ns: int
    sent_ns: int
    camera: Camera
    use_prior: bool = True
    deadline_ms: float | None = None
    features: Features | None = None
    image: EncodedImage | None = None
    keypoint_depth_m: np.ndarray | None = None
    depth_m: np.ndarray | None = None

    @property
    def payload(self) -> str:
        return "features" if self.image is None else self.image.codec


def frame_message(
    frame: Frame,
    deadline_s: float | None,
    use_prior: bool,
    codec: str,
    extractor: FeatureExtractor | None = None,
) -> FrameMessage:
    """What a robot sends for one frame: its features (ORB here, with ``extractor``), or its
    image (the camera's own JPEG as it is when it delivered one, else encoded with ``codec``);
    with the frame's depth (per keypoint, or the image) when the frame has one.

    Raises:
        FrameError: If the image cannot be used.
    """
    message = FrameMessage(
        frame.index,
        frame.timestamp_ns,
        time.time_ns(),
        frame.camera,
        use_prior,
        None if deadline_s is None else deadline_s * 1e3,
    )
    if extractor is not None:
        message.features = extractor.extract(frame.color_bgr, frame.source, frame.camera)
        if frame.depth_m is not None:
            message.keypoint_depth_m = keypoint_depths(
                message.features.keypoints_uv, frame.depth_m, frame.camera
            )
        return message
    if codec == "jpeg" and frame.color_jpeg is not None:
        message.image = EncodedImage("jpeg", frame.color_jpeg, frame.color_bgr.shape)
    else:
        message.image = encode_image(frame.color_bgr, codec)
    message.depth_m = frame.depth_m
    return message


def encode_frame(message: FrameMessage) -> bytes:
    camera = message.camera
    payload = PAYLOADS.index(message.payload)
    head = _FRAME_HEAD.pack(
        message.frame_index,
        message.timestamp_ns,
        message.sent_ns,
        camera.width,
        camera.height,
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        camera.k1,
        camera.k2,
        camera.p1,
        camera.p2,
        camera.k3,
        int(message.use_prior),
        math.nan if message.deadline_ms is None else float(message.deadline_ms),
        payload,
    )
    if message.image is None:
        features = message.features
        if features is None:
            raise ProtocolError("a frame needs features or an image")
        keypoints = np.ascontiguousarray(features.keypoints_uv, dtype="<f4")
        descriptors = np.ascontiguousarray(features.descriptors, dtype=np.uint8)
        parts = [head, _COUNT.pack(len(features)), keypoints.tobytes(), descriptors.tobytes()]
        depth = message.keypoint_depth_m
        parts.append(_HAS_DEPTH.pack(depth is not None))
        if depth is not None:
            if depth.shape != (len(features),):
                raise ProtocolError(f"{depth.shape} keypoint depths for {len(features)} features")
            parts.append(np.ascontiguousarray(depth, dtype="<f8").tobytes())
        return b"".join(parts)
    image = message.image
    data = image.payload if isinstance(image.payload, bytes) else image.payload.tobytes()
    channels = image.shape[2] if len(image.shape) == 3 else 1
    parts = [head, _IMAGE_HEAD.pack(channels, len(data)), data]
    if message.depth_m is None:
        parts.append(_DEPTH_HEAD.pack(0, 0, 0))
    else:
        height, width = message.depth_m.shape
        packed = zlib.compress(np.ascontiguousarray(message.depth_m, dtype="<f4").tobytes(), 1)
        parts += [_DEPTH_HEAD.pack(height, width, len(packed)), packed]
    return b"".join(parts)


def decode_frame(data: bytes) -> FrameMessage:
    """Decode a FRAME body, every size capped by the frame's camera and the absolute limits.

    Raises:
        ProtocolError: For a truncated, malformed or oversized body (naming the frame).
    """
    view = memoryview(data)
    message, payload = _decode_frame_head(view)
    offset = _FRAME_HEAD.size
    if PAYLOADS[payload] == "features":
        _decode_features(view, offset, message)
    else:
        _decode_image(view, offset, message, PAYLOADS[payload])
    return message


def frame_index_of(data: bytes) -> tuple[int, int, int] | None:
    """(frame_index, timestamp_ns, sent_ns) of a FRAME body whose header is whole, else None
    (so that a refused frame can be answered as that frame)."""
    if len(data) < _FRAME_HEAD.size:
        return None
    index, stamp, sent = _FRAME_HEAD.unpack_from(data, 0)[:3]
    return index, stamp, sent


def _decode_frame_head(view: memoryview) -> tuple[FrameMessage, int]:
    fields = _unpack(_FRAME_HEAD, view, 0, "frame header")
    (index, stamp, sent, width, height, fx, fy, cx, cy, *distortion, use_prior) = fields[:15]
    deadline, payload = fields[15:]
    _check_image_size(index, "image", width, height)
    if not all(math.isfinite(value) for value in (fx, fy, cx, cy, *distortion)) or min(fx, fy) <= 0:
        raise ProtocolError(
            f"frame {index}: camera {fx}, {fy}, {cx}, {cy} (distortion {distortion}) is not valid"
        )
    if payload >= len(PAYLOADS):
        raise ProtocolError(f"frame {index}: unknown payload {payload}")
    if use_prior > 1 or not (math.isnan(deadline) or 0 < deadline <= 3_600_000):
        raise ProtocolError(f"frame {index}: use_prior {use_prior}, deadline {deadline} ms")
    message = FrameMessage(
        index,
        stamp,
        sent,
        Camera(width, height, fx, fy, cx, cy, *distortion),
        bool(use_prior),
        None if math.isnan(deadline) else deadline,
    )
    return message, payload


def _check_image_size(index: int, what: str, width: int, height: int) -> None:
    if not (0 < width <= MAX_IMAGE_SIDE and 0 < height <= MAX_IMAGE_SIDE):
        raise ProtocolError(
            f"frame {index}: {what} size {width}x{height} is out of range (1..{MAX_IMAGE_SIDE})"
        )
    if width * height > MAX_IMAGE_PIXELS:
        raise ProtocolError(
            f"frame {index}: {what} size {width}x{height} has more than {MAX_IMAGE_PIXELS} pixels"
        )


def _decode_features(view: memoryview, offset: int, message: FrameMessage) -> None:
    index, camera = message.frame_index, message.camera
    (count,) = _unpack(_COUNT, view, offset, "feature count")
    offset += _COUNT.size
    if count > MAX_KEYPOINTS:
        raise ProtocolError(f"frame {index}: {count} keypoints, more than {MAX_KEYPOINTS}")
    end = offset + count * (8 + DESCRIPTOR_BYTES)
    (has_depth,) = _unpack(_HAS_DEPTH, view, end, "depth flag")
    if has_depth > 1 or end + 1 + has_depth * count * 8 != len(view):
        raise ProtocolError(
            f"frame {index}: {count} features (depth {has_depth}) need "
            f"{end + 1 + has_depth * count * 8} bytes, got {len(view)}"
        )
    keypoints = np.frombuffer(view, "<f4", count * 2, offset).reshape(count, 2)
    # Undistorted keypoints may lie a little outside the image, never this far or at NaN.
    size = np.array([camera.width, camera.height], np.float32)
    with np.errstate(invalid="ignore"):
        near = (np.abs(keypoints - size / 2) <= 1.5 * size).all(axis=1)
    if not near.all():
        raise ProtocolError(
            f"frame {index}: {int((~near).sum())} keypoints are not finite or far outside "
            f"its {camera.width}x{camera.height} image"
        )
    descriptors = np.frombuffer(view, np.uint8, count * DESCRIPTOR_BYTES, offset + count * 8)
    message.features = Features(
        keypoints.astype(np.float32), descriptors.reshape(count, DESCRIPTOR_BYTES).copy()
    )
    if has_depth:
        message.keypoint_depth_m = np.frombuffer(view, "<f8", count, end + 1).astype(float)


def _decode_image(view: memoryview, offset: int, message: FrameMessage, codec: str) -> None:
    index, camera = message.frame_index, message.camera
    channels, length = _unpack(_IMAGE_HEAD, view, offset, "image header")
    offset += _IMAGE_HEAD.size
    if channels not in (1, 3) or offset + length > len(view):
        raise ProtocolError(
            f"frame {index}: image of {channels} channels, {length} bytes is malformed"
        )
    shape = (camera.height, camera.width, 3) if channels == 3 else (camera.height, camera.width)
    pixel_bytes = int(np.prod(shape))
    if codec == "raw" and length != pixel_bytes:
        raise ProtocolError(f"frame {index}: {length} raw bytes for a {shape} image")
    if length > 2 * pixel_bytes + 65536:  # no JPEG or PNG of these pixels is that large
        raise ProtocolError(f"frame {index}: {length} {codec} bytes for a {shape} image")
    body = bytes(view[offset : offset + length])
    if codec != "raw":
        declared = encoded_image_size(codec, body)
        if declared != (camera.width, camera.height):
            raise ProtocolError(
                f"frame {index}: a {codec} image of {declared} pixels (width, height) for a "
                f"{camera.width}x{camera.height} camera"
            )
    message.depth_m = _decode_depth(view, offset + length, message)
    if codec == "raw":
        message.image = EncodedImage(codec, np.frombuffer(body, np.uint8).reshape(shape), shape)
    else:
        message.image = EncodedImage(codec, body, shape)


def _decode_depth(view: memoryview, offset: int, message: FrameMessage) -> np.ndarray | None:
    """The depth image after an image payload (None when the robot sent none); at most twice
    the colour camera's size a side, decompressed no further than its declared size."""
    index, camera = message.frame_index, message.camera
    height, width, length = _unpack(_DEPTH_HEAD, view, offset, "depth header")
    offset += _DEPTH_HEAD.size
    if offset + length != len(view) or (height == 0) != (length == 0):
        raise ProtocolError(f"frame {index}: depth of {length} bytes is malformed")
    if height == 0:
        return None
    _check_image_size(index, "depth", width, height)
    if width > 2 * camera.width or height > 2 * camera.height:
        raise ProtocolError(
            f"frame {index}: depth size {width}x{height} for a {camera.width}x{camera.height} "
            "colour camera (at most twice its size a side)"
        )
    expected = height * width * 4
    decompressor = zlib.decompressobj()
    try:
        raw = decompressor.decompress(bytes(view[offset:]), expected)
    except zlib.error as error:
        raise ProtocolError(f"frame {index}: depth is not zlib data ({error})") from None
    if len(raw) != expected or decompressor.unconsumed_tail or not decompressor.eof:
        raise ProtocolError(
            f"frame {index}: depth does not decompress to exactly {expected} bytes (a "
            f"{height}x{width} float32 image)"
        )
    return np.frombuffer(raw, "<f4").reshape(height, width).astype(np.float32)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_JPEG_FRAME_MARKERS = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def encoded_image_size(codec: str, data: bytes) -> tuple[int, int] | None:
    """(width, height) a PNG or JPEG declares in its header (None if it declares none), read
    before decoding so that a small file cannot make the decoder allocate a huge image."""
    if codec == "png":
        if data[:8] != _PNG_SIGNATURE or data[12:16] != b"IHDR" or len(data) < 24:
            return None
        width, height = struct.unpack_from(">II", data, 16)
        return width, height
    offset = 2 if data[:2] == b"\xff\xd8" else len(data)
    while offset + 4 <= len(data):
        if data[offset] != 0xFF:
            return None
        marker = data[offset + 1]
        if marker == 0xFF:  # fill byte
            offset += 1
            continue
        (segment,) = struct.unpack_from(">H", data, offset + 2)
        if marker in _JPEG_FRAME_MARKERS:
            if offset + 9 > len(data):
                return None
            height, width = struct.unpack_from(">HH", data, offset + 5)
            return width, height
        offset += 2 + segment
    return None


def encode_result(result: LocalizationResult, sent_ns: int, session: int) -> bytes:
    """A result as UTF-8 JSON (the pose row-major), echoing the frame's ``sent_ns``."""
    pose = None if result.world_from_cam is None else result.world_from_cam.reshape(-1).tolist()
    body = {
        "session": session,
        "sent_ns": sent_ns,
        "frame_index": result.frame_index,
        "timestamp_ns": result.timestamp_ns,
        "status": result.status.value,
        "stage": result.stage.value,
        "rounds": result.rounds,
        "landmarks_searched": result.landmarks_searched,
        "descriptor_pairs": result.descriptor_pairs,
        "best_landmark_id": result.best_landmark_id,
        "inliers": result.inliers,
        "matches": result.matches,
        "num_features": result.num_features,
        "world_from_cam": pose,
        "pose_source": result.pose_source.value,
        "timings_ms": result.timings_ms,
        "partial": result.partial,
        "retries": result.retries,
        "workers": result.workers,
        "message": result.message,
    }
    return json.dumps(body, allow_nan=False).encode()


def decode_result(data: bytes) -> tuple[LocalizationResult, int]:
    """A RESULT body as a ``LocalizationResult`` and the ``sent_ns`` it echoes.

    Raises:
        ProtocolError: For a body that is not such a JSON object.
    """
    fields = decode_json(data, "result")
    try:
        pose = fields["world_from_cam"]
        world_from_cam = None if pose is None else np.array(pose, dtype=np.float64).reshape(4, 4)
        if world_from_cam is not None and not is_rigid(world_from_cam):
            raise ValueError("the pose is not a rigid transform")
        result = LocalizationResult(
            frame_index=int(fields["frame_index"]),
            timestamp_ns=int(fields["timestamp_ns"]),
            status=Status(fields["status"]),
            stage=Stage(fields["stage"]),
            rounds=int(fields["rounds"]),
            landmarks_searched=int(fields["landmarks_searched"]),
            descriptor_pairs=int(fields.get("descriptor_pairs", 0)),
            best_landmark_id=fields["best_landmark_id"],
            inliers=int(fields["inliers"]),
            matches=int(fields["matches"]),
            num_features=int(fields["num_features"]),
            world_from_cam=world_from_cam,
            pose_source=PoseSource(fields["pose_source"]),
            timings_ms={str(k): float(v) for k, v in fields["timings_ms"].items()},
            partial=bool(fields["partial"]),
            retries=int(fields["retries"]),
            workers=str(fields["workers"]),
            message=str(fields["message"]),
        )
        return result, int(fields["sent_ns"])
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise ProtocolError(f"malformed result ({error})") from None


def decode_json(data: bytes, what: str) -> dict:
    try:
        fields = json.loads(bytes(data).decode())
    except (UnicodeDecodeError, ValueError) as error:
        raise ProtocolError(f"{what} is not UTF-8 JSON ({error})") from None
    if not isinstance(fields, dict):
        raise ProtocolError(f"{what} is not a JSON object")
    return fields


def encode_json(fields: dict) -> bytes:
    return json.dumps(fields, allow_nan=False).encode()


def _unpack(layout: struct.Struct, view: memoryview, offset: int, what: str) -> tuple:
    if offset + layout.size > len(view):
        raise ProtocolError(f"truncated message: no room for the {what}")
    return layout.unpack_from(view, offset)


# ---- framing over a stream socket ---------------------------------------------------------


def parse_address(text: str, default_port: int) -> tuple[str, int]:
    """``HOST:PORT`` (or ``HOST``) as a (host, port) pair.

    Raises:
        ConfigError: If the port is not a number in 0..65535.
    """
    host, _, port = text.rpartition(":") if ":" in text else (text, "", str(default_port))
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{text}: expected HOST:PORT")
    return host.strip("[]") or "127.0.0.1", int(port)


def send_message(connection: Connection, kind: int, body: bytes) -> int:
    """Send one framed message; returns the bytes put on the wire."""
    head = _HEAD.pack(MAGIC, VERSION, kind, len(body))
    connection.sendall(head + body if len(body) < 65536 else head)
    if len(body) >= 65536:
        connection.sendall(body)
    return len(head) + len(body)


def receive_message(
    connection: Connection,
    max_bytes: int = MAX_MESSAGE_BYTES,
    idle_timeout_s: float | None = None,
    message_timeout_s: float | None = None,
) -> tuple[int, bytes] | None:
    """The next message (kind, body), or None when the peer closed the connection cleanly.

    The body grows as its bytes arrive (``RECEIVE_CHUNK_BYTES`` at a time), so a declared
    length costs nothing until it is sent.

    Args:
        max_bytes: The largest body accepted.
        idle_timeout_s: How long to wait for a message to begin (None: for ever).
        message_timeout_s: How long a begun message may take to arrive whole (None: no bound
            but the socket's own timeout).

    Raises:
        ProtocolError: For a foreign or oversized message, a connection closed mid-message, or
            a timeout.
    """
    if not _readable(connection, idle_timeout_s):
        raise ProtocolError(f"no message for {idle_timeout_s:g} s (idle timeout)")
    deadline = None if message_timeout_s is None else time.monotonic() + message_timeout_s
    head = _receive_exactly(connection, _HEAD.size, deadline, allow_eof=True)
    if head is None:
        return None
    magic, version, kind, length = _HEAD.unpack(head)
    if magic != MAGIC:
        raise ProtocolError(f"not a cloudvslam peer (magic {magic!r})")
    if version != VERSION:
        raise ProtocolError(f"protocol version {version}, this cloudvslam speaks {VERSION}")
    if kind not in KINDS:
        raise ProtocolError(f"unknown message kind {kind}")
    if length > max_bytes:
        raise ProtocolError(f"a {length}-byte {KINDS[kind]} is larger than {max_bytes} bytes")
    body = _receive_exactly(connection, length, deadline, allow_eof=False)
    assert body is not None
    return kind, body


def _readable(connection: Connection, timeout_s: float | None) -> bool:
    """Whether bytes can be read within ``timeout_s`` (None: wait for ever)."""
    if timeout_s is None:
        return True
    if isinstance(connection, LockedTlsSocket) and connection.pending():
        return True  # decrypted bytes wait in the TLS layer, not in the socket
    return bool(select.select([connection], [], [], max(timeout_s, 0.0))[0])


def _receive_exactly(
    connection: Connection, count: int, deadline: float | None, allow_eof: bool
) -> bytes | None:
    buffer = bytearray()
    chunk = memoryview(bytearray(min(count, RECEIVE_CHUNK_BYTES)))
    while len(buffer) < count:
        if deadline is not None and not _readable(connection, deadline - time.monotonic()):
            raise ProtocolError(
                f"a message stopped after {len(buffer)} of {count} bytes (message timeout)"
            )
        try:
            got = connection.recv_into(chunk, min(count - len(buffer), len(chunk)))
        except TimeoutError:
            raise ProtocolError(
                f"a message stopped after {len(buffer)} of {count} bytes (socket timeout)"
            ) from None
        if got == 0:
            if allow_eof and not buffer:
                return None
            raise ProtocolError("the connection closed in the middle of a message")
        buffer += chunk[:got]
    return bytes(buffer)
