"""What the remote tests share: a master in a thread with chosen settings, and a made-up
certificate authority (a CA, the master's certificate, a robot's, and a stranger CA)."""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from cloudvslam.assembly import load_map, started_backend
from cloudvslam.config import LocalizationConfig, make_settings
from cloudvslam.remote.server import LocalizationServer


@contextlib.contextmanager
def running_master(database: Path, backend: dict | None = None, **server) -> Iterator:
    """``cloudvslam serve`` in a thread (inline backend, a free loopback port) until the block
    ends; ``backend`` holds settings (timeouts), ``server`` the token and TLS context."""
    config = make_settings(LocalizationConfig, {"backend": backend or {}})
    loaded = load_map(database)
    with started_backend(config, database, loaded) as search:
        master = LocalizationServer(loaded, config, search, "127.0.0.1", 0, **server)
        thread = master.start()
        try:
            yield master
        finally:
            master.stop()
            thread.join(timeout=10)


def address_of(master: LocalizationServer) -> str:
    return f"{master.address[0]}:{master.address[1]}"


@dataclass(frozen=True)
class Authority:
    """PEM files of a test CA and what it signed."""

    ca: Path
    server_cert: Path
    server_key: Path
    client_cert: Path
    client_key: Path
    stranger_ca: Path  # a CA that signed nothing here
    stranger_cert: Path  # a robot's certificate of the stranger CA
    stranger_key: Path


@pytest.fixture(scope="session")
def authority(tmp_path_factory) -> Authority:
    """A CA with a master certificate for 127.0.0.1 / localhost and a robot certificate, plus
    a stranger CA (made once per session with the ``cryptography`` package)."""
    pytest.importorskip("cryptography")
    folder = tmp_path_factory.mktemp("pki")
    ca_key, ca_cert = _make_ca("cloudvslam test CA")
    stranger_key, stranger_cert = _make_ca("a stranger CA")
    files = {
        "ca": _write_cert(folder / "ca.pem", ca_cert),
        "stranger_ca": _write_cert(folder / "stranger-ca.pem", stranger_cert),
    }
    for name, issuer in (("server", (ca_key, ca_cert)), ("client", (ca_key, ca_cert))):
        key, cert = _make_leaf(name, issuer, server=name == "server")
        files[f"{name}_cert"] = _write_cert(folder / f"{name}.pem", cert)
        files[f"{name}_key"] = _write_key(folder / f"{name}-key.pem", key)
    key, cert = _make_leaf("stranger", (stranger_key, stranger_cert), server=False)
    files["stranger_cert"] = _write_cert(folder / "stranger.pem", cert)
    files["stranger_key"] = _write_key(folder / "stranger-key.pem", key)
    return Authority(**files)


def _make_ca(name: str):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=30))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return key, cert


def _make_leaf(name: str, issuer, server: bool):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    issuer_key, issuer_cert = issuer
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.UTC)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
        .issuer_name(issuer_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(days=1))
        .not_valid_after(now + datetime.timedelta(days=30))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(issuer_key.public_key()),
            critical=False,
        )
    )
    if server:
        names = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
    return key, builder.sign(issuer_key, hashes.SHA256())


def _write_cert(path: Path, cert) -> Path:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path


def _write_key(path: Path, key) -> Path:
    from cryptography.hazmat.primitives import serialization

    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    path.chmod(0o600)
    return path
