"""A master that accepts the robot's connection and then says nothing (no welcome, no TLS
handshake) costs the robot ``backend.connect_timeout_s``, then one error line naming the
master: never a robot that waits for ever.

The silent master is a real listening socket in this process that accepts and holds each
connection without reading or writing.
"""

from __future__ import annotations

import contextlib
import math
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.errors import BackendError, ConfigError
from cloudvslam.remote.client import RemoteMaster
from cloudvslam.remote.security import ClientTls

CLI = [sys.executable, "-m", "cloudvslam.cli"]
GIVE_UP_S = 120.0  # a hung robot fails the test instead of hanging CI (no timing margin)
CONNECT_TIMEOUT_S = 0.5


@contextlib.contextmanager
def silent_master() -> Iterator[str]:
    """``HOST:PORT`` of a master that accepts every connection and never answers."""
    listener = socket.create_server(("127.0.0.1", 0))
    held: list[socket.socket] = []

    def accept_and_hold() -> None:
        with contextlib.suppress(OSError):  # the listener closed: the test is over
            while True:
                held.append(listener.accept()[0])

    thread = threading.Thread(target=accept_and_hold, daemon=True)
    thread.start()
    host, port = listener.getsockname()
    try:
        yield f"{host}:{port}"
    finally:
        listener.close()
        for connection in held:
            connection.close()


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    """A few frames of a synthetic room (the robot never gets to localize one)."""
    from cloudvslam.synth import SynthSettings, synthesize

    settings = SynthSettings(
        scene="room",
        width=160,
        height=120,
        fx=131.25,
        fy=131.25,
        cx=79.5,
        cy=59.5,
        fps=2.0,
        laps=1,
        lap_seconds=4.0,
    )
    folder = tmp_path_factory.mktemp("tiny") / "scene"
    synthesize(folder, settings, workers=1)
    return folder


def test_a_master_that_never_welcomes_is_an_error_naming_it():
    with silent_master() as address, pytest.raises(BackendError) as raised:
        RemoteMaster(address, connect_timeout_s=CONNECT_TIMEOUT_S)
    message = str(raised.value)
    assert message.startswith(f"the master at {address} did not welcome this robot ("), message
    assert "not done within backend.connect_timeout_s = 0.5 s" in message, message
    assert "\n" not in message


def test_a_master_that_never_completes_tls_is_an_error_naming_it():
    tls = ClientTls(pin_sha256="00" * 32)  # the handshake never starts, so never checked
    with silent_master() as address, pytest.raises(BackendError) as raised:
        RemoteMaster(address, connect_timeout_s=CONNECT_TIMEOUT_S, tls=tls)
    assert str(raised.value) == (
        f"TLS with the master at {address} failed (no handshake: not done within "
        "backend.connect_timeout_s = 0.5 s)"
    )


def test_the_shorter_answer_timeout_bounds_the_welcome_too():
    expected = r"within backend\.answer_timeout_s = 0\.3 s"
    with silent_master() as address, pytest.raises(BackendError, match=expected):
        RemoteMaster(address, answer_timeout_s=0.3, connect_timeout_s=60.0)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan, 3601.0, True, "1"])
def test_the_connect_timeout_is_a_finite_positive_number_of_seconds(value):
    with pytest.raises(ConfigError, match="connect_timeout_s"):
        make_settings(LocalizationConfig, {"backend": {"connect_timeout_s": value}})


def test_realtime_localize_against_a_silent_master_exits_1_with_one_line(tiny_scene, tmp_path):
    """The issue's case: ``--realtime --deadline-ms 200`` against a master that never answers
    hung for good; now the run ends with the handshake's error (and writes no results)."""
    config = tmp_path / "settings.toml"
    config.write_text(f"[backend]\nconnect_timeout_s = {CONNECT_TIMEOUT_S}\n")
    out = tmp_path / "run"
    with silent_master() as address:
        arguments = ["localize", str(tiny_scene), "--out", str(out), "--config", str(config)]
        arguments += ["--backend", "remote", "--address", address]
        completed = subprocess.run(
            [*CLI, *arguments, "--realtime", "--deadline-ms", "200"],
            capture_output=True,
            text=True,
            stdin=subprocess.DEVNULL,
            timeout=GIVE_UP_S,
        )
    assert completed.returncode == 1, completed.stderr
    assert "Traceback" not in completed.stderr, completed.stderr
    errors = [line for line in completed.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, completed.stderr
    assert errors[0].startswith(f"error: the master at {address} did not welcome this robot")
    assert "backend.connect_timeout_s = 0.5 s" in errors[0]
    # No progress bar before it: the display starts with the first frame.
    assert completed.stderr.strip().splitlines() == errors, completed.stderr
    assert not out.exists()
