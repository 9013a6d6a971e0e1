"""SIGTERM handled like Ctrl-C while a database file is being written; the interrupts a
command reports (``Terminated``, ``Interrupted``).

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


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C would be, so that every command cleans up the same way
    (and exits 143, not Ctrl-C's 130)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C or SIGTERM stopped a command that kept what it had finished (a partial results
    folder, whole keyframes); ``str()`` is the one line that says what was kept.

    Args:
        report: The line (``"interrupted after 40 of 120 frames; partial results in run"``).
        cause: The interrupt (``Terminated`` for SIGTERM).
    """

    def __init__(self, report: str, cause: BaseException) -> None:
        super().__init__(report)
        self.terminated = is_termination(cause)


def termination() -> KeyboardInterrupt:
    """The ``KeyboardInterrupt`` a writer raises for SIGTERM, marked as SIGTERM's (a plain
    ``KeyboardInterrupt`` to every handler, and in a traceback)."""
    interrupt = KeyboardInterrupt("terminated (SIGTERM)")
    interrupt.terminated = True  # type: ignore[attr-defined]
    return interrupt


def is_termination(interrupt: BaseException) -> bool:
    """Whether an interrupt came from SIGTERM rather than Ctrl-C."""
    return isinstance(interrupt, Terminated) or bool(getattr(interrupt, "terminated", False))


_Handler = Callable[[int, FrameType | None], Any] | int | None
_DEFERRED_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TerminateAsInterrupt:
    """While entered, SIGTERM raises ``KeyboardInterrupt`` in the main thread.

    Only the main thread can own signal handlers; elsewhere, and when SIGTERM already has a
    handler other than the default (the application chose what SIGTERM does, or an outer
    writer installed this one), entering changes nothing. Inside ``deferred()`` Ctrl-C and
    SIGTERM are remembered instead of acted on, whoever handles them (the command line has
    handlers of its own), so that committing, publishing and cleaning up are never cut in
    half; the first one is delivered to its handler when the deferred section ends.
    """

    def __init__(self) -> None:
        self._previous: _Handler = None
        self._installed = False
        self._deferring = 0
        self._held: dict[int, _Handler] = {}
        self._pending: list[int] = []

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

    @contextlib.contextmanager
    def deferred(self) -> Iterator[None]:
        """A section that neither Ctrl-C nor SIGTERM interrupts; the interrupt follows its
        end (raised there by the signal's handler)."""
        if self._deferring == 0:
            self._hold_signals()
        self._deferring += 1
        try:
            yield
        finally:
            self._deferring -= 1
            if self._deferring == 0:
                self._release_signals()

    def _hold_signals(self) -> None:
        """Remember Ctrl-C and SIGTERM from now on (main thread; an ignored signal or one
        handled outside Python is left as it is)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in _DEFERRED_SIGNALS:
            handler = signal.getsignal(signum)
            if handler is signal.SIG_IGN or handler is None:
                continue
            self._held[signum] = signal.signal(signum, self._remember)

    def _release_signals(self) -> None:
        """Give the signals back to their handlers, then deliver the first one that came."""
        held, self._held = self._held, {}
        for signum, handler in held.items():
            signal.signal(signum, handler)
        pending, self._pending = self._pending, []
        if pending:
            signal.raise_signal(pending[0])  # its handler runs (and raises) before this returns

    def _remember(self, signum: int, frame: FrameType | None) -> None:
        self._pending.append(signum)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        raise termination()


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[TerminateAsInterrupt]:
    """SIGTERM raises ``KeyboardInterrupt`` inside the block (main thread, default handler only).

    Example::

        with terminate_as_interrupt():
            build_database(dataset, out)
    """
    with TerminateAsInterrupt() as guard:
        yield guard


@contextlib.contextmanager
def sigint_ignored_by_children() -> Iterator[None]:
    """Processes started inside the block ignore SIGINT (an ignored signal stays ignored
    through fork and exec, and Python then installs no ``KeyboardInterrupt`` handler).

    Ctrl-C at a terminal signals the whole process group: worker processes would each raise
    ``KeyboardInterrupt`` and print a traceback, while their parent, which owns them, stops
    them anyway. This process ignores Ctrl-C too while the block runs (SIGTERM still stops
    it), so keep the block to the start of the workers. Outside the main thread (which alone
    can set handlers) nothing changes.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
