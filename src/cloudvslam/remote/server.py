"""``cloudvslam serve``: the master in the cloud, answering robots over TCP.

Each connection is one robot's session (``MasterSession``): the robot says hello, gets the
map's feature settings (so it can run ORB itself if it wants), then streams frames and gets one
result per frame. A reader thread queues the frames, a worker thread localizes them in order.
The robot bounds what it has in flight (its ``in_flight`` window); should it send more than
``MAX_WAITING`` frames ahead, the oldest waiting one is answered ``dropped``.

What a robot can cost the master is bounded: at most ``MAX_CONNECTIONS`` at once; the hello
(and the TLS handshake before it) within ``HELLO_TIMEOUT_S``, the hello at most
``MAX_HELLO_BYTES``; with a token, a robot whose hello holds another is told and disconnected
before any frame is read. Then a robot that sends nothing for ``backend.idle_timeout_s``, or
whose message stops halfway for ``backend.message_timeout_s``, is told and disconnected. A
frame whose body is refused (``protocol.decode_frame``'s caps) is answered with an error result
and the session goes on; a message that breaks the framing (foreign, oversized, truncated)
ends that robot's session with an error message, never the server.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import socket
import ssl
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from cloudvslam.assembly import LoadedMap, load_map, started_backend
from cloudvslam.backends.base import SearchBackend
from cloudvslam.config import LocalizationConfig
from cloudvslam.errors import CloudVslamError, ConfigError
from cloudvslam.remote.master import MasterSession
from cloudvslam.remote.protocol import (
    BYE,
    ERROR,
    FRAME,
    HELLO,
    MAX_HELLO_BYTES,
    MAX_MESSAGE_BYTES,
    RESULT,
    VERSION,
    WELCOME,
    FrameMessage,
    ProtocolError,
    decode_frame,
    decode_json,
    encode_json,
    encode_result,
    frame_index_of,
    receive_message,
    send_message,
)
from cloudvslam.remote.security import token_matches
from cloudvslam.remote.tls_socket import Connection, LockedTlsSocket
from cloudvslam.types import LocalizationResult, Status

logger = logging.getLogger(__name__)

HELLO_TIMEOUT_S = 10.0
MAX_WAITING = 8
MAX_CONNECTIONS = 256
DRAIN_S = 1.0  # after its last word, how long the master reads and drops what still comes
DRAIN_BYTES = 1 << 20
TOKEN_REFUSED = "the master refused the token (missing or wrong; serve --token-file)"


class LocalizationServer:
    """Serves robots from one map and one backend.

    Args:
        loaded: The map.
        config: Localization settings of every session.
        backend: The started backend (its round engine serves all sessions at once).
        host, port: Where to listen (port 0 picks a free one; see ``address``).
        token: The shared secret every robot's hello must hold (None: any robot).
        tls: The server's TLS context (None: plain TCP).
    """

    def __init__(
        self,
        loaded: LoadedMap,
        config: LocalizationConfig,
        backend: SearchBackend,
        host: str = "127.0.0.1",
        port: int = 0,
        token: bytes | None = None,
        tls: ssl.SSLContext | None = None,
    ) -> None:
        self.loaded, self.config, self.backend = loaded, config, backend
        self.token, self.tls = token, tls
        self.idle_timeout_s = config.backend.idle_timeout_s
        self.message_timeout_s = config.backend.message_timeout_s
        try:
            self._listener = socket.create_server((host, port), reuse_port=False)
        except OSError as error:
            raise ConfigError(f"cannot listen on {host}:{port} ({error.strerror})") from None
        self.address = self._listener.getsockname()[:2]
        self._stopping = threading.Event()
        self._threads: list[threading.Thread] = []
        self._connections: set[Connection] = set()
        self._lock = threading.Lock()
        self.sessions: list[MasterSession] = []

    def serve_forever(self) -> None:
        """Accept robots until ``stop``."""
        logger.info("serving robots on %s:%d", *self.address)
        while not self._stopping.is_set():
            try:
                connection, peer = self._listener.accept()
            except OSError:
                break  # the listener was closed by stop()
            with self._lock:
                crowded = len(self._connections) >= MAX_CONNECTIONS
            if crowded:
                logger.warning("refused %s: %d robots connected already", peer, MAX_CONNECTIONS)
                with contextlib.suppress(OSError):
                    connection.close()
                continue
            connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(
                target=self._session, args=(connection, peer), name=f"robot-{peer}", daemon=True
            )
            with self._lock:
                self._connections.add(connection)
                self._threads.append(thread)
            thread.start()

    def start(self) -> threading.Thread:
        """Serve in a background thread."""
        thread = threading.Thread(target=self.serve_forever, name="cloudvslam-serve", daemon=True)
        thread.start()
        return thread

    def stop(self) -> None:
        self._stopping.set()
        with contextlib.suppress(OSError):
            self._listener.shutdown(socket.SHUT_RDWR)  # wakes the accept (close alone does not)
        with contextlib.suppress(OSError):
            self._listener.close()
        with self._lock:
            connections, threads = list(self._connections), list(self._threads)
        for connection in connections:
            with contextlib.suppress(OSError):
                connection.shutdown(socket.SHUT_RDWR)
        for thread in threads:
            thread.join(timeout=10)

    def _session(self, connection: Connection, peer: Any) -> None:
        sender = _Sender(connection)
        try:
            connection.settimeout(HELLO_TIMEOUT_S)  # the TLS handshake, the hello
            if self.tls is not None:
                connection = sender.connection = self._handshake(connection)
            session = self._greet(connection, sender, peer)
            if session is not None:
                connection.settimeout(self.message_timeout_s)  # one blocking send or read
                stream = _Stream(session, connection, sender)
                stream.run(self.idle_timeout_s, self.message_timeout_s)
        except _RefusedError as refusal:
            logger.warning("robot %s: %s", peer, refusal)
            _drain(connection)
        except (ProtocolError, OSError) as error:
            logger.warning("robot %s: %s", peer, error)
            with contextlib.suppress(OSError):
                sender.send(ERROR, encode_json({"message": str(error)}))
            _drain(connection)
        except Exception as error:  # never a silent end: the robot is told
            logger.exception("robot %s", peer)
            with contextlib.suppress(OSError):
                message = f"the master failed: {type(error).__name__}: {error}"
                sender.send(ERROR, encode_json({"message": message}))
        finally:
            with self._lock:
                self._connections.discard(connection)
            with contextlib.suppress(OSError):
                connection.close()

    def _handshake(self, connection: Connection) -> LockedTlsSocket:
        """The connection in TLS (in the set ``stop`` shuts down in place of the plain one)."""
        assert self.tls is not None and isinstance(connection, socket.socket)
        try:
            wrapped = LockedTlsSocket(self.tls.wrap_socket(connection, server_side=True))
        except (OSError, ssl.SSLError) as error:
            raise _RefusedError(f"the TLS handshake failed ({error})") from None
        with self._lock:
            self._connections.discard(connection)
            self._connections.add(wrapped)
        return wrapped

    def _greet(self, connection: Connection, sender: _Sender, peer: Any) -> MasterSession | None:
        message = receive_message(connection, MAX_HELLO_BYTES, HELLO_TIMEOUT_S, HELLO_TIMEOUT_S)
        if message is None:
            return None
        kind, body = message
        if kind != HELLO:
            raise ProtocolError(f"expected a hello, got message kind {kind}")
        hello = decode_json(body, "hello")
        if self.token is not None and not token_matches(self.token, hello.get("token")):
            with contextlib.suppress(OSError):
                sender.send(ERROR, encode_json({"message": TOKEN_REFUSED}))
            raise _RefusedError("its token was missing or wrong")
        robot = str(hello.get("robot") or f"{peer[0]}:{peer[1]}")
        session = MasterSession(self.loaded, self.config, self.backend, robot)
        with self._lock:
            self.sessions.append(session)
        welcome = {
            "protocol": VERSION,
            "session": session.number,
            "features": self.loaded.feature_settings.model_dump(),
            "backend": self.backend.name,
            "workers": self.backend.workers,
            "landmarks": len(self.loaded.landmark_map),
            "pose_mode": session.localizer.pose_mode.value,
        }
        sender.send(WELCOME, encode_json(welcome))
        logger.info("robot %s (session %d) from %s:%s", robot, session.number, *peer[:2])
        return session


def _drain(connection: Connection) -> None:
    """Read and drop what the robot still sends after the master's last word (at most
    ``DRAIN_BYTES`` for ``DRAIN_S``): closing a connection with unread bytes resets it, and the
    reset may overtake the error message the robot has not read yet."""
    with contextlib.suppress(OSError):
        connection.shutdown(socket.SHUT_WR)
        connection.settimeout(DRAIN_S)
        scratch, dropped = bytearray(65536), 0
        give_up = time.monotonic() + DRAIN_S
        while dropped < DRAIN_BYTES and time.monotonic() < give_up:
            got = connection.recv_into(scratch)
            if got == 0:
                return
            dropped += got


class _RefusedError(Exception):
    """A robot the master disconnects after telling it why (or that cannot be told)."""


class _Sender:
    """Sends from two threads (results and drop notices) without interleaving messages."""

    def __init__(self, connection: Connection) -> None:
        self.connection = connection
        self._lock = threading.Lock()
        self.bytes_sent = 0

    def send(self, kind: int, body: bytes) -> None:
        with self._lock:
            self.bytes_sent += send_message(self.connection, kind, body)


class _Stream:
    """One robot's frames: a reader that queues them, a worker that localizes them in order."""

    def __init__(self, session: MasterSession, connection: Connection, sender: _Sender) -> None:
        self.session, self.connection, self.sender = session, connection, sender
        self._condition = threading.Condition()
        self._waiting: collections.deque[FrameMessage] = collections.deque()
        self._closed = False
        self._error: Exception | None = None

    def run(self, idle_timeout_s: float, message_timeout_s: float) -> None:
        worker = threading.Thread(target=self._work, name=f"{self.session.robot}-work", daemon=True)
        worker.start()
        try:
            self._read(idle_timeout_s, message_timeout_s)
        finally:
            with self._condition:
                self._closed = True
                self._condition.notify_all()
            worker.join()
            stats = self.session.stats
            stats.bytes_out = self.sender.bytes_sent
            logger.info("robot %s: %s", self.session.robot, asdict(stats))
        if self._error is not None:
            raise self._error

    def _read(self, idle_timeout_s: float, message_timeout_s: float) -> None:
        while True:
            message = receive_message(
                self.connection, MAX_MESSAGE_BYTES, idle_timeout_s, message_timeout_s
            )
            if message is None:
                return
            kind, body = message
            self.session.stats.bytes_in += len(body) + 10
            if kind == BYE:
                return
            if kind != FRAME:
                raise ProtocolError(f"expected a frame, got message kind {kind}")
            try:
                frame = decode_frame(body)
            except ProtocolError as error:
                self._refuse(body, error)
                continue
            with self._condition:
                self._waiting.append(frame)
                replaced = self._waiting.popleft() if len(self._waiting) > MAX_WAITING else None
                self._condition.notify_all()
            if replaced is not None:
                dropped = LocalizationResult(
                    replaced.frame_index,
                    replaced.timestamp_ns,
                    Status.DROPPED,
                    message=f"more than {MAX_WAITING} frames waited for the master",
                )
                self.sender.send(
                    RESULT, encode_result(dropped, replaced.sent_ns, self.session.number)
                )

    def _refuse(self, body: bytes, error: ProtocolError) -> None:
        """Answer a frame the master will not decode; the session goes on."""
        self.session.stats.refused += 1
        logger.warning("robot %s: refused a frame: %s", self.session.robot, error)
        head = frame_index_of(body)
        if head is None:  # not even its index: the robot hears it as an error message
            self.sender.send(ERROR, encode_json({"message": f"refused a frame: {error}"}))
            return
        index, stamp, sent = head
        refused = LocalizationResult(
            index, stamp, Status.ERROR, message=f"the master refused this frame: {error}"
        )
        self.sender.send(RESULT, encode_result(refused, sent, self.session.number))

    def _work(self) -> None:
        while True:
            with self._condition:
                while not self._waiting and not self._closed:
                    self._condition.wait()
                if not self._waiting:
                    return
                frame = self._waiting.popleft()
            try:
                result = self.session.handle(frame)
            except CloudVslamError as error:  # the backend lost every worker, for example
                result = LocalizationResult(
                    frame.frame_index, frame.timestamp_ns, Status.ERROR, message=str(error)
                )
            except Exception as error:  # a frame the master could not take: answer, go on
                logger.exception("robot %s, frame %d", self.session.robot, frame.frame_index)
                result = LocalizationResult(
                    frame.frame_index,
                    frame.timestamp_ns,
                    Status.ERROR,
                    message=f"the master failed on this frame: {type(error).__name__}: {error}",
                )
            try:
                self.sender.send(RESULT, encode_result(result, frame.sent_ns, self.session.number))
            except OSError as error:
                self._error = error
                return


def serve(
    database_path: Path,
    config: LocalizationConfig,
    host: str,
    port: int,
    ready: Callable[[tuple[str, int]], None] | None = None,
    token: bytes | None = None,
    tls: ssl.SSLContext | None = None,
) -> list[MasterSession]:
    """Load the map, start (and warm) the backend, serve robots until interrupted.

    Args:
        ready: Called with the (host, port) listened on, once robots can connect.
        token: The shared secret robots must give (None: any robot).
        tls: The server's TLS context (None: plain TCP).

    Returns:
        The sessions served.

    Raises:
        DatabaseError, ConfigError, BackendError: If the map, the address or the backend fail.
    """
    loaded = load_map(database_path)
    with started_backend(config, database_path, loaded) as backend:
        server = LocalizationServer(loaded, config, backend, host, port, token, tls)
        if ready is not None:
            ready(server.address)
        try:
            server.serve_forever()
        finally:
            server.stop()
    return server.sessions
