"""The robot's side of a master in the cloud: send frames, get results.

``RemoteMaster`` is a ``playback.FrameProcessor``: each submitted frame is sent as its
features (ORB here, with the map's settings from the master's welcome) or as its image
(JPEG, PNG or raw; a JPEG the camera delivered is sent as it is), and a reader thread collects
the results. A few frames may be in flight at once (``window``), so that the link's latency
overlaps the master's work instead of adding to it. The robot computes nothing else: this is
the light client a small robot computer can afford.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import ssl
import threading
import time

from cloudvslam.config import BackendSettings, FeatureSettings
from cloudvslam.errors import BackendError, CloudVslamError, FrameError
from cloudvslam.features import FeatureExtractor
from cloudvslam.image_codec import check_codec
from cloudvslam.playback import Waker
from cloudvslam.remote.protocol import (
    BYE,
    ERROR,
    FRAME,
    HELLO,
    MAX_HELLO_BYTES,
    RESULT,
    WELCOME,
    ProtocolError,
    decode_json,
    decode_result,
    encode_frame,
    encode_json,
    frame_message,
    parse_address,
    receive_message,
    send_message,
)
from cloudvslam.remote.security import ClientTls
from cloudvslam.remote.tls_socket import Connection, LockedTlsSocket
from cloudvslam.types import Frame, LocalizationResult, Status

logger = logging.getLogger(__name__)

DEFAULT_PORT = 7447
DEFAULT_WINDOW = 2
POLL_S = 0.25  # how often the reader checks for a silent master


class RemoteMaster:
    """A connection to ``cloudvslam serve``.

    Args:
        address: ``HOST:PORT`` of the master.
        robot: This robot's name (in the master's logs).
        extract_on: ``robot``: ORB here, the features are sent; ``cloud``: the image is sent.
        image_codec: How images are sent (``jpeg``, ``png``, ``raw``).
        window: Frames in flight at once.
        waker: Notified when a result arrives (the run loop sleeps on it).
        answer_timeout_s: A master silent this long while frames are in flight is lost: its
            frames in flight and every later one are answered with an error.
        connect_timeout_s: The connection, the TLS handshake and the master's welcome must
            all be done within this time (and within ``answer_timeout_s``): a master that
            accepts the connection but never answers is an error, not a hung robot.
        token: The shared secret the master checks (None: the master wants none).
        tls: How to check the master over TLS (None: plain TCP).

    Raises:
        BackendError: If the master cannot be reached, fails the TLS check or refuses the
            robot (its token, for example).
        ConfigError: If a TLS file cannot be loaded.
    """

    def __init__(
        self,
        address: str,
        robot: str = "robot",
        extract_on: str = "cloud",
        image_codec: str = "jpeg",
        window: int = DEFAULT_WINDOW,
        waker: Waker | None = None,
        answer_timeout_s: float = BackendSettings().answer_timeout_s,
        connect_timeout_s: float = BackendSettings().connect_timeout_s,
        token: bytes | None = None,
        tls: ClientTls | None = None,
    ) -> None:
        host, port = parse_address(address, DEFAULT_PORT)
        self.extract_on = extract_on
        self.codec = check_codec(image_codec)
        self.window = max(1, window)
        self._waker = waker or Waker()
        self.answer_timeout_s = answer_timeout_s
        handshake = _Handshake(f"{host}:{port}", connect_timeout_s, answer_timeout_s)
        self._socket = self._connect(host, port, tls, handshake)
        self.bytes_up = 0
        self.bytes_down = 0
        try:
            self.welcome = self._hello(robot, token, handshake)
        except BackendError:
            self._socket.close()
            raise
        self._socket.settimeout(answer_timeout_s)  # a message that stops halfway
        self.feature_settings = FeatureSettings.model_validate(self.welcome["features"])
        self._extractor = (
            FeatureExtractor.from_settings(self.feature_settings) if extract_on == "robot" else None
        )
        self._lock = threading.Lock()
        self._done: list[LocalizationResult] = []
        self._sent: dict[int, Frame] = {}
        self._sent_at: dict[int, float] = {}
        self._heard_at = time.monotonic()
        self._prepare_ms: dict[int, float] = {}
        self._failure: str | None = None
        self._reader = threading.Thread(target=self._read, name="cloudvslam-results", daemon=True)
        self._reader.start()

    def _connect(
        self, host: str, port: int, tls: ClientTls | None, handshake: _Handshake
    ) -> Connection:
        """A connected socket (TLS-wrapped, the master checked), within the handshake's time."""
        where = handshake.where
        try:
            connection = socket.create_connection((host, port), timeout=handshake.remaining_s())
        except TimeoutError:
            reason = handshake.spent()
            raise BackendError(f"cannot reach the master at {where} ({reason})") from None
        except OSError as error:
            raise BackendError(
                f"cannot reach the master at {where} ({error.strerror or error}); is "
                "`cloudvslam serve` running there?"
            ) from None
        connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if tls is None:
            return connection
        context = tls.context()
        try:
            connection.settimeout(handshake.remaining_s())
            wrapped = context.wrap_socket(connection, server_hostname=host)
        except TimeoutError:
            connection.close()
            raise BackendError(
                f"TLS with the master at {where} failed (no handshake: {handshake.spent()})"
            ) from None
        except (OSError, ssl.SSLError) as error:
            connection.close()
            raise BackendError(f"TLS with the master at {where} failed ({error})") from None
        try:
            tls.check_pin(wrapped, where)
        except CloudVslamError as error:
            wrapped.close()
            raise BackendError(str(error)) from None
        return LockedTlsSocket(wrapped)

    def _hello(self, robot: str, token: bytes | None, handshake: _Handshake) -> dict:
        hello = {"robot": robot, "token": None if token is None else token.decode()}
        where = handshake.where
        try:
            self._socket.settimeout(handshake.remaining_s())
            self.bytes_up += send_message(self._socket, HELLO, encode_json(hello))
            remaining_s = handshake.remaining_s()
            message = receive_message(self._socket, MAX_HELLO_BYTES, remaining_s, remaining_s)
        except (OSError, ProtocolError) as error:
            hint = ""
            if isinstance(self._socket, LockedTlsSocket) and isinstance(error, OSError):
                hint = "; does the master want a robot certificate (backend.tls_cert)?"
            raise BackendError(
                f"the master at {where} did not welcome this robot ({error}; "
                f"{handshake.spent()}){hint}"
            ) from None
        if message is None:
            raise BackendError(f"the master at {where} closed the connection before its welcome")
        kind, body = message
        self.bytes_down += len(body) + 10
        if kind == ERROR:
            reason = decode_json(body, "error").get("message")
            raise BackendError(f"the master at {where} refused this robot: {reason}")
        if kind != WELCOME:
            raise BackendError(
                f"expected the welcome of the master at {where}, got message kind {kind}"
            )
        return decode_json(body, "welcome")

    def submit(self, frame: Frame, deadline_s: float | None, use_prior: bool) -> None:
        """Send one frame (features extracted here, or the encoded image)."""
        started = time.perf_counter()
        try:
            message = frame_message(frame, deadline_s, use_prior, self.codec, self._extractor)
        except FrameError as error:
            self._finish(self._lost(frame, str(error)))
            return
        body = encode_frame(message)
        with self._lock:
            self._sent[frame.index] = frame
            self._sent_at[frame.index] = time.monotonic()
            self._prepare_ms[frame.index] = (time.perf_counter() - started) * 1e3
            failure = self._failure
        if failure is not None:
            self._finish(self._lost(frame, failure))
            return
        try:
            self.bytes_up += send_message(self._socket, FRAME, body)
        except OSError as error:
            self._fail(f"cannot send to the master ({error})")

    def collect(self) -> list[LocalizationResult]:
        with self._lock:
            done, self._done = self._done, []
        return done

    def _read(self) -> None:
        try:
            while self._master_speaks() and (message := receive_message(self._socket)):
                self._heard_at = time.monotonic()
                kind, body = message
                self.bytes_down += len(body) + 10
                if kind == ERROR:
                    self._fail(f"the master says: {decode_json(body, 'error').get('message')}")
                    return
                if kind != RESULT:
                    continue
                result, _sent_ns = decode_result(body)
                with self._lock:
                    self._sent.pop(result.frame_index, None)
                    self._sent_at.pop(result.frame_index, None)
                    prepare_ms = self._prepare_ms.pop(result.frame_index, None)
                if prepare_ms is not None:  # ORB or encoding on the robot
                    result.timings_ms["robot"] = prepare_ms
                self._finish(result)
            if self._failure is None:
                self._fail("the master closed the connection")
        except (OSError, ProtocolError) as error:
            self._fail(f"lost the master ({error})")
        except ValueError:  # select on the socket close() closed after its wait for this thread
            self._fail("the connection to the master was closed")

    def _master_speaks(self) -> bool:
        """Wait until the master has sent something; False (and every frame failed) when it
        stays silent for ``answer_timeout_s`` while frames are in flight."""
        while not self._has_bytes():
            with self._lock:
                oldest = min(self._sent_at.values(), default=None)
            if oldest is None:
                continue
            silent_s = time.monotonic() - max(self._heard_at, oldest)
            if silent_s > self.answer_timeout_s:
                self._fail(
                    f"the master sent nothing for {self.answer_timeout_s:g} s with "
                    f"{len(self._sent_at)} frame(s) in flight (backend.answer_timeout_s)"
                )
                return False
        return True

    def _has_bytes(self) -> bool:
        """Whether the master sent something (in the socket, or decrypted in the TLS layer)."""
        if isinstance(self._socket, LockedTlsSocket) and self._socket.pending():
            return True
        return bool(select.select([self._socket], [], [], POLL_S)[0])

    def _finish(self, result: LocalizationResult) -> None:
        with self._lock:
            self._done.append(result)
        self._waker.notify()

    def _fail(self, reason: str) -> None:
        """Every frame in flight is answered with an error; later ones too."""
        with self._lock:
            if self._failure is None:
                logger.error("%s", reason)
            self._failure = self._failure or reason
            orphans, self._sent = list(self._sent.values()), {}
            self._sent_at = {}
        for frame in orphans:
            self._finish(self._lost(frame, reason))

    @staticmethod
    def _lost(frame: Frame, reason: str) -> LocalizationResult:
        return LocalizationResult(frame.index, frame.timestamp_ns, Status.ERROR, message=reason)

    def describe(self) -> dict:
        """The master's welcome and what crossed the link so far."""
        return {
            "backend": "remote",
            "master": self.welcome,
            "extract_on": self.extract_on,
            "image_codec": self.codec,
            "in_flight": self.window,
            "bytes_up": self.bytes_up,
            "bytes_down": self.bytes_down,
        }

    def close(self) -> None:
        with contextlib.suppress(OSError):
            send_message(self._socket, BYE, b"")
        with contextlib.suppress(OSError):
            self._socket.shutdown(socket.SHUT_WR)
        self._reader.join(timeout=5)
        with contextlib.suppress(OSError):
            self._socket.close()


class _Handshake:
    """The one time budget of connecting, the TLS handshake and the welcome together.

    Args:
        where: ``HOST:PORT`` of the master (in every message).
        connect_timeout_s: The budget (``backend.connect_timeout_s``)...
        answer_timeout_s: ...unless ``backend.answer_timeout_s`` is shorter.
    """

    def __init__(self, where: str, connect_timeout_s: float, answer_timeout_s: float) -> None:
        self.where = where
        self.timeout_s = min(connect_timeout_s, answer_timeout_s)
        self.setting = (
            "backend.connect_timeout_s"
            if connect_timeout_s <= answer_timeout_s
            else "backend.answer_timeout_s"
        )
        self._deadline = time.monotonic() + self.timeout_s

    def remaining_s(self) -> float:
        """What is left of the budget (a small positive floor: 0 would mean non-blocking)."""
        return max(self._deadline - time.monotonic(), 1e-3)

    def spent(self) -> str:
        """Why the handshake was given up, naming the setting."""
        return f"not done within {self.setting} = {self.timeout_s:g} s"
