"""A network namespace of its own for a Ray that serves only this process.

Ray 2.61's GCS, raylet and worker processes listen on every interface (there is no option to
bind them to loopback), so a local Ray started by ``--backend ray`` would be reachable from the
network. Where this process may create network namespaces (root), the thread that starts the
local Ray first moves into a new namespace holding only a loopback interface: the Ray processes
it starts inherit it, and nothing of them is reachable from outside, nor visible in the
machine's ``ss -ltnp``. ``leave`` moves the thread back as soon as ``ray.init`` has started
Ray's processes and client threads (they stay inside): what the thread opens afterwards, such as
the TCP server of ``serve``, is in the machine's namespace again. Elsewhere the caller is told,
so that it can warn.

Linux only (unshare(2) and setns(2) with CLONE_NEWNET; see namespaces(7)).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import fcntl
import logging
import os
import socket
import struct
import threading
from dataclasses import dataclass

logger = logging.getLogger(__name__)

CLONE_NEWNET = 0x40000000
SIOCGIFFLAGS = 0x8913
SIOCSIFFLAGS = 0x8914
IFF_UP = 0x1
DISABLE_VARIABLE = "CLOUDVSLAM_RAY_PRIVATE_NETWORK"
"""Set to 0 to start a local Ray in this machine's own network namespace."""


@dataclass
class PrivateNetwork:
    """The namespace this thread came from, to return to (``leave``)."""

    original: int  # a file descriptor of the original namespace

    def leave(self) -> None:
        libc = _libc()
        if libc is not None and libc.setns(self.original, CLONE_NEWNET) != 0:
            logger.error("cannot return to the original network namespace: %s", _error())
        with contextlib.suppress(OSError):
            os.close(self.original)


def enter() -> PrivateNetwork | None:
    """Move this thread into a new network namespace with loopback up; None where it cannot
    (not root, not Linux, disabled), with the reason logged at debug level."""
    if os.environ.get(DISABLE_VARIABLE, "1").strip().lower() in ("0", "false", "no"):
        return None
    libc = _libc()
    if libc is None or not os.path.exists("/proc/thread-self/ns/net"):
        return None
    original = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    if libc.unshare(CLONE_NEWNET) != 0:
        logger.debug("no private network namespace for the local Ray: %s", _error())
        os.close(original)
        return None
    try:
        _loopback_up()
    except OSError as error:
        logger.debug("no loopback in the private namespace (%s); staying outside", error)
        PrivateNetwork(original).leave()
        return None
    return PrivateNetwork(original)


def create() -> int | None:
    """A new namespace holding only a loopback interface (up), without moving this thread:
    a file descriptor that keeps it alive (for ``join``, or ``nsenter --net=/proc/self/fd/N``
    in a child given the descriptor); None where none can be made (see ``enter``)."""
    made: list[int | None] = [None]

    def make() -> None:
        network = enter()
        if network is None:
            return
        try:
            made[0] = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
        finally:
            network.leave()

    helper = threading.Thread(target=make, name="cloudvslam-make-namespace")
    helper.start()
    helper.join()
    return made[0]


def join(namespace: int) -> PrivateNetwork | None:
    """Move this thread into the namespace of the descriptor ``namespace`` (from ``create``);
    ``leave`` moves it back. None, with the reason logged, where it cannot."""
    libc = _libc()
    if libc is None or not os.path.exists("/proc/thread-self/ns/net"):
        return None
    original = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    if libc.setns(namespace, CLONE_NEWNET) != 0:
        logger.warning("cannot join network namespace (descriptor %d): %s", namespace, _error())
        os.close(original)
        return None
    return PrivateNetwork(original)


def _loopback_up() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        request = struct.pack("16sH14s", b"lo", 0, b"\0" * 14)
        flags = struct.unpack("16sH14s", fcntl.ioctl(probe, SIOCGIFFLAGS, request))[1]
        fcntl.ioctl(probe, SIOCSIFFLAGS, struct.pack("16sH14s", b"lo", flags | IFF_UP, b"\0" * 14))


def _libc():
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _error() -> str:
    return os.strerror(ctypes.get_errno())
