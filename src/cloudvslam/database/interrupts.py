"""SIGTERM handled like Ctrl-C while a database file is being written.

``kill`` (and systemd, Docker, Kubernetes, a CI timeout) stops a process with SIGTERM, whose
default action ends it at once: the cleanup of a writer (roll back, delete the temporary file)
never runs. Inside ``terminate_as_interrupt()`` SIGTERM raises ``KeyboardInterrupt`` instead,
so the same ``finally`` / ``__exit__`` code that handles Ctrl-C runs.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any


class TerminateAsInterrupt:
    """While entered, SIGTERM raises ``KeyboardInterrupt`` in the main thread.

    Only the main thread can own signal handlers; elsewhere, and when SIGTERM already has a
    handler other than the default (the application chose what SIGTERM does, or an outer
    writer installed this one), entering changes nothing. Inside ``deferred()`` a SIGTERM is
    remembered instead of raised (cleanup and publishing are not cut in half) and raised
    when the deferred section ends.
    """

    def __init__(self) -> None:
        self._previous: Callable[[int, FrameType | None], Any] | int | None = None
        self._installed = False
        self._deferring = 0
        self._pending = False

    def __enter__(self) -> TerminateAsInterrupt:
        if threading.current_thread() is not threading.main_thread():
            return self
        if signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
            return self
        self._previous = signal.signal(signal.SIGTERM, self._handle)
        self._installed = True
        return self

    def __exit__(self, *exc_info: object) -> None:
        if self._installed:
            signal.signal(signal.SIGTERM, self._previous)
            self._installed = False
        if self._pending and exc_info[0] is None:
            self._pending = False
            raise KeyboardInterrupt("terminated (SIGTERM)")

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """A section that a SIGTERM does not interrupt; the interrupt follows its end."""
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1
        if self._pending and not self._deferring:
            self._pending = False
            raise KeyboardInterrupt("terminated (SIGTERM)")

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self._deferring:
            self._pending = True
            return
        raise KeyboardInterrupt("terminated (SIGTERM)")


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[TerminateAsInterrupt]:
    """SIGTERM raises ``KeyboardInterrupt`` inside the block (main thread, default handler only).

    Example::

        with terminate_as_interrupt():
            build_database(dataset, out)
    """
    with TerminateAsInterrupt() as guard:
        yield guard
