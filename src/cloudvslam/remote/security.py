"""Who may talk to the master: a shared-secret token, and TLS with the standard library.

The token is a shared secret from a file (``serve --token-file``, ``backend.token_file``) or the
``CLOUDVSLAM_TOKEN`` environment variable, never a command-line value (a process list shows
those to every user). The robot sends it in its hello; the master compares it in constant time
before it reads any frame. TLS encrypts the link: the master has a certificate and key, the
robot checks it against a CA file (or a pinned SHA-256 fingerprint), and with a client CA the
master checks the robot's certificate too (mutual TLS).
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import logging
import os
import ssl
import stat
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cloudvslam.errors import ConfigError

logger = logging.getLogger(__name__)

TOKEN_VARIABLE = "CLOUDVSLAM_TOKEN"
MIN_TOKEN_CHARACTERS = 16
MAX_TOKEN_BYTES = 4096


def read_token(path: str | Path | None) -> bytes | None:
    """The shared secret: the file's content without its trailing newline, else the
    ``CLOUDVSLAM_TOKEN`` environment variable, else None (no token).

    Raises:
        ConfigError: If the file is missing, readable by every user, empty, too short or too
            long.
    """
    if path is None:
        value = os.environ.get(TOKEN_VARIABLE)
        return None if value is None else _checked_token(value.encode(), TOKEN_VARIABLE)
    path = Path(path)
    try:
        mode = path.stat().st_mode
        if mode & stat.S_IROTH:
            raise ConfigError(
                f"{path}: the token file is readable by every user (chmod 600 {path})"
            )
        if mode & stat.S_IRGRP:
            logger.warning("%s: the token file is readable by its group", path)
        data = path.read_bytes()[: MAX_TOKEN_BYTES + 2]
    except OSError as error:
        raise ConfigError(f"{path}: cannot read the token file ({error.strerror})") from None
    return _checked_token(data.rstrip(b"\r\n"), str(path))


def _checked_token(token: bytes, where: str) -> bytes:
    try:
        token.decode()
    except UnicodeDecodeError:
        raise ConfigError(f"{where}: the token is not UTF-8 text") from None
    if len(token.strip()) < MIN_TOKEN_CHARACTERS:
        raise ConfigError(
            f"{where}: the token has {len(token.strip())} characters, fewer than "
            f"{MIN_TOKEN_CHARACTERS} (make one with `openssl rand -hex 32`)"
        )
    if len(token) > MAX_TOKEN_BYTES:
        raise ConfigError(f"{where}: the token is longer than {MAX_TOKEN_BYTES} bytes")
    return token


def token_matches(expected: bytes, given: object) -> bool:
    """Whether the hello's token is the expected one, in a time that does not depend on how
    much of it matches (digests of equal length, compared with ``hmac.compare_digest``)."""
    given_bytes = given.encode() if isinstance(given, str) else b""
    matches = hmac.compare_digest(
        hashlib.sha256(expected).digest(), hashlib.sha256(given_bytes).digest()
    )
    return matches and isinstance(given, str)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) is only reachable from this machine."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a name: it may resolve to any interface


@dataclass(frozen=True)
class ServerTls:
    """The master's TLS files: its certificate and key, and a CA to check robots against."""

    cert: Path
    key: Path
    client_ca: Path | None = None

    def context(self) -> ssl.SSLContext:
        """A server context (TLS 1.2 at least).

        Raises:
            ConfigError: If a file is missing or is not a certificate, key or CA.
        """
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        _load(
            context.load_cert_chain,
            f"--tls-cert {self.cert} / --tls-key {self.key}",
            self.cert,
            self.key,
        )
        if self.client_ca is not None:
            _load(
                context.load_verify_locations, f"--tls-client-ca {self.client_ca}", self.client_ca
            )
            context.verify_mode = ssl.CERT_REQUIRED
        return context


@dataclass(frozen=True)
class ClientTls:
    """The robot's TLS settings: the CA (or the pinned fingerprint) it checks the master
    against, and its own certificate and key for mutual TLS."""

    ca: Path | None = None
    pin_sha256: str | None = None
    cert: Path | None = None
    key: Path | None = None

    def context(self) -> ssl.SSLContext:
        """A client context that checks the master (by CA and name, or by fingerprint).

        Raises:
            ConfigError: If a file is missing or is not a certificate, key or CA.
        """
        context = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        if self.ca is not None:
            _load(context.load_verify_locations, f"backend.tls_ca {self.ca}", self.ca)
        else:  # pinned: the fingerprint is checked after the handshake (check_pin)
            context.check_hostname = False
            context.verify_mode = ssl.CERT_NONE
        if self.cert is not None:
            _load(context.load_cert_chain, f"backend.tls_cert {self.cert}", self.cert, self.key)
        return context

    def check_pin(self, connection: ssl.SSLSocket, where: str) -> None:
        """Refuse a master whose certificate is not the pinned one.

        Raises:
            ConfigError: If the fingerprints differ.
        """
        if self.pin_sha256 is None:
            return
        certificate = connection.getpeercert(binary_form=True) or b""
        seen = hashlib.sha256(certificate).hexdigest()
        wanted = self.pin_sha256.replace(":", "").lower()
        if not hmac.compare_digest(seen, wanted):
            raise ConfigError(
                f"the master at {where} has certificate SHA-256 {seen}, not the pinned "
                f"backend.tls_pin_sha256 {wanted}"
            )


def _load(loader: Callable[..., object], what: str, *paths: Path | None) -> None:
    try:
        loader(*(None if path is None else str(path) for path in paths))
    except (OSError, ssl.SSLError) as error:
        reason = getattr(error, "strerror", None) or getattr(error, "reason", None) or error
        raise ConfigError(f"{what}: cannot load it ({reason})") from None


def certificate_fingerprint(path: Path) -> str:
    """The SHA-256 fingerprint (hex) of a PEM certificate file, as ``backend.tls_pin_sha256``
    takes it."""
    der = ssl.PEM_cert_to_DER_cert(Path(path).read_text())
    return hashlib.sha256(der).hexdigest()


def check_exposure(host: str, token: bytes | None, insecure: bool) -> None:
    """Refuse to listen beyond this machine without a token, unless told it is a closed lab.

    Raises:
        ConfigError: For a non-loopback ``host`` without ``token`` or ``insecure``.
    """
    if token is None and not insecure and not is_loopback(host):
        raise ConfigError(
            f"--listen {host} is reachable from other machines: give --token-file (or "
            f"{TOKEN_VARIABLE}), or --insecure on a closed lab network"
        )


def server_tls(cert: Path | None, key: Path | None, client_ca: Path | None) -> ServerTls | None:
    """The master's TLS files as given (None: no TLS).

    Raises:
        ConfigError: For a key without a certificate (or the reverse), or a client CA
            without TLS.
    """
    if (cert is None) != (key is None):
        raise ConfigError("--tls-cert and --tls-key go together")
    if cert is None or key is None:
        if client_ca is not None:
            raise ConfigError("--tls-client-ca needs --tls-cert and --tls-key")
        return None
    return ServerTls(cert, key, client_ca)
