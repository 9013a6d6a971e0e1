"""Who may talk to the master: the token (checked before any frame, in constant time), TLS
(the master checked by CA or fingerprint, robots by a client CA), and what crosses the wire."""

from __future__ import annotations

import contextlib
import hmac
import os
import socket
import statistics
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from cloudvslam.datasets import open_dataset
from cloudvslam.errors import BackendError, ConfigError
from cloudvslam.remote import security
from cloudvslam.remote.client import RemoteMaster
from cloudvslam.remote.protocol import (
    ERROR,
    FRAME,
    HELLO,
    MAGIC,
    encode_frame,
    encode_json,
    frame_message,
    receive_message,
    send_message,
)
from cloudvslam.remote.security import (
    ClientTls,
    ServerTls,
    certificate_fingerprint,
    check_exposure,
    read_token,
    token_matches,
)
from cloudvslam.types import Status
from conftest import address_of, running_master

TOKEN = b"4f1c9e2a7b3d8e6f0a5c1b9d2e7f3a8c"


def token_file(folder: Path, content: bytes, mode: int = 0o600) -> Path:
    path = folder / "token"
    path.write_bytes(content)
    path.chmod(mode)
    return path


def test_a_token_file_loses_its_trailing_newline_and_must_be_private(tmp_path, monkeypatch):
    monkeypatch.delenv(security.TOKEN_VARIABLE, raising=False)
    assert read_token(token_file(tmp_path, TOKEN + b"\n")) == TOKEN
    assert read_token(token_file(tmp_path, TOKEN + b"\r\n")) == TOKEN
    with pytest.raises(ConfigError, match="readable by every user"):
        read_token(token_file(tmp_path, TOKEN, 0o644))
    with pytest.raises(ConfigError, match="fewer than 16"):
        read_token(token_file(tmp_path, b"short\n"))
    with pytest.raises(ConfigError, match="cannot read the token file"):
        read_token(tmp_path / "missing")
    assert read_token(None) is None
    monkeypatch.setenv(security.TOKEN_VARIABLE, TOKEN.decode())
    assert read_token(None) == TOKEN


def test_no_token_wrong_token_right_token(small_room_db):
    with running_master(small_room_db, token=TOKEN) as master:
        for given, why in ((None, "no token"), (b"x" * len(TOKEN), "wrong token")):
            with pytest.raises(BackendError, match="refused this robot: the master refused the"):
                RemoteMaster(address_of(master), why, token=given)
        robot = RemoteMaster(address_of(master), "trusted", token=TOKEN)
        robot.close()
        assert [session.robot for session in master.sessions] == ["trusted"]


def test_a_wrong_token_gets_one_error_and_no_frame_is_read(small_room_db, small_room):
    frame = open_dataset(small_room).load_frame(30, with_depth=False)
    with running_master(small_room_db, token=TOKEN) as master:
        with socket.create_connection(master.address, timeout=10) as rogue:
            send_message(rogue, HELLO, encode_json({"robot": "rogue", "token": "x" * 32}))
            send_message(rogue, FRAME, encode_frame(frame_message(frame, None, True, "raw")))
            kind, body = receive_message(rogue)
            assert kind == ERROR and b"refused the token" in body
            assert receive_message(rogue) is None  # then the master hangs up
        assert master.sessions == []


def test_the_token_check_uses_compare_digest(monkeypatch):
    calls, compare = [], hmac.compare_digest

    def recording(first, second):
        calls.append((len(first), len(second)))
        return compare(first, second)

    monkeypatch.setattr(security.hmac, "compare_digest", recording)
    assert token_matches(TOKEN, TOKEN.decode())
    assert not token_matches(TOKEN, TOKEN.decode()[:-1])
    assert not token_matches(TOKEN, None) and not token_matches(TOKEN, 12)
    assert calls == [(32, 32)] * 4  # digests of equal length, whatever was given


def test_a_wrong_token_takes_as_long_whether_it_matches_nothing_or_all_but_its_end():
    """Medians of many interleaved checks (a long token, so that a comparison that stops at
    the first difference would show): within a generous factor of each other."""
    expected = os.urandom(32768).hex().encode()[:32768]
    nothing = bytes(b ^ 1 for b in expected).decode()  # differs at the first byte
    almost = expected[:-1].decode() + ("0" if expected[-1:] != b"0" else "1")
    timings: dict[str, list[float]] = {"nothing": [], "almost": []}
    pairs = [("nothing", nothing), ("almost", almost)]
    for repeat in range(400):
        for name, given in pairs if repeat % 2 else pairs[::-1]:
            started = time.perf_counter()
            assert not token_matches(expected, given)
            timings[name].append(time.perf_counter() - started)
    ratio = statistics.median(timings["almost"]) / statistics.median(timings["nothing"])
    print(f"median almost / nothing: {ratio:.3f}")
    assert 0.67 < ratio < 1.5


