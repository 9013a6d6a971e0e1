"""A TLS connection that two threads may read and write at once.

Robot and master each read with one thread and send with another. A plain socket allows that;
one OpenSSL ``SSL`` object does not (``SSL_read`` and ``SSL_write`` must never run at the same
time on it, and CPython's ``ssl`` adds no lock). ``LockedTlsSocket`` makes every TLS call under
one lock on a non-blocking socket and waits for the network outside the lock, so a reader
waiting for bytes never holds up a sender.
"""

from __future__ import annotations

import select
import socket
import ssl
import threading
import time

_WANTS = (ssl.SSLWantReadError, ssl.SSLWantWriteError)


class LockedTlsSocket:
    """The few socket calls the robot-master link makes, over a handshaken ``SSLSocket``.

    ``settimeout`` bounds each ``recv_into`` and each whole ``sendall`` as a socket's timeout
    does (``TimeoutError`` when it passes; None waits for ever).
    """

    def __init__(self, tls: ssl.SSLSocket) -> None:
        self._tls = tls
        self._timeout = tls.gettimeout()
        self._lock = threading.Lock()
        tls.setblocking(False)

    def settimeout(self, timeout_s: float | None) -> None:
        self._timeout = timeout_s

    def gettimeout(self) -> float | None:
        return self._timeout

    def fileno(self) -> int:
        return self._tls.fileno()

    def pending(self) -> int:
        """Decrypted bytes waiting in the TLS layer (a select on the socket does not see them)."""
        with self._lock:
            return self._tls.pending()

    def getpeercert(self, binary_form: bool = False):
        return self._tls.getpeercert(binary_form)

    def recv_into(self, buffer, nbytes: int = 0) -> int:
        deadline = self._deadline()
        while True:
            with self._lock:
                try:
                    return self._tls.recv_into(buffer, nbytes)
                except _WANTS as want:
                    wants_read = isinstance(want, ssl.SSLWantReadError)
            self._wait(wants_read, deadline)

    def sendall(self, data) -> None:
        view, deadline = memoryview(data).cast("B"), self._deadline()
        while view.nbytes:
            with self._lock:
                try:
                    view = view[self._tls.send(view) :]
                    continue
                except _WANTS as want:
                    wants_read = isinstance(want, ssl.SSLWantReadError)
            self._wait(wants_read, deadline)

    def shutdown(self, how: int) -> None:
        self._tls.shutdown(how)  # the socket's, not TLS's: wakes a waiting reader

    def close(self) -> None:
        with self._lock:
            self._tls.close()

    def _deadline(self) -> float | None:
        return None if self._timeout is None else time.monotonic() + self._timeout

    def _wait(self, wants_read: bool, deadline: float | None) -> None:
        remaining = None if deadline is None else max(deadline - time.monotonic(), 0.0)
        readers, writers = ([self._tls], []) if wants_read else ([], [self._tls])
        ready = select.select(readers, writers, [], remaining)
        if not ready[0] and not ready[1]:
            raise TimeoutError("timed out")


Connection = socket.socket | LockedTlsSocket