def test_listening_beyond_loopback_needs_a_token_or_insecure():
    for host in ("127.0.0.1", "::1", "localhost"):
        check_exposure(host, None, insecure=False)
    with pytest.raises(ConfigError, match=r"--listen 0\.0\.0\.0 is reachable from other machines"):
        check_exposure("0.0.0.0", None, insecure=False)
    check_exposure("0.0.0.0", TOKEN, insecure=False)
    check_exposure("10.77.0.1", None, insecure=True)


def test_serve_refuses_to_listen_on_the_network_without_a_token(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from cloudvslam.cli import app

    monkeypatch.delenv(security.TOKEN_VARIABLE, raising=False)
    command = ["serve", "--db", str(tmp_path / "no-map.db"), "--listen", "0.0.0.0:7447"]
    result = CliRunner().invoke(app, command)
    assert isinstance(result.exception, ConfigError)
    assert "--listen 0.0.0.0 is reachable from other machines: give --token-file" in str(
        result.exception
    )
    token = token_file(tmp_path, TOKEN)  # with a token it goes on, to the missing map
    result = CliRunner().invoke(app, [*command, "--token-file", str(token)])
    assert "no-map.db" in str(result.exception), result.exception


@pytest.fixture
def tls_master(small_room_db, authority):
    context = ServerTls(authority.server_cert, authority.server_key).context()
    with running_master(small_room_db, tls=context) as master:
        yield master


def test_tls_checks_the_master_by_ca_or_by_fingerprint(tls_master, authority):
    address = address_of(tls_master)
    robot = RemoteMaster(address, "by-ca", tls=ClientTls(ca=authority.ca))
    assert robot.welcome["landmarks"] == 24
    robot.close()
    pin = certificate_fingerprint(authority.server_cert)
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    pem = Path(authority.server_cert).read_bytes()
    assert pin == x509.load_pem_x509_certificate(pem).fingerprint(hashes.SHA256()).hex()
    robot = RemoteMaster(address, "by-pin", tls=ClientTls(pin_sha256=pin))
    robot.close()
    with pytest.raises(BackendError, match=r"TLS with the master at 127\.0\.0\.1:\d+ failed"):
        RemoteMaster(address, "strange-ca", tls=ClientTls(ca=authority.stranger_ca))
    with pytest.raises(BackendError, match=r"not the pinned backend\.tls_pin_sha256"):
        RemoteMaster(address, "wrong-pin", tls=ClientTls(pin_sha256="ab" * 32))
    with pytest.raises(BackendError, match=r"did not welcome|closed the connection"):
        RemoteMaster(address, "plain")  # plain TCP to a TLS master
    assert [session.robot for session in tls_master.sessions] == ["by-ca", "by-pin"]


def test_mutual_tls_needs_a_robot_certificate_of_the_client_ca(small_room_db, authority):
    tls = ServerTls(authority.server_cert, authority.server_key, client_ca=authority.ca)
    with running_master(small_room_db, tls=tls.context()) as master:
        address = address_of(master)
        stranger_cert, stranger_key = authority.stranger_cert, authority.stranger_key
        robot = RemoteMaster(
            address,
            "with-cert",
            tls=ClientTls(ca=authority.ca, cert=authority.client_cert, key=authority.client_key),
        )
        robot.close()
        for name, tls_of_robot in (
            ("no-cert", ClientTls(ca=authority.ca)),
            ("stranger-cert", ClientTls(authority.ca, None, stranger_cert, stranger_key)),
        ):
            with pytest.raises(BackendError):
                RemoteMaster(address, name, tls=tls_of_robot)
        assert [session.robot for session in master.sessions] == ["with-cert"]


class Relay:
    """A TCP relay on loopback that records every byte, both ways, between robot and master."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        host, port = self.listener.getsockname()[:2]
        self.address = f"{host}:{port}"
        self.captured = bytearray()
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        robot, _ = self.listener.accept()
        master = socket.create_connection(self.target, timeout=30)
        for source, sink in ((robot, master), (master, robot)):
            thread = threading.Thread(target=self._pipe, args=(source, sink), daemon=True)
            thread.start()
            self._threads.append(thread)

    def _pipe(self, source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                with self._lock:
                    self.captured += data
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for end in (sink, source):
                with contextlib.suppress(OSError):
                    end.shutdown(socket.SHUT_RDWR)

    def close(self) -> bytes:
        self.listener.close()
        for thread in self._threads:
            thread.join(timeout=10)
        return bytes(self.captured)


def captured_session(master, small_room, tls: ClientTls | None) -> tuple[bytes, bytes]:
    """What crossed a relay while a robot sent one raw frame and got its pose; and the frame's
    pixels."""
    frame = open_dataset(small_room).load_frame(30, with_depth=False)
    relay = Relay(master.address)
    robot = RemoteMaster(relay.address, "recorded", "cloud", "raw", tls=tls)
    try:
        robot.submit(frame, None, True)
        give_up, results = time.monotonic() + 30, []
        while not results and time.monotonic() < give_up:
            time.sleep(0.02)
            results += robot.collect()
        assert results and results[0].status is Status.OK, results
    finally:
        robot.close()
    return relay.close(), np.ascontiguousarray(frame.color_bgr).tobytes()


def test_over_tls_neither_the_image_nor_the_pose_crosses_in_clear(
    tls_master, authority, small_room, small_room_db
):
    row = slice(120 * 320 * 3, 121 * 320 * 3)  # one row of pixels: 960 bytes
    with running_master(small_room_db) as plain_master:
        captured, pixels = captured_session(plain_master, small_room, None)
    # The control: the same relay without TLS sees them all.
    assert pixels[row] in captured and b'"world_from_cam"' in captured and MAGIC in captured
    captured, pixels = captured_session(tls_master, small_room, ClientTls(ca=authority.ca))
    assert len(captured) > len(pixels)  # the frame went through, encrypted
    assert pixels[row] not in captured
    assert b"world_from_cam" not in captured and b"landmarks" not in captured
    assert MAGIC not in captured


def test_tls_files_and_settings_that_do_not_fit_are_one_line_errors(tmp_path, authority):
    from cloudvslam.config import BackendSettings, LocalizationConfig, make_settings
    from cloudvslam.remote.security import server_tls

    with pytest.raises(ConfigError, match=r"--tls-cert .*missing\.pem.*: cannot load it"):
        ServerTls(tmp_path / "missing.pem", authority.server_key).context()
    with pytest.raises(ConfigError, match=r"backend\.tls_ca .*: cannot load it"):
        ClientTls(ca=authority.server_key).context()  # a key is not a CA
    with pytest.raises(ConfigError, match="--tls-cert and --tls-key go together"):
        server_tls(authority.server_cert, None, None)
    with pytest.raises(ConfigError, match="--tls-client-ca needs --tls-cert"):
        server_tls(None, None, authority.ca)
    assert server_tls(None, None, None) is None
    for backend, why in (
        ({"tls_cert": "robot.pem"}, "tls_cert and tls_key go together"),
        ({"tls_cert": "r.pem", "tls_key": "k.pem"}, "tls_cert needs tls_ca or tls_pin_sha256"),
        ({"tls_pin_sha256": "12:34"}, "tls_pin_sha256"),
    ):
        with pytest.raises(ConfigError, match=why):
            make_settings(LocalizationConfig, {"backend": backend})
    pin = "AB:" * 31 + "CD"
    assert BackendSettings(tls_pin_sha256=pin).uses_tls
    assert not BackendSettings().uses_tls


def test_a_tls_connection_is_read_and_written_from_two_threads_at_once(authority):
    """Each side sends 64 kB messages while its other thread receives the peer's: every
    message arrives whole and in order. One OpenSSL object must never run a read and a write
    at once, so ``LockedTlsSocket`` serializes them; this checks that the link stays full
    duplex and intact with it (the race itself did not show on this machine without it)."""
    from cloudvslam.remote.tls_socket import LockedTlsSocket

    server_context = ServerTls(authority.server_cert, authority.server_key).context()
    client_context = ClientTls(ca=authority.ca).context()
    listener = socket.create_server(("127.0.0.1", 0))
    accepted: list = []

    def accept() -> None:
        connection, _ = listener.accept()
        accepted.append(LockedTlsSocket(server_context.wrap_socket(connection, server_side=True)))

    acceptor = threading.Thread(target=accept)
    acceptor.start()
    raw = socket.create_connection(listener.getsockname(), timeout=10)
    robot = LockedTlsSocket(client_context.wrap_socket(raw, server_hostname="127.0.0.1"))
    acceptor.join(timeout=10)
    master = accepted[0]
    count, size = 60, 65536
    received: dict[str, list[bytes]] = {"robot": [], "master": []}

    def send(connection, tag: bytes) -> None:
        for number in range(count):
            send_message(connection, FRAME, tag + number.to_bytes(4, "little") * (size // 4))

    def receive(connection, name: str) -> None:
        for _ in range(count):
            received[name].append(receive_message(connection)[1])

    threads = [
        threading.Thread(target=send, args=(robot, b"R")),
        threading.Thread(target=send, args=(master, b"M")),
        threading.Thread(target=receive, args=(robot, "robot")),
        threading.Thread(target=receive, args=(master, "master")),
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    for name, tag in (("robot", b"M"), ("master", b"R")):
        expected = [tag + n.to_bytes(4, "little") * (size // 4) for n in range(count)]
        assert received[name] == expected, name
    for connection in (robot, master):
        connection.close()
    listener.close()
